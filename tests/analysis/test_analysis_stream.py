"""The replay order of tandem experiments: streaming order, the shuffled permutation, the held-out reveal."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from avtd_dist.analysis import dataset, stream, tandem
from avtd_dist.config import ConfigError, SACConfig


def test_streaming_is_collection_order() -> None:
    assert stream.stream_order(5, "streaming").tolist() == [0, 1, 2, 3, 4]


def test_shuffled_is_one_fixed_true_permutation() -> None:
    a = stream.stream_order(1000, "shuffled", shuffle_seed=3)
    assert np.array_equal(np.sort(a), np.arange(1000))  # Each transition exactly once.
    assert np.array_equal(a, stream.stream_order(1000, "shuffled", shuffle_seed=3))  # Fixed by the seed.
    assert not np.array_equal(a, stream.stream_order(1000, "shuffled", shuffle_seed=4))
    assert not np.array_equal(a, np.arange(1000))
    with pytest.raises(ValueError, match="mode must be one of"):
        stream.stream_order(3, "sorted")  # type: ignore[arg-type]


def test_streaming_reveals_heldout_once_the_stream_passes_it() -> None:
    # Collection: train 0 1 | held 2 3 | train 4 5 | held 6 | train 7.
    train = np.array([0, 1, 4, 5, 7])
    held = np.array([2, 3, 6])
    assert stream.heldout_visible(train, held, "streaming").tolist() == [0, 0, 2, 2, 3]
    assert stream.heldout_visible(train, held, "streaming", growing=False).tolist() == [3] * 5


def test_shuffled_reveals_heldout_in_proportion() -> None:
    counts = stream.heldout_visible(np.array([3, 0, 2, 1]), np.array([5, 4]), "shuffled")
    assert counts.tolist() == [0, 1, 1, 2]


def test_offline_agents_get_fn_except_droq() -> None:
    assert [tandem.offline_name(a) for a in ("none", "ln", "wd0.01", "droq0.01", "fn", "do0.03")] == \
        ["fn", "ln+fn", "wd0.01+fn", "droq0.01", "fn", "do0.03+fn"]


def test_bad_tandem_config_names_the_field() -> None:
    with pytest.raises(ConfigError, match="utd"):
        tandem.TandemConfig(dataset="x", utds=(1, 1))
    with pytest.raises(ConfigError, match="mode"):
        tandem.TandemConfig(dataset="x", mode="sorted")  # type: ignore[arg-type]


@pytest.mark.parametrize("mode", ["streaming", "shuffled"])
def test_tandem_replays_every_transition_once_in_order(tiny_dataset: Path, mode: str) -> None:
    data = dataset.load(tiny_dataset)
    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode=mode, utds=(2,), agents=("none", "droq0.01"),
                                 warmup=300, eval_every=200, eval_episodes=1, mc_trajectories=1, shuffle_seed=5,
                                 sac=SACConfig(hidden_dims=(16, 16), batch_size=16, backup="deterministic"))
    buffers: list = []
    records = tandem.run_utd(config, 2, data, buffers=buffers)
    train, held = buffers
    order = stream.stream_order(len(data), mode, 5)
    np.testing.assert_array_equal(train.reward[: len(train)], data.train["reward"][order])
    np.testing.assert_array_equal(train.obs[: len(train)], data.train["obs"][order])
    assert len(held) == len(data.heldout["reward"])  # Whole held-out set visible by the end.
    assert [r["step"] for r in records] == [200, 200, 400, 400]
    assert {r["agent"] for r in records} == {"fn", "droq0.01"}
    last = records[-1]
    assert last["updates"] == 2 * (400 - 300)
    for key in ("eval_return", "train_td", "valid_td", "q_gap", "mc_bias"):
        assert np.isfinite(last[key]), key
    early = [r for r in records if r["step"] == 200]
    if mode == "streaming":
        assert all(r["heldout_visible"] == 0 for r in early)  # Held-out episode 1 comes after step 200.
    else:
        assert all(r["heldout_visible"] == 100 for r in early)


def test_a_limit_stops_the_stream(tiny_dataset: Path) -> None:
    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode="streaming", utds=(1,), limit=150, warmup=100,
                                 eval_every=1000, eval_episodes=1, mc_trajectories=1,
                                 sac=SACConfig(hidden_dims=(8,), batch_size=8, backup="deterministic"))
    records = tandem.run_utd(config, 1)
    assert [r["step"] for r in records] == [150] and records[0]["updates"] == 50
    assert dataclasses.replace(config, limit=None).limit is None


def test_a_reset_agent_resets_in_the_offline_stream(tiny_dataset: Path) -> None:
    # reset150 re-initializes every 150 replayed transitions, as maybe_reset(env_steps) does online.
    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode="shuffled", utds=(1,), agents=("reset150", "none"),
                                 warmup=100, eval_every=200, eval_episodes=1, mc_trajectories=1,
                                 sac=SACConfig(hidden_dims=(8,), batch_size=8, backup="deterministic"))
    records = tandem.run_utd(config, 1)
    resets = {(r["agent"], r["step"]): r["resets"] for r in records}
    assert resets == {("reset150+fn", 200): 1, ("reset150+fn", 400): 2, ("fn", 200): 0, ("fn", 400): 0}


@pytest.mark.parametrize("mode", ["streaming", "shuffled"])
def test_a_limited_replay_is_a_prefix_of_the_full_one(tiny_dataset: Path, mode: str) -> None:
    data = dataset.load(tiny_dataset)
    n, h = len(data), len(data.heldout["reward"])  # 400 training and 200 held-out transitions: T H T.
    train_at, held_at = data.train["order"], data.heldout["order"]  # Positions in the run's collection order.
    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode=mode, shuffle_seed=2)
    order, h_order, visible = tandem.replay_plan(config, data)
    # Every held-out transition joins exactly once.
    np.testing.assert_array_equal(np.sort(h_order), np.arange(h))
    if mode == "streaming":
        # Held-out transitions join in the order they were collected, each once the stream has passed
        # the point where it was collected: then exactly those collected before the furthest streamed
        # training transition are in the held-out buffer.
        np.testing.assert_array_equal(h_order, np.argsort(held_at, kind="stable"))
        for t in range(n):
            reached = train_at[order[: t + 1]].max()
            assert set(h_order[: visible[t]].tolist()) == set(np.flatnonzero(held_at < reached).tolist()), t
        assert visible[n // 2 - 1] == 0 and visible[n // 2] == h  # All at once, when the stream passes episode 1.
    else:
        # One fixed random joining order (set by the shuffle seed), revealed in proportion to the stream:
        # after t steps, the largest count whose share of the held-out set is at most t / n.
        assert not np.array_equal(h_order, np.arange(h))
        again = tandem.replay_plan(config, data)[1]
        other = tandem.replay_plan(dataclasses.replace(config, shuffle_seed=3), data)[1]
        assert np.array_equal(again, h_order) and not np.array_equal(other, h_order)
        steps = np.arange(1, n + 1)
        assert np.all(visible * n <= h * steps) and np.all((visible + 1) * n > h * steps)
    assert visible[-1] == h
    cut, h_cut, v_cut = tandem.replay_plan(dataclasses.replace(config, limit=250), data)
    np.testing.assert_array_equal(cut, order[:250])
    np.testing.assert_array_equal(h_cut, h_order)  # The limit cuts the stream, not the held-out order.
    # The held-out set revealed by step 250 is what the full replay reveals by then, not all of it.
    np.testing.assert_array_equal(v_cut, visible[:250])
    if mode == "shuffled":
        assert v_cut[-1] == 125 < h  # 250 of 400 steps: 5/8 of the 200 held-out transitions.
