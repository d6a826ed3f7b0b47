"""The service's protocols as plain classes, without Ray: the env worker against fakes, and the whole
service (env loop, replay, learner loops, selector loop, evaluator) on threads in one process."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading

import numpy as np
from fakes import FakeLearner, FlakyReplay, ThreadPeer

from avtd_dist import rundir
from avtd_dist.config import learner_groups
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.service.env_core import EnvCore
from avtd_dist.service.env_loop import EnvLoop
from avtd_dist.service.evaluator import EvaluatorCore, gather_snapshots
from avtd_dist.service.learner_core import LearnerCore
from avtd_dist.service.learner_loop import LearnerLoop
from avtd_dist.service.peers import LocalPeer
from avtd_dist.service.replay_actor import ReplayServer
from avtd_dist.service.replay_store import ReplayStore
from avtd_dist.service.selector_loop import SelectorLoop

FRESH = ReplayStore(1, 1, 1, None, 1).worker_state()


def no_sleep(_: float) -> None:
    return None


def env_setup(config, replay_peer=None, learners=None):  # noqa: ANN001, ANN201
    core = EnvCore(config, FRESH)
    server = ReplayServer(core.obs_dim, core.act_dim, config.steps, None, 64)
    fakes = learners if learners is not None else [
        FakeLearner({k: v.clone() for k, v in a.state_dict().items()}) for a in core.bank.actors]
    loop = EnvLoop(config, core, replay_peer(server) if replay_peer else LocalPeer(server),
                   [LocalPeer(f) for f in fakes], sleep=no_sleep)
    return loop, server, fakes


def test_protocol_modules_import_no_ray():
    code = ("import sys; import avtd_dist.service.env_loop, avtd_dist.service.learner_loop, "
            "avtd_dist.service.selector_loop, avtd_dist.service.evaluator, avtd_dist.service.replay_actor, "
            "avtd_dist.service.restore; assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_resend_delivers_every_record_once_in_order_through_a_flaky_replay(make_config):
    config = make_config(steps=300, service=dataclasses.replace(make_config().service, tolerance=10**6,
                                                                weight_sync_every=10, chunk_size=7))
    clean, clean_server, _ = env_setup(config)
    clean.run()
    flaky, server, _ = env_setup(config, replay_peer=lambda s: FlakyReplay(s, "aflal"))
    flaky.run()
    assert flaky.finished and server.store.n == config.steps == clean_server.store.n
    assert server.store.duplicates > 0  # Lost answers made the loop send records the replay had.
    assert flaky.core.resend.acked == config.steps
    for k, v in clean_server.store.timeline.items():
        np.testing.assert_array_equal(server.store.timeline[k], v)
    rows = np.arange(clean_server.store.train.available)
    assert server.store.train.available == len(rows) > 0
    np.testing.assert_array_equal(server.store.train.field("obs", rows), clean_server.store.train.field("obs", rows))
    assert sorted(server.store.events) == sorted(clean_server.store.events) == [200, 300]


def test_rate_limit_waits_until_the_learners_are_within_tolerance(make_config):
    config = make_config(service=dataclasses.replace(make_config().service, tolerance=3, weight_sync_every=10))
    loop, _, (a, b) = env_setup(config)
    a.speed = b.speed = 2  # Each sync call brings a learner at most 2 updates closer.
    loop.core.train_inserted = config.warmup + 20  # UTD 1: 20 updates due; tolerance 3: 17 needed.
    loop.rate_limit()
    assert loop.updates == [17, 17] == [a.updates, b.updates]
    assert len(a.calls) == 9 and all(c[1] == 17 for c in a.calls)  # 0 → 17 at 2 per call.
    assert not loop.limiter.env_must_wait(loop.core.train_inserted, loop.updates)


def test_a_silent_learner_is_not_waited_for_until_it_answers(make_config):
    config = make_config(service=dataclasses.replace(make_config().service, tolerance=3, weight_sync_every=10))
    core = EnvCore(config, FRESH)
    weights = [{k: v.clone() for k, v in a.state_dict().items()} for a in core.bank.actors]
    up, down = FakeLearner(weights[0]), FakeLearner(weights[1], down=10**6)
    loop, _, _ = env_setup(config, learners=[up, down])
    loop.core.train_inserted = config.warmup + 20
    loop.rate_limit()  # Returns: the down learner is not live.
    assert loop.live() == [0] and loop.updates[0] >= 17 and loop.updates[1] == 0
    down.down = 0
    loop.retry_at[1] = 0.0  # Its retry time has come: it is asked, answers, and counts again.
    loop.rate_limit()
    assert loop.live() == [0, 1] and loop.updates[1] >= 17


def test_in_lockstep_a_down_learner_is_waited_for_until_it_is_back(make_config, monkeypatch):
    import avtd_dist.service.env_loop as env_loop

    monkeypatch.setattr(env_loop, "DOWN_RETRY_S", 0.01)
    config = make_config(steps=40, avtd=dataclasses.replace(make_config().avtd, selection="random"))
    core = EnvCore(config, FRESH)
    weights = [{k: v.clone() for k, v in a.state_dict().items()} for a in core.bank.actors]
    up, down = FakeLearner(weights[0]), FakeLearner(weights[1])
    loop, _, _ = env_setup(config, learners=[up, down])
    assert loop.lockstep
    down.down = 10**9  # Down from the start of step 1 …
    done = threading.Event()
    runner = threading.Thread(target=lambda: (loop.run(), done.set()), daemon=True)
    runner.start()
    assert not done.wait(0.5) and loop.core.env_steps == 1  # … so the env worker waits at step 1.
    down.down = 0  # Back (restarted from its checkpoint, caught up).
    assert done.wait(30) and loop.core.env_steps == 40
    asked = [c[0] for c in down.calls if c[2]]
    assert asked[-40:] == list(range(1, 41))  # Then every step with it again, none skipped.


def test_weights_sync_every_n_steps_and_lockstep_waits_for_every_step(make_config):
    config = make_config(steps=120, service=dataclasses.replace(make_config().service, tolerance=10**6,
                                                                weight_sync_every=10))
    loop, _, (a, _) = env_setup(config)
    loop.run()
    assert sum(1 for c in a.calls if c[2]) == 1 + 120 // 10  # The start, then every 10 steps.
    lock = make_config(steps=60, avtd=dataclasses.replace(make_config().avtd, selection="random"))
    loop, _, (a, _) = env_setup(lock)
    assert loop.lockstep
    loop.run()
    assert [c[0] for c in a.calls if c[0]] == list(range(1, 61))  # Waited for each step s in turn.


def test_an_older_score_push_does_not_replace_a_newer_one(make_config):
    loop, _, _ = env_setup(make_config())
    loop.set_scores(100, [1.0, 2.0], (5, 2))
    loop.set_scores(50, [2.0, 1.0], (5, 1))  # Overtaken on the way: ignored.
    loop.apply_scores()
    assert loop.core.score_tag == 100 and loop.core.selector.greedy == 0
    loop.set_scores(50, [2.0, 1.0], (6, 1))  # A restarted selector (a later incarnation) is followed.
    loop.apply_scores()
    assert loop.core.score_tag == 50 and loop.core.selector.greedy == 1


def run_service_in_process(config, block_size: int) -> list[dict]:  # noqa: ANN001
    """Every component of the service with its real protocol, each on its own thread, peers in-process."""
    env_core = EnvCore(config, FRESH)
    obs_dim, act_dim = env_core.obs_dim, env_core.act_dim
    replay = ReplayServer(obs_dim, act_dim, config.steps, None, block_size)
    learners = [LearnerLoop(LearnerCore(config, j, g, obs_dim, act_dim, block_size, None), LocalPeer(replay))
                for j, g in enumerate(learner_groups(config))]
    peers = [ThreadPeer(lr) for lr in learners]
    env = EnvLoop(config, env_core, LocalPeer(replay), peers)
    selector = SelectorLoop(config, peers, ThreadPeer(env))
    threads = [threading.Thread(target=x.run, daemon=True) for x in (*learners, selector)]
    for t in threads:
        t.start()
    try:
        env.run()
        evaluator = EvaluatorCore(config, obs_dim, act_dim)
        records = [evaluator.record(point, gather_snapshots(peers, t), 0.0) for t, point in replay.eval_points(-1)]
    finally:
        for x in (*learners, selector):
            x.stopping = True
        for t in threads:
            t.join(10)
    assert env.finished and all(lr.core.steps_done == config.steps for lr in learners)
    return records


def test_the_service_in_lockstep_computes_what_the_serial_runner_computes(tmp_path, make_config):
    config = make_config(steps=300, eval_every=150, warmup=60)
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "serial")))
    SerialRunner(config, run).run()
    serial = rundir.MetricsLog(run).read()
    ours = [rundir._clean(r) for r in run_service_in_process(config, block_size=64)]
    assert [r["env_steps"] for r in ours] == [150, 300]
    assert ours[-1]["greedy_agent"] is not None  # Selection happened, so the comparison means something.
    for a, b in zip(serial, ours, strict=True):
        assert {k: v for k, v in a.items() if k != "wall_time_s"} == {k: v for k, v in b.items() if k != "wall_time_s"}


def test_the_analysis_exports_a_ray_run_directory_from_its_persisted_replay(tmp_path, make_config):
    from avtd_dist.analysis import dataset

    config = make_config(steps=300, service=dataclasses.replace(make_config().service, tolerance=10**6,
                                                                weight_sync_every=10))
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "run")))
    core = EnvCore(config, FRESH)
    server = ReplayServer(core.obs_dim, core.act_dim, config.steps, str(run / rundir.CHECKPOINTS / rundir.REPLAY_DIR),
                          64)
    fakes = [FakeLearner({k: v.clone() for k, v in a.state_dict().items()}) for a in core.bank.actors]
    EnvLoop(config, core, LocalPeer(server), [LocalPeer(f) for f in fakes], sleep=no_sleep).run()
    data = dataset.export_run(run)
    check = server.store.check()
    assert data.header["env_steps"] == 300 and data.header["counts"] == {"train": check["train"],
                                                                         "heldout": check["heldout"]}
    rows = np.arange(check["train"])
    np.testing.assert_array_equal(data.train["obs"], server.store.train.field("obs", rows))
    assert sorted(np.concatenate([data.train["order"], data.heldout["order"]]).tolist()) == list(range(300))


def test_a_restarted_env_worker_continues_the_episode_it_was_in(make_config):
    config = make_config(steps=600, avtd=dataclasses.replace(make_config().avtd, heldout_every=1),
                         service=dataclasses.replace(make_config().service, tolerance=10**6, weight_sync_every=10))
    uninterrupted, full_server, _ = env_setup(config)
    uninterrupted.run()
    loop, server, fakes = env_setup(config)
    for _ in range(300):  # Killed at step 300: inside episode 1 (Pendulum's episodes are 200 steps).
        loop.core.step()
        loop.flush()
    before = loop.core.collector.open_episode()
    assert before is not None and before["episode"] == 1 and before["length"] == 100
    state = server.store.worker_state()
    restarted = EnvCore(config, state)  # As a restarted worker builds itself from the replay.
    after = restarted.collector.open_episode()
    assert after is not None and {k: after[k] for k in ("episode", "split", "length")} == {
        k: before[k] for k in ("episode", "split", "length")}
    np.testing.assert_allclose(restarted.collector.obs, loop.core.collector.obs, rtol=1e-6)  # Where it was.
    again = EnvLoop(config, restarted, LocalPeer(server), [LocalPeer(f) for f in fakes], sleep=no_sleep)
    again.run()
    # The episode boundaries, splits and counts are those of the uninterrupted run.
    for k in ("split", "done", "inserted"):
        np.testing.assert_array_equal(server.store.timeline[k], full_server.store.timeline[k])
    np.testing.assert_array_equal(server.store.episode, full_server.store.episode)
    assert server.store.worker_state()["episodes"] == full_server.store.worker_state()["episodes"]
