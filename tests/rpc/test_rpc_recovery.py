"""Failures and abandonment leave nothing half done: retried Act, whole batches, checkpoints, honest records."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from rpc_helpers import small_config

from avtd_dist import checkpoint, rundir
from avtd_dist.config import AVTDConfig
from avtd_dist.rpc.bridge import Bridge
from avtd_dist.rpc.client import Client, transition
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.security import Security
from avtd_dist.rpc.server import build_server, shutdown
from avtd_dist.runners.serial import SerialRunner

OBS = np.array([1.0, 0.0, 0.5], np.float32)


def steps(episode: int, start: int, n: int, end: bool = False) -> list[pb.Transition]:
    return [transition(episode, start + i, OBS * (start + i), np.array([0.1], np.float32), -float(start + i),
                       OBS, False, end and i == n - 1) for i in range(n)]


def refused(call) -> grpc.RpcError:  # noqa: ANN001
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value


def until(predicate, timeout: float = 20.0) -> None:  # noqa: ANN001
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "condition not reached in time"
        time.sleep(0.02)


def block_learners(bridge: Bridge, seconds: float) -> threading.Timer:
    """Holds the model lock (the learners' worker and every forward pass need it) for `seconds`."""
    bridge.model_lock.acquire()
    timer = threading.Timer(seconds, bridge.model_lock.release)
    timer.start()
    return timer


@pytest.mark.parametrize("tolerance", [0, 10_000])
def test_an_abandoned_episode_does_not_stop_periodic_checkpoints(serve, tmp_path, tolerance):
    cfg = small_config(str(tmp_path / "run"), warmup=10, steps=200, eval_every=1000, checkpoint_every=20)
    served = serve(cfg, tolerance=tolerance)
    with served.client() as c:
        abandoned = c.begin_episode().episode_id
        c.send(steps(abandoned, 0, 3))  # Its client went away: it stays open.
        ep = c.begin_episode().episode_id
        # With slack the env could run ahead of the learners forever; the due checkpoint holds new data.
        timer = block_learners(served.bridge, 0.5) if tolerance else None
        assert c.send(steps(ep, 0, 30)).env_steps == 33
        if timer is not None:
            timer.join()
        until(lambda: c.status().learner.pending_steps == 0)
    # Written at step 20, the first past checkpoint_every, with the learners caught up to it.
    state = checkpoint.load(tmp_path / "run" / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE)
    assert state["env_steps"] == 20 and state["train"]["inserted"] == 20
    runner = SerialRunner(cfg, tmp_path / "run")
    assert runner.load_checkpoint()
    assert [lr.updates for lr in runner.learners] == [cfg.utd * (20 - cfg.warmup)] * len(runner.learners)
    # A resume knows no open episode: both are refused by name, and a new one continues the schedule.
    running = build_server(Bridge(runner, tolerance=tolerance), Security(bind="127.0.0.1:0"))
    try:
        with Client(f"127.0.0.1:{running.port}", timeout=10) as c:
            for episode, step in ((abandoned, 3), (ep, 17)):
                err = refused(lambda e=episode, s=step: c.send(steps(e, s, 1)))
                assert err.code() == grpc.StatusCode.FAILED_PRECONDITION and "not an open episode" in err.details()
            assert c.begin_episode().episode_id == ep + 1
            assert c.send(steps(ep + 1, 0, 2)).env_steps == 22
    finally:
        running.servicer.bridge.stop(checkpoint=False)
        shutdown(running, grace=0.5)


def test_a_timed_out_act_is_answered_on_retry_with_the_same_choice(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run"), warmup=5, steps=200, eval_every=1000))
    bridge = served.bridge
    with served.client() as c, served.client(timeout=0.5) as short:
        ep = c.begin_episode().episode_id
        c.send(steps(ep, 0, 5))
        until(lambda: c.status().learner.pending_steps == 0)  # Past the warm-up: Act needs a forward pass.
        bridge.model_lock.acquire()
        try:
            assert refused(lambda: short.act(ep, 5, OBS)).code() == grpc.StatusCode.DEADLINE_EXCEEDED
            time.sleep(0.5)  # The server's own wait on the batcher has given up as well.
        finally:
            bridge.model_lock.release()
        action, r = c.act(ep, 5, OBS)
    assert not r.random and action.shape == (1,) and np.all(np.abs(action) <= 1)
    assert bridge.runner.selector.counts.sum() == 1  # The ε-rule chose once for step 5, not once per try.
    assert bridge.batcher.requests == 1  # One forward pass: the retry waited on the first one.


def test_an_act_whose_forward_pass_failed_is_computed_again_on_retry(serve, tmp_path):
    """The first forward pass for step 5 raises (an injected fault in the policy call); the client
    gets an error, and its retry gets a fresh pass for the same ε-rule choice, not the stored error."""
    served = serve(small_config(str(tmp_path / "run"), warmup=5, steps=200, eval_every=1000))
    bridge = served.bridge
    real, failures = bridge.batcher.forward, []

    def fails_once(agent: int, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if not failures:
            failures.append(agent)
            raise RuntimeError("injected: the policy's forward pass failed")
        return real(agent, obs, deterministic)

    bridge.batcher.forward = fails_once
    with served.client() as c:
        ep = c.begin_episode().episode_id
        c.send(steps(ep, 0, 5))
        until(lambda: c.status().learner.pending_steps == 0)  # Past the warm-up: Act needs a forward pass.
        err = refused(lambda: c.act(ep, 5, OBS))
        # A failure that is no refusal: INTERNAL, the details naming the method, the type and the message.
        assert err.code() == grpc.StatusCode.INTERNAL, err
        assert err.details() == "Act: RuntimeError: injected: the policy's forward pass failed", err
        action, r = c.act(ep, 5, OBS)
        assert not r.random and action.shape == (1,) and np.all(np.abs(action) <= 1)
        assert r.agent_index == failures[0]  # The same agent as the failed pass.
        assert bridge.runner.selector.counts.sum() == 1  # The ε-rule chose once for step 5.
        assert bridge.batcher.requests == 2  # The failed pass and the retry's.
        # The server keeps serving the episode: the next step and its transition go through.
        c.send(steps(ep, 5, 1))
        c.act(ep, 6, OBS)


def test_a_transition_batch_whose_insert_raised_gets_internal_and_is_sent_again(serve, tmp_path):
    """An exception that is no refusal (an injected fault in the bridge's insert) ends the stream with
    INTERNAL naming the method and the error, and the server keeps serving: the same batch sent again
    goes in."""
    served = serve(small_config(str(tmp_path / "run"), warmup=5, steps=200, eval_every=1000))
    bridge = served.bridge
    real, failures = bridge.add, []

    def fails_once(batch, timeout=None):  # noqa: ANN001, ANN202
        if not failures:
            failures.append(len(batch))
            raise KeyError("injected")
        return real(batch, timeout)

    bridge.add = fails_once
    with served.client() as c:
        ep = c.begin_episode().episode_id
        err = refused(lambda: c.send(steps(ep, 0, 3)))
        assert err.code() == grpc.StatusCode.INTERNAL, err
        assert err.details() == "SendTransitions: KeyError: 'injected'", err
        assert failures == [3]
        c.send(steps(ep, 0, 3))
        until(lambda: c.status().env_steps == 3)


def test_a_batch_that_outlives_its_deadline_goes_in_whole(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run"), warmup=1000, steps=200, eval_every=1000))
    with served.client() as c, served.client(timeout=0.5) as short:
        ep = c.begin_episode().episode_id
        timer = block_learners(served.bridge, 2.5)  # Tolerance 0: each step waits for the previous one.
        # The learners were caught up, so the batch's one wait that may give up passes at once: the server
        # never refuses it (no UNAVAILABLE) and the client's own deadline is what ends the call.
        assert refused(lambda: short.send(steps(ep, 0, 4))).code() == grpc.StatusCode.DEADLINE_EXCEEDED
        # Committed: step 0 is in and step 1 waits on the learners, past the deadline.
        status = c.status()
        assert (status.env_steps, status.learner.pending_steps) == (1, 1)
        timer.join()
        until(lambda: c.status().env_steps == 4)
        # The client can tell: resending names the step after the batch; the next batch continues.
        err = refused(lambda: c.send(steps(ep, 0, 4)))
        assert err.code() == grpc.StatusCode.FAILED_PRECONDITION and "expects step 4" in err.details()
        assert c.send(steps(ep, 4, 2)).env_steps == 6


def test_records_with_slack_carry_the_step_and_counts_they_were_due_at(serve, tmp_path):
    cfg = small_config(str(tmp_path / "run"), warmup=5, steps=200, eval_every=10,
                       avtd=AVTDConfig(heldout_every=1, validate_every=50, train_td_samples=16))
    served = serve(cfg, tolerance=10_000)
    with served.client() as c:
        episodes = [c.begin_episode() for _ in range(4)]  # heldout_every=1: train, held out, train, held out.
        assert [e.split for e in episodes] == [pb.SPLIT_TRAIN, pb.SPLIT_HELDOUT] * 2
        ids = [e.episode_id for e in episodes]
        timer = block_learners(served.bridge, 2.0)  # Long enough for the four sends below on a loaded machine.
        c.send(steps(ids[0], 0, 6, end=True))  # Env steps 1-6: train.
        c.send(steps(ids[1], 0, 8, end=True))  # 7-14: held out.
        c.send(steps(ids[2], 0, 8, end=True))  # 15-22: train.
        c.send(steps(ids[3], 0, 4))  # 23-26: held out, still open.
        assert c.status().learner.pending_steps == 26  # The env ran 26 steps ahead of the learners.
        timer.join()
        until(lambda: c.status().learner.pending_steps == 0)
        live = c.status()
    # The live counts are past both records, so a record that read them would differ from its step's.
    assert (live.train_transitions, live.heldout_transitions, live.train_episodes, live.heldout_episodes) == \
        (14, 12, 2, 1)
    records = served.bridge.runner.log.read()
    assert [r["env_steps"] for r in records] == [10, 20]
    assert [r["train_transitions"] for r in records] == [6, 12]
    assert [r["heldout_transitions"] for r in records] == [4, 8]
    assert [r["train_episodes"] for r in records] == [1, 1]
    assert [r["heldout_episodes"] for r in records] == [0, 1]
    for r in records:  # The updates due at that step, as the serial loop would have done them.
        assert {a["updates"] for a in r["agents"].values()} == {cfg.utd * (r["train_transitions"] - cfg.warmup)}


def test_status_reports_a_zero_return_as_zero(serve, tmp_path):
    served = serve()
    with served.client() as c:
        assert np.isnan(c.status().last_eval_return)  # No evaluation yet.
        served.bridge.runner.last_eval = {"eval_return": 0.0}  # As a resumed checkpoint could hold it.
        assert c.status().last_eval_return == 0.0


@pytest.mark.parametrize("holder", ["socket", "grpc"])
def test_serve_on_a_taken_port_is_a_one_line_usage_error(serve, tmp_path, holder):
    if holder == "grpc":  # Another avtd-dist server: with SO_REUSEPORT the two would share the port.
        port, sock = serve().running.port, None
    else:
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
    run = tmp_path / "taken"
    env = {k: v for k, v in os.environ.items() if k != "AVTD_TOKEN"}
    try:
        done = subprocess.run(
            [str(Path(sys.executable).parent / "avtd-dist"), "serve", "--bind", f"127.0.0.1:{port}",
             "--port-file", str(tmp_path / "port"), "--preset", "demo", "--steps", "100", "--run-dir", str(run)],
            env=env, capture_output=True, text=True, timeout=60)
    finally:
        if sock is not None:
            sock.close()
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert f"avtd-dist: error: bind: cannot listen on 127.0.0.1:{port}" in done.stderr.strip().splitlines()[-1]
    assert not run.exists() and not (tmp_path / "port").exists()
