"""The data path without Ray: blocks sample as ReplayBuffer, replay is idempotent and durable, re-sends fill gaps."""

from __future__ import annotations

import numpy as np
import pytest

from avtd_dist.replay import FIELDS, ReplayBuffer, stacked_sample
from avtd_dist.service.blocks import BlockBuffer
from avtd_dist.service.replay_store import ReplayStore
from avtd_dist.service.resend import ResendBuffer
from avtd_dist.service.timeline import HELDOUT, TRAIN, columns

OBS, ACT = 3, 1


def records(start: int, n: int, heldout_every: int = 5, reject: set[int] | None = None) -> list[dict]:
    """Made-up per-step records; step s is held out when s // 10 % heldout_every == heldout_every - 1."""
    rng = np.random.default_rng(start)
    out = []
    for s in range(start, start + n):
        ep = s // 10
        out.append({"obs": rng.normal(size=OBS), "action": rng.uniform(-1, 1, ACT), "reward": float(s),
                    "next_obs": rng.normal(size=OBS), "terminated": 0.0, "truncated": float(s % 10 == 9),
                    "episode": ep, "split": HELDOUT if ep % heldout_every == heldout_every - 1 else TRAIN,
                    "inserted": s not in (reject or set()), "agent": s % 2, "done": s % 10 == 9})
    return out


def chunk(start: int, n: int, **kw) -> dict[str, np.ndarray]:  # noqa: ANN003
    return columns(records(start, n, **kw), OBS, ACT)


def test_blocks_sample_exactly_like_the_replay_buffer():
    ref, blocks = ReplayBuffer(OBS, ACT, 1000), BlockBuffer(OBS, ACT, block_size=64)
    data = chunk(0, 300)
    ref.add_many({k: data[k] for k in FIELDS})
    blocks.append({k: data[k] for k in FIELDS})
    assert len(blocks.blocks) == 4 and blocks.tail_len == 300 - 256
    a = ref.sample(128, np.random.default_rng(1))
    b = blocks.sample(128, np.random.default_rng(1))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.numpy(), y.numpy())
    # A fused learner's K minibatches at once: the same rows, sealed blocks and open tail alike.
    a = stacked_sample(ref, 128, [np.random.default_rng([2, m]) for m in range(3)])
    b = stacked_sample(blocks, 128, [np.random.default_rng([2, m]) for m in range(3)])
    assert a.obs.shape == (3, 128, OBS)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.numpy(), y.numpy())
    with pytest.raises(ValueError, match="empty"):
        stacked_sample(BlockBuffer(OBS, ACT, 64), 1, [np.random.default_rng(0)])


def test_replica_follows_the_replay_incrementally():
    src, replica = BlockBuffer(OBS, ACT, 64), BlockBuffer(OBS, ACT, 64)
    data = chunk(0, 500)
    for lo, hi in [(0, 10), (10, 70), (70, 71), (71, 200), (200, 500)]:
        src.append({k: data[k][lo:hi] for k in FIELDS})
        handles, tail = src.since(len(replica.blocks), replica.available)
        replica.extend(list(handles), tail)
        assert replica.available == src.available == hi
    idx = np.arange(500)
    assert np.array_equal(replica.field("reward", idx), data["reward"])
    assert replica.private_bytes() == src.private_bytes()  # Only the open tail is a replica's own.


def test_insert_is_idempotent_and_refuses_gaps(tmp_path):
    store = ReplayStore(OBS, ACT, 200, tmp_path, block_size=64)
    assert store.insert(0, chunk(0, 30)) == 30
    assert store.insert(0, chunk(0, 30)) == 30  # A re-send of the same records: ignored.
    assert store.insert(40, chunk(40, 10)) == 30  # Past a gap: refused, the ack says where to go on.
    assert store.insert(20, chunk(20, 30)) == 50  # Overlapping: only the new part is taken.
    assert store.duplicates == 40
    check = store.check()
    assert check["env_steps"] == 50 and check["consistent"] and check["no_gaps"]
    assert store.train.available + store.heldout.available == 50
    assert np.array_equal(store.train.chunk(0, 40)["reward"], np.arange(40, dtype=np.float32))


