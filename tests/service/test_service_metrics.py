"""The service's Prometheus endpoint moves between evaluations: live env steps, updates, rate-limiter waits."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest
import ray
from prom_text import key, scrape

from avtd_dist import rundir
from avtd_dist.config import ServiceConfig
from avtd_dist.service.driver import Service

pytestmark = [pytest.mark.ray, pytest.mark.slow]

def test_operator_metrics_are_live_on_the_ray_backend(ray_local, tmp_path, make_config, capsys):
    service_cfg = ServiceConfig(tolerance=0, weight_sync_every=1, learner_checkpoint_every=100, metrics_port=0)
    config = make_config(backend="ray", steps=800, eval_every=400, service=service_cfg)
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "run")))
    service = Service(config, run)
    service.start()
    try:
        port = ray.get(service.selector.metrics_port.remote())
        # Port 0 took any free port: the driver says which.
        assert f"metrics: http://127.0.0.1:{port}/metrics" in capsys.readouterr().err
        done: list[dict] = []
        worker = threading.Thread(target=lambda: done.append(service.run()), daemon=True)
        worker.start()
        steps_seen, scrapes = set(), []
        deadline = time.monotonic() + 300
        while worker.is_alive() and time.monotonic() < deadline:
            try:
                sample = scrape(port)
            except OSError:  # The endpoint closes with the selector when the run ends.
                time.sleep(0.3)
                continue
            scrapes.append(sample)
            steps_seen.add(sample.get(key("avtd_env_steps_total"), 0.0))
            time.sleep(0.3)
        worker.join(timeout=60)
        assert done and done[0]["env_steps"] == 800
    finally:
        service.kill()
    # Values between the evaluations at 400 and 800 steps: the endpoint is fed live, not per evaluation.
    assert any(0 < s < 800 and s != 400 for s in steps_seen), sorted(steps_seen)
    last = scrapes[-1]
    for agent in config.agents:
        assert last[key("avtd_learner_updates_total", agent=agent)] > 0
        assert key("avtd_rate_limiter_wait_seconds_total", component="learner", agent=agent) in last
        # The env worker's copy of each actor is at most one sync behind its learner (lockstep syncs every step).
        assert 0 <= last[key("avtd_weight_sync_lag_updates", agent=agent)] <= 10 * config.utd
        assert last[key("avtd_actor_restarts_total", component="learner", agent=agent)] == 0
    for component in ("replay", "env_worker", "selector", "evaluator"):
        assert last[key("avtd_actor_restarts_total", component=component, agent="")] == 0
    # In lockstep the env worker's limiter is the step-by-step wait for the learners: counted, and it grows.
    waits = [s[k] for s in scrapes if (k := key("avtd_rate_limiter_wait_seconds_total", component="env_worker",
                                                 agent="")) in s]
    assert waits[-1] > 0 and waits == sorted(waits), waits
