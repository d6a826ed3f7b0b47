"""Status, Checkpoint, Stop and resume; the rate limiter with slack (tolerance > 0)."""

from __future__ import annotations

import math

import numpy as np
from rpc_helpers import small_config, wait_done

from avtd_dist.config import AVTDConfig
from avtd_dist.rpc.bridge import Bridge
from avtd_dist.rpc.client import transition
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.security import Security
from avtd_dist.rpc.server import build_server, shutdown
from avtd_dist.runners.serial import SerialRunner

OBS = np.array([1.0, 0.0, 0.5], np.float32)


def steps(episode: int, start: int, n: int, end: bool = False) -> list[pb.Transition]:
    return [transition(episode, start + i, OBS * (start + i), np.array([0.1], np.float32), -float(start + i),
                       OBS, False, end and i == n - 1) for i in range(n)]


def test_status_checkpoint_stop_and_resume(serve, tmp_path):
    cfg = small_config(str(tmp_path / "run"), warmup=20, steps=200, eval_every=1000,
                       avtd=AVTDConfig(heldout_every=1, validate_every=10, train_td_samples=16))
    served = serve(cfg)
    with served.client() as c:
        spec = c.spec()
        assert [a.name for a in spec.agents] == ["ln", "wd0.01"] and spec.utd == 2 and spec.env_steps == 0
        train = c.begin_episode()
        assert train.split == pb.SPLIT_TRAIN and c.send(steps(train.episode_id, 0, 30, end=True)).accepted == 30
        held = c.begin_episode()
        assert held.split == pb.SPLIT_HELDOUT and c.send(steps(held.episode_id, 0, 10, end=True)).accepted == 10
        nxt = c.begin_episode()
        c.send(steps(nxt.episode_id, 0, 5))  # Left open: a resume abandons it.
        ckpt = c.checkpoint()
        status = c.status()
        assert ckpt.env_steps == status.env_steps == 45 and ckpt.path.endswith("state.pt")
        assert (status.train_transitions, status.heldout_transitions) == (35, 10)
        assert (status.train_episodes, status.heldout_episodes, status.open_episodes) == (1, 1, 1)
        assert status.learner.alive and status.learner.pending_steps == 0 and not status.learner.error
        assert status.learner.min_updates == status.learner.updates_due == 2 * (35 - 20)
        # Validation TD was measured at step 40 (held-out data exists): every agent has a score, one is greedy.
        assert all(math.isfinite(a.valid_td) and a.updates == 30 for a in status.agents)
        assert status.greedy_agent in ("ln", "wd0.01") and sum(a.greedy for a in status.agents) == 1
        assert c.stop().env_steps == 45
    # Resume: a new bridge over the checkpoint continues the step count and the episode schedule.
    runner = SerialRunner(cfg, tmp_path / "run")
    assert runner.load_checkpoint()
    bridge = Bridge(runner)
    running = build_server(bridge, Security(bind="127.0.0.1:0"))
    try:
        from avtd_dist.rpc.client import Client

        with Client(f"127.0.0.1:{running.port}", timeout=10) as c:
            assert c.spec().env_steps == 45
            again = c.begin_episode()
            assert again.episode_id == nxt.episode_id + 1 and again.split == pb.SPLIT_HELDOUT
            assert c.send(steps(again.episode_id, 0, 3)).env_steps == 48
    finally:
        bridge.stop(checkpoint=False)
        shutdown(running, grace=0.5)


def test_tolerance_lets_the_env_run_ahead_but_the_counts_still_match(serve, tmp_path):
    cfg = small_config(str(tmp_path / "run"), warmup=16, steps=120, eval_every=1000)
    served = serve(cfg, tolerance=40)
    with served.client() as c:
        ep = c.begin_episode().episode_id
        stream = c.stream(timeout=60)
        for start in range(0, 120, 8):
            stream.send(steps(ep, start, 8, end=start == 112))
        stream.close()
        status = wait_done(c)
    assert [lr.updates for lr in served.bridge.runner.learners] == [2 * (120 - 16)] * 2
    assert status.learner.min_updates == status.learner.updates_due