def test_replay_restart_reloads_everything_it_acknowledged(tmp_path, monkeypatch):
    import avtd_dist.service.replay_store as rs

    monkeypatch.setattr(rs, "COMPACT_EVERY", 3)  # Exercise the snapshot + segments path too.
    store = ReplayStore(OBS, ACT, 500, tmp_path, block_size=64)
    for s in range(0, 100, 10):
        store.insert(s, chunk(s, 10, reject={33}), {s + 10: {"env_steps": s + 10}} if s % 50 == 40 else None)
    # An evaluation point sent alone (after its step's records) and the next records share a first seq.
    store.insert(100, chunk(100, 0), {100: {"env_steps": 100}})
    store.insert(100, chunk(100, 5))
    again = ReplayStore(OBS, ACT, 500, tmp_path, block_size=64)
    reloaded, live = again.worker_state(), store.worker_state()
    assert again.n == 105
    assert {k: v for k, v in reloaded.items() if k != "open_episode"} == {
        k: v for k, v in live.items() if k != "open_episode"}
    opened, expected = reloaded["open_episode"], live["open_episode"]  # The episode left open at step 105.
    assert (opened is None) == (expected is None)
    if expected is not None:
        assert {k: opened[k] for k in ("episode", "split", "return")} == {
            k: expected[k] for k in ("episode", "split", "return")}
        np.testing.assert_array_equal(opened["actions"], expected["actions"])
        np.testing.assert_array_equal(opened["next_obs"], expected["next_obs"])
    assert [t for t, _ in again.eval_points(0)] == [50, 100]
    for name in FIELDS:
        assert np.array_equal(again.train.chunk(0, 10**6)[name], store.train.chunk(0, 10**6)[name])
    assert again.worker_state()["nan_rejections"] == 1 and again.worker_state()["next_episode"] == 11


def test_the_env_workers_streams_are_kept_with_the_last_step_across_a_replay_restart(tmp_path, monkeypatch):
    import avtd_dist.service.replay_store as rs

    monkeypatch.setattr(rs, "COMPACT_EVERY", 3)  # Through segments, packs and the snapshot.
    store = ReplayStore(OBS, ACT, 500, tmp_path, block_size=16)
    assert store.worker_state()["streams"] is None
    for s in range(40):
        store.insert(s, chunk(s, 1), None, streams={"after": s + 1, "big": 2**100 + s})
        if s % 7 == 0:  # An old re-send (a lost acknowledgement) does not take the streams back.
            store.insert(s, chunk(s, 1), None, streams={"after": s + 1, "big": 0})
        assert store.worker_state()["streams"] == {"after": s + 1, "big": 2**100 + s}
    store.insert(35, chunk(35, 5), None, streams={"after": 999})  # All duplicates, ending before step 40.
    store.insert(40, chunk(40, 0), {40: {"env_steps": 40}})  # An events-only insert keeps them too.
    assert store.worker_state()["streams"] == {"after": 40, "big": 2**100 + 39}
    again = ReplayStore(OBS, ACT, 500, tmp_path, block_size=16)
    assert again.n == 40 and again.worker_state()["streams"] == {"after": 40, "big": 2**100 + 39}


