"""ReplayBuffer: ring wrap, chunks by sequence number, seeded sampling, save → load, masks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist.replay import FIELDS, ReplayBuffer, stacked_sample
from avtd_dist.types import Batch


def _add(buf: ReplayBuffer, seq: int, terminated: bool = False, truncated: bool = False) -> None:
    """Transition number `seq`: every field encodes seq, so its position is visible."""
    buf.add(np.full(buf.obs_dim, seq, np.float32), np.full(buf.act_dim, -seq, np.float32), float(seq),
            np.full(buf.obs_dim, seq + 0.5, np.float32), terminated, truncated, episode=seq // 3)


def test_ring_wraps_and_keeps_the_newest() -> None:
    buf = ReplayBuffer(2, 1, capacity=5)
    for s in range(7):
        _add(buf, s)
    assert len(buf) == 5 and buf.inserted == 7
    # Slots 0, 1 were overwritten by transitions 5, 6.
    assert buf.reward.tolist() == [5, 6, 2, 3, 4]
    assert sorted(buf.all().reward.tolist()) == [2, 3, 4, 5, 6]


@pytest.mark.parametrize(("start", "stop", "expected"), [
    (0, None, [2, 3, 4, 5, 6]),  # Evicted sequence numbers are skipped.
    (3, 5, [3, 4]),
    (4, None, [4, 5, 6]),
    (6, 7, [6]),
    (7, None, []),
    (5, 100, [5, 6]),
    (5, 3, []),
])
def test_chunk_by_sequence_number(start: int, stop: int | None, expected: list[int]) -> None:
    buf = ReplayBuffer(2, 1, capacity=5)
    for s in range(7):
        _add(buf, s)
    chunk = buf.chunk(start, stop)
    assert set(chunk) == set(FIELDS)
    assert chunk["reward"].tolist() == expected
    assert chunk["obs"][:, 0].tolist() == expected
    assert chunk["episode"].tolist() == [s // 3 for s in expected]


def test_add_many_equals_add_one_by_one_including_wrap() -> None:
    a, b = ReplayBuffer(2, 1, 6), ReplayBuffer(2, 1, 6)
    for s in range(10):
        _add(a, s)
    src = ReplayBuffer(2, 1, 10)
    for s in range(10):
        _add(src, s)
    b.add_many(src.chunk(0, 4))
    b.add_many(src.chunk(4, 10))
    assert a.inserted == b.inserted == 10
    for name in FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = ReplayBuffer(2, 1, 6)
    c.add_many(src.chunk(0, 10))  # A chunk larger than the capacity keeps its newest part.
    assert c.inserted == 10 and sorted(c.all().reward.tolist()) == [4, 5, 6, 7, 8, 9]


def test_seeded_sampling_is_reproducible_and_uniform() -> None:
    buf = ReplayBuffer(2, 1, 50)
    for s in range(50):
        _add(buf, s)
    x = buf.sample(64, np.random.default_rng(3))
    y = buf.sample(64, np.random.default_rng(3))
    z = buf.sample(64, np.random.default_rng(4))
    assert all(np.array_equal(u.numpy(), v.numpy()) for u, v in zip(x, y, strict=True))
    assert not np.array_equal(x.reward.numpy(), z.reward.numpy())
    # Each sampled row is one whole transition (fields stay aligned).
    assert np.array_equal(x.obs[:, 0].numpy(), x.reward.numpy())
    assert np.array_equal(x.next_obs[:, 0].numpy(), x.reward.numpy() + 0.5)
    counts = np.bincount(buf.sample_indices(50_000, np.random.default_rng(0)), minlength=50)
    assert counts.min() > 800 and counts.max() < 1200  # Mean 1000, sd ≈ 31.
    with pytest.raises(ValueError):
        ReplayBuffer(2, 1, 5).sample(1, np.random.default_rng(0))


@pytest.mark.parametrize("k", [1, 3])
def test_a_stacked_sample_is_each_generators_own_sample(k: int) -> None:
    """K minibatches gathered at once: what sampling each stream alone gives, the streams left alike."""
    buf = ReplayBuffer(2, 1, 40)
    for s in range(55):  # Wrapped: storage order is not sequence order.
        _add(buf, s, terminated=s % 4 == 0)
    one_by_one = [np.random.default_rng([7, m]) for m in range(k)]
    at_once = [np.random.default_rng([7, m]) for m in range(k)]
    for _ in range(2):  # The second round starts from the states the first left.
        ref = Batch.stack([buf.sample(16, rng) for rng in one_by_one])
        got = stacked_sample(buf, 16, at_once)
        for name, x, y in zip(Batch._fields, ref, got, strict=True):
            assert x.shape == y.shape and x.shape[:2] == (k, 16), name
            assert torch.equal(x, y), name
    assert [r.bit_generator.state for r in one_by_one] == [r.bit_generator.state for r in at_once]
    with pytest.raises(ValueError, match="at least one generator"):
        stacked_sample(buf, 16, [])
    with pytest.raises(ValueError, match="empty"):
        stacked_sample(ReplayBuffer(2, 1, 5), 1, [np.random.default_rng(0)])


def test_truncation_is_not_termination_in_the_batch() -> None:
    buf = ReplayBuffer(2, 1, 10)
    _add(buf, 0, terminated=True)
    _add(buf, 1, truncated=True)
    _add(buf, 2)
    batch = buf.all()
    assert batch.terminated.tolist() == [1.0, 0.0, 0.0]  # Only termination stops the bootstrap.
    assert buf.truncated[:3].tolist() == [0.0, 1.0, 0.0]


def test_save_load_equality(tmp_path: Path) -> None:
    buf = ReplayBuffer(3, 2, 8)
    for s in range(11):
        _add(buf, s, terminated=s % 4 == 0, truncated=s % 5 == 0)
    buf.save(tmp_path / "buf.npz")
    other = ReplayBuffer(3, 2, 8)
    other.load(tmp_path / "buf.npz")
    assert other.inserted == 11 and len(other) == 8
    for name in FIELDS:
        assert np.array_equal(getattr(buf, name), getattr(other, name)), name
    for start in (0, 5, 9):
        for name, v in buf.chunk(start).items():
            assert np.array_equal(v, other.chunk(start)[name])
    a, b = buf.sample(16, np.random.default_rng(1)), other.sample(16, np.random.default_rng(1))
    assert all(np.array_equal(u.numpy(), v.numpy()) for u, v in zip(a, b, strict=True))
    with pytest.raises(ValueError):
        ReplayBuffer(3, 2, 9).load(tmp_path / "buf.npz")
