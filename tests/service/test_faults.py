"""Fault tolerance on a real local Ray instance: SIGKILL of a learner, the replay, the selector and the env worker;
a replay that stops answering (SIGSTOP) while the env worker is asked to stop.

One run, each actor's worker process killed in turn mid-run: the run still finishes its exact
step budget, the replay holds every step exactly once, and every learner's update count is
UTD × (training transitions − warm-up) within the tolerance. Each restart shows on the Prometheus
endpoint as `avtd_actor_restarts_total{component=…}` (the selector's own too, once it is back).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time

import numpy as np
import pytest
from prom_text import key, scrape

from avtd_dist import rundir
from avtd_dist.config import AVTDConfig, ServiceConfig
from avtd_dist.schedule import EpisodeSchedule
from avtd_dist.service.driver import Service, call
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.replay_store import ReplayStore

pytestmark = [pytest.mark.ray, pytest.mark.slow]

TOLERANCE = 16


def wait_for_steps(service: Service, steps: int, timeout: float = 300) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        n = call(lambda: service.replay.status.remote(), "replay")["env_steps"]
        if n >= steps:
            return n
        time.sleep(0.2)
    raise AssertionError(f"the run did not reach {steps} steps in {timeout}s")


def kill_and_await_restart(service: Service, name: str, timeout: float = 120) -> int:
    """SIGKILLs actor `name`'s worker process and waits until Ray has restarted it in a new one; its old pid."""
    pid = service.pids()[name]
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while service.pids()[name] == pid:
        assert time.monotonic() < deadline, f"{name} was not restarted"
        time.sleep(0.5)
    return pid


class RestartWatch:
    """Scrapes the endpoint every 0.3 s while the run lasts; keeps the highest restart count per series.

    A restarted selector serves the same port again; scrapes that fail meanwhile are skipped.
    """

    def __init__(self, port: int) -> None:
        self.port, self.seen, self.scrapes = port, {}, 0
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while not self.stopping.wait(0.3):
            try:
                sample = scrape(self.port)
            except OSError:
                continue
            self.scrapes += 1
            for k, v in sample.items():
                if k[0] == "avtd_actor_restarts_total":
                    self.seen[k] = max(v, self.seen.get(k, 0.0))

    def stop(self) -> dict:
        self.stopping.set()
        self.thread.join(timeout=10)
        return self.seen


def test_killed_actors_recover_without_losing_or_duplicating_a_step(ray_local, tmp_path, make_config):
    # Port 0: the OS picks the endpoint's port once; the restarted selector must bind the same one again,
    # or the watch below (scraping the port the run directory names) would miss its restart counts.
    config = make_config(
        backend="ray", steps=3000, warmup=100, eval_every=750,
        avtd=AVTDConfig(validate_every=50, heldout_every=2),
        service=ServiceConfig(tolerance=TOLERANCE, weight_sync_every=5, chunk_size=16, learner_checkpoint_every=100,
                              max_restarts=2, metrics_port=0))
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "faults")))
    config = dataclasses.replace(config, run_dir=str(run))
    service = Service(config, run, block_size=256)  # Small blocks: sealing and re-mapping happen in the run.
    service.start()
    port = rundir.metrics_endpoint(config)
    assert port, "the selector wrote RUN_DIR/metrics-endpoint"
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(record=service.run()), daemon=True)
    watch = RestartWatch(port)
    runner.start()
    killed = []
    try:
        for name, at in (("learner0", 300), ("replay", 650), ("selector", 950), ("env_worker", 1200)):
            wait_for_steps(service, at)
            killed.append((name, kill_and_await_restart(service, name)))
        runner.join(timeout=600)
        assert not runner.is_alive(), "the run did not finish after the kills"
        assert rundir.metrics_endpoint(config) == port  # The restarted selector took the same port.
        check = call(lambda: service.replay.check.remote(), "replay")
        learners = [call(lambda h=h: h.stats.remote(), "learner") for h in service.learners]
    finally:
        restarts = watch.stop()
        service.kill()
    assert [n for n, _ in killed] == ["learner0", "replay", "selector", "env_worker"]
    # Every restart showed on the Prometheus endpoint (learner 0's under each agent it hosts); the
    # learner that was not killed shows none.
    hosted = [config.agents[i] for i in service.groups[0]]
    expected = {key("avtd_actor_restarts_total", component="learner", agent=a): 1.0 for a in config.agents}
    expected.update({key("avtd_actor_restarts_total", component="learner", agent=a): 0.0
                     for a in config.agents if a not in hosted})
    expected.update({key("avtd_actor_restarts_total", component=c, agent=""): 1.0
                     for c in ("replay", "selector", "env_worker")})
    expected[key("avtd_actor_restarts_total", component="evaluator", agent="")] = 0.0
    assert {k: restarts.get(k) for k in expected} == expected, (restarts, watch.scrapes)
    # The exact budget, every step once, D and D_heldout exactly the inserted steps of the timeline.
    assert check["env_steps"] == config.steps
    # No episode was cut by the kills (the env worker's above all): Pendulum's 200-step episodes fall where an
    # uninterrupted run's do, and the held-out schedule is its schedule.
    store = ReplayStore(3, 1, config.steps, run / "checkpoints" / rundir.REPLAY_DIR, block_size=256)
    episodes = np.arange(config.steps) // 200
    np.testing.assert_array_equal(store.episode[: config.steps], episodes)
    np.testing.assert_array_equal(store.timeline["split"][: config.steps] == 0,
                                  [EpisodeSchedule(2).split_of(int(e)) == "train" for e in episodes])
    assert check["consistent"] and check["no_gaps"] and check["episodes_ordered"]
    assert check["train"] + check["heldout"] == config.steps  # Pendulum never yields NaN: every step inserted.
    limiter = RateLimiter.from_config(config)
    for stats in learners:
        assert stats["steps_done"] == config.steps
        assert limiter.within_tolerance(check["train"], stats["updates"]), (stats["updates"], check["train"])
    assert learners[0]["restored"]  # Learner 0 came back from its checkpoint, not from scratch.
    records = rundir.MetricsLog(run).read()
    assert [r["env_steps"] for r in records] == [750, 1500, 2250, 3000]
    assert result["record"]["env_steps"] == config.steps
    assert records[-1]["train_transitions"] == check["train"]