def test_replay_persistence_writes_each_step_a_bounded_number_of_times(tmp_path, monkeypatch):
    import avtd_dist.service.replay_store as rs

    monkeypatch.setattr(rs, "COMPACT_EVERY", 4)  # Packs of 5 segments; the snapshot after 4 packs.
    written = [0]  # Step rows written to disk (segments, packs, snapshots).
    save = ReplayStore._save

    def counting_save(self, name, seq, chunk, events, streams=None):  # noqa: ANN001, ANN202
        written[0] += len(chunk["split"])
        return save(self, name, seq, chunk, events, streams)

    monkeypatch.setattr(ReplayStore, "_save", counting_save)
    store = ReplayStore(OBS, ACT, 500, tmp_path, block_size=16)
    for s in range(300):  # Lockstep: one record per insert.
        store.insert(s, chunk(s, 1, reject={77}), {s + 1: {"env_steps": s + 1}} if (s + 1) % 100 == 0 else None)
        files = [p.name.split("-")[0] for p in tmp_path.glob("*.npz")]
        assert files.count("seg") <= 4 and files.count("pack") <= 4 and files.count("snapshot.npz") <= 1
    # Rewriting the whole replay at every fold (every 5 segments) writes 300 + Σ 5k for k ≤ 60 = 9,450
    # rows; here a step is written as a segment, in a pack, and in the snapshot rewrites, which come
    # every 25 steps: 300 + 300 + Σ 25k for k ≤ 12 = 2,550 at most.
    assert written[0] <= 2550, written[0]
    again = ReplayStore(OBS, ACT, 500, tmp_path, block_size=16)
    assert again.n == 300 and again.worker_state() == store.worker_state()
    assert [t for t, _ in again.eval_points(0)] == [100, 200, 300]
    for buf in ("train", "heldout"):
        for name in FIELDS:
            assert np.array_equal(getattr(again, buf).chunk(0, 10**6)[name], getattr(store, buf).chunk(0, 10**6)[name])
    again.insert(300, chunk(300, 7))  # The reloaded store folds on from where it is.
    assert ReplayStore(OBS, ACT, 500, tmp_path, block_size=16).n == 307


def test_resend_after_a_lost_ack_and_a_replay_restart_leaves_no_gap_and_no_duplicate(tmp_path):
    sender, store = ResendBuffer(), ReplayStore(OBS, ACT, 100, tmp_path, block_size=64)
    recs = records(0, 60)
    for r in recs[:20]:
        sender.append(r)
    seq, pending, _ = sender.pending()
    sender.ack(store.insert(seq, columns(pending, OBS, ACT)))  # A: sent and acknowledged.
    for r in recs[20:35]:
        sender.append(r)
    seq, pending, _ = sender.pending()
    store.insert(seq, columns(pending, OBS, ACT))  # B: stored, but the acknowledgement is lost.
    for r in recs[35:]:
        sender.append(r)  # C: not sent yet.
    assert sender.acked == 20 and sender.next_seq == 60
    restarted = ReplayStore(OBS, ACT, 100, tmp_path, block_size=64)  # The replay dies and reloads.
    seq, pending, _ = sender.pending()
    sender.ack(restarted.insert(seq, columns(pending, OBS, ACT)))  # B and C again.
    assert sender.acked == 60 and not sender.records
    assert restarted.duplicates == 15 and restarted.n == 60 and restarted.check()["consistent"]
    got = np.sort(np.concatenate([restarted.train.chunk(0, 100)["reward"], restarted.heldout.chunk(0, 100)["reward"]]))
    assert np.array_equal(got, np.arange(60, dtype=np.float32))  # Every step once.
    with pytest.raises(ValueError):
        sender.ack(61)  # Never acknowledges what was never sent.


def test_a_restarted_env_worker_sends_the_evaluation_point_its_predecessor_lost(make_config):
    from avtd_dist.service.env_core import EnvCore

    config = make_config(steps=400, eval_every=200)
    store = ReplayStore(OBS, ACT, config.steps, None, 64)
    store.insert(0, chunk(0, 200))  # Step 200's records are in; the worker died before its event.
    assert store.worker_state()["event_at_n"] is False
    assert EnvCore(config, store.worker_state()).eval_missing  # The next incarnation makes it up.
    store.insert(200, chunk(200, 0), {200: {"env_steps": 200}})
    assert not EnvCore(config, store.worker_state()).eval_missing  # It arrived: nothing to redo.
    store.insert(200, chunk(200, 50))
    assert not EnvCore(config, store.worker_state()).eval_missing  # Step 250: no evaluation due.
    assert not EnvCore(config, ReplayStore(OBS, ACT, 1, None, 1).worker_state()).eval_missing  # A fresh run.