def test_a_stop_that_cannot_end_the_stepping_thread_says_so_and_a_later_stop_loses_nothing(ray_local, tmp_path,
                                                                                           make_config):
    """A replay that stops answering (SIGSTOP) holds the env worker's insert. `stop` then raises, naming
    the stuck thread, rather than flushing beside it; once the replay answers again, a second `stop`
    ends the thread and every step taken is in the replay."""
    import ray
    from ray.exceptions import RayTaskError

    # No rate limiting and no weight syncs to wait on: the thread steps until a flush meets the replay.
    config = make_config(backend="ray", steps=1_000_000, warmup=100, eval_every=1_000_000,
                         service=ServiceConfig(tolerance=10**9, weight_sync_every=10**9, chunk_size=16,
                                               learner_checkpoint_every=0))
    service = Service(config, rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "stuck"))))
    service.start()
    try:
        wait_for_steps(service, 200)
        pid = service.pids()["replay"]
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(1.0)  # Well past the next 16 steps: the thread is waiting in its insert.
            with pytest.raises(RayTaskError, match=r"stepping thread did not stop within 3 s") as stuck:
                ray.get(service.env_worker.stop.remote(timeout_s=3), timeout=60)
            assert "acknowledged" in str(stuck.value)
        finally:
            os.kill(pid, signal.SIGCONT)
        status = call(lambda: service.env_worker.stop.remote(), "env worker")
        replay = call(lambda: service.replay.status.remote(), "replay")
    finally:
        service.kill()
    assert status["env_steps"] > 200 and status["acked"] == status["env_steps"]
    assert replay["env_steps"] == status["env_steps"]


def _lockstep_run(config, run_dir, kills=()):  # noqa: ANN001, ANN202
    """Runs the service to its budget, SIGKILLing each (actor, step) of `kills` once the replay reaches
    the step; returns the metrics records."""
    run = rundir.create(dataclasses.replace(config, run_dir=str(run_dir)))
    config = dataclasses.replace(config, run_dir=str(run))
    service = Service(config, run)
    service.start()
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(record=service.run()), daemon=True)
    runner.start()
    try:
        for name, at in kills:
            wait_for_steps(service, at)
            kill_and_await_restart(service, name)
        runner.join(timeout=600)
        assert not runner.is_alive(), "the run did not finish"
    finally:
        service.kill()
    assert result["record"]["env_steps"] == config.steps
    return rundir.MetricsLog(run).read()


def test_in_lockstep_every_actor_kind_can_be_killed_without_changing_the_run(ray_local, tmp_path, make_config):
    """A seeded lockstep run whose learner, selector, env worker and replay are each SIGKILLed once
    equals the uninterrupted run: every row of D and D_heldout, the step timeline (splits, acting
    agents, episode ends) and metrics.jsonl apart from wall times."""
    config = make_config(backend="ray", steps=600, warmup=100, eval_every=300,
                         avtd=AVTDConfig(validate_every=50, heldout_every=2),
                         service=ServiceConfig(learner_checkpoint_every=100, max_restarts=2))
    assert config.service.lockstep
    full = _lockstep_run(config, tmp_path / "full")
    # The learner at 250 (its checkpoint is up to 100 updates older), the env worker at 430 (inside an
    # episode: Pendulum's are 200 steps).
    killed = _lockstep_run(config, tmp_path / "killed",
                           kills=(("learner0", 250), ("selector", 330), ("env_worker", 430), ("replay", 520)))
    assert [r["env_steps"] for r in killed] == [300, 600] and killed[-1]["greedy_agent"] is not None

    def course(r: dict) -> dict:
        return {k: v for k, v in rundir._clean(r).items() if k != "wall_time_s"}

    assert [course(r) for r in killed] == [course(r) for r in full]
    stores = [ReplayStore(3, 1, config.steps, tmp_path / d / "checkpoints" / rundir.REPLAY_DIR, block_size=256)
              for d in ("full", "killed")]
    for k, v in stores[0].timeline.items():
        np.testing.assert_array_equal(v, stores[1].timeline[k], err_msg=k)
    np.testing.assert_array_equal(stores[0].episode, stores[1].episode)
    for split in ("train", "heldout"):
        a, b = getattr(stores[0], split), getattr(stores[1], split)
        assert a.available == b.available
        for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated"):
            np.testing.assert_array_equal(a.field(name, np.arange(a.available)), b.field(name, np.arange(b.available)),
                                          err_msg=f"{split}.{name}")
