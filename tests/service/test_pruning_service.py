"""Pruning on the Ray service: in lockstep it retires what the serial runner retires, at the same
step, ends the learner whose agents are all retired (its actor gone, its threads given to the
learners left on its node), and shows it in the records and on the Prometheus endpoint."""

from __future__ import annotations

import dataclasses
import sys
import urllib.request
from pathlib import Path

import pytest

from avtd_dist import rundir
from avtd_dist.config import ServiceConfig
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.service.driver import Service, call

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_pruning import pruned_config  # noqa: E402

pytestmark = [pytest.mark.ray, pytest.mark.slow]

KEYS = ("env_steps", "greedy_agent", "train_episodes", "heldout_episodes", "train_transitions", "heldout_transitions")


def assert_same_run(serial: list[dict], serial_log: list[dict], ours: list[dict], log: list[dict],
                    agents: tuple[str, ...]) -> None:
    """The same decisions at the same steps for the same reasons, and the same records (TD to 1e-4)."""
    assert [(d["env_steps"], d["retired"], d["best"], d["reason"]) for d in log] == \
        [(d["env_steps"], d["retired"], d["best"], d["reason"]) for d in serial_log]
    for a, b in zip(serial, ours, strict=True):
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
        for name in agents:
            x, y = a["agents"][name], b["agents"][name]
            assert (x["updates"], x["selected_frac"], x["active"]) == (y["updates"], y["selected_frac"], y["active"])
            assert (x["valid_td"] is None) == (y["valid_td"] is None)
            assert x["valid_td"] is None or y["valid_td"] == pytest.approx(x["valid_td"], rel=1e-4)
            assert (x["retired"] is None) == (y["retired"] is None)


def test_the_service_prunes_as_the_serial_runner_and_frees_the_retired_learner(ray_local, tmp_path) -> None:
    ray = ray_local
    config = pruned_config(tmp_path / "serial", torch_threads=None)
    serial_dir = rundir.create(config)
    SerialRunner(dataclasses.replace(config, run_dir=str(serial_dir)), serial_dir).run()
    serial, serial_log = rundir.MetricsLog(serial_dir).read(), rundir.read_pruning_log(serial_dir)
    assert serial_log[1]["retired"], serial_log  # There is something to compare.

    ray_config = dataclasses.replace(config, backend="ray", run_dir=str(tmp_path / "ray"),
                                     service=ServiceConfig(metrics_port=0))
    ray_dir = rundir.create(ray_config)
    service = Service(dataclasses.replace(ray_config, run_dir=str(ray_dir)), ray_dir)
    gauges: dict[str, float] = {}

    def scrape(record: dict) -> None:
        if record["env_steps"] == config.steps:  # The endpoint has the records before this one.
            url = call(lambda: service.selector.metrics_url.remote(), "selector")
            with urllib.request.urlopen(url, timeout=5) as r:
                for line in r.read().decode().splitlines():
                    if line.startswith("avtd_agent_active{"):
                        gauges[line.split('"')[1]] = float(line.rsplit(" ", 1)[1])

    service.log.sinks.append(scrape)
    try:
        service.start()
        threads = [call(lambda h=h: h.stats.remote(), "learner")["threads"] for h in service.learners]
        service.run()
        ours, log = rundir.MetricsLog(ray_dir).read(), rundir.read_pruning_log(ray_dir)
        assert_same_run(serial, serial_log, ours, log, config.agents)
        retired = set(log[1]["retired"])
        assert {n for n, v in ours[-1]["agents"].items() if not v["active"]} == retired
        assert gauges == {n: 0.0 if n in retired else 1.0 for n in config.agents}
        # One learner per agent: each retired agent's learner is gone, and its threads went to the others.
        ended = sorted(config.agents.index(n) for n in retired)
        assert sorted(service.released) == ended
        for j in ended:
            with pytest.raises(ray.exceptions.RayActorError):
                ray.get(service.learners[j].pid.remote(), timeout=30)
            assert (ray_dir / "checkpoints" / f"retired-{j}.pt").exists()
        left = [j for j in range(len(config.agents)) if j not in ended]
        now = {j: call(lambda h=service.learners[j]: h.stats.remote(), "learner")["threads"] for j in left}
        assert sum(now.values()) == sum(threads) and all(now[j] >= threads[j] for j in left), (threads, now)
    finally:
        service.kill()


def test_a_service_resumed_after_a_prune_keeps_its_agents_retired(ray_local, tmp_path) -> None:
    config = dataclasses.replace(pruned_config(tmp_path / "run", torch_threads=None), backend="ray")
    run_dir = rundir.create(config)
    config = dataclasses.replace(config, run_dir=str(run_dir))
    first = Service(config, run_dir)

    def stop_after_750(record: dict) -> None:
        if record["env_steps"] >= 750:  # After the prune at 700.
            first.stop_requested = True

    first.log.sinks.append(stop_after_750)
    try:
        first.start()
        first.run()
        stopped = rundir.MetricsLog(run_dir).read()[-1]
        assert stopped["env_steps"] < config.steps and first.released
    finally:
        first.kill()
    retired = {n: a for n, a in stopped["agents"].items() if not a["active"]}
    assert retired
    second = Service(config, run_dir)
    try:
        second.start()
        second.run()
        assert second.released == first.released  # The ended learners end again, before any work.
    finally:
        second.kill()
    records = rundir.MetricsLog(run_dir).read()
    assert records[-1]["env_steps"] == config.steps
    assert [d["env_steps"] for d in rundir.read_pruning_log(run_dir)] == [100, 700]  # Decided once each.
    for name, entry in retired.items():
        after = records[-1]["agents"][name]
        assert not after["active"] and after["updates"] == entry["updates"] and after["retired"] == entry["retired"]
    for name, agent in records[-1]["agents"].items():
        if name not in retired:
            assert agent["active"] and agent["updates"] == 2 * (records[-1]["train_transitions"] - config.warmup)


def test_a_fused_learner_goes_on_without_its_retired_members_as_the_serial_runner_does(ray_local, tmp_path) -> None:
    config = pruned_config(tmp_path / "serial", torch_threads=None, steps=800,
                           service=ServiceConfig(agents_per_learner=3))
    serial_dir = rundir.create(config)
    SerialRunner(dataclasses.replace(config, run_dir=str(serial_dir)), serial_dir).run()
    serial = rundir.MetricsLog(serial_dir).read()
    ray_config = dataclasses.replace(config, backend="ray", run_dir=str(tmp_path / "ray"))
    ray_dir = rundir.create(ray_config)
    service = Service(dataclasses.replace(ray_config, run_dir=str(ray_dir)), ray_dir)
    try:
        service.start()
        service.run()
        stats = call(lambda: service.learners[0].stats.remote(), "learner")
    finally:
        service.kill()
    ours, log = rundir.MetricsLog(ray_dir).read(), rundir.read_pruning_log(ray_dir)
    retired = set(log[-1]["retired"])
    assert retired, log
    assert_same_run(serial, rundir.read_pruning_log(serial_dir), ours, log, config.agents)
    assert not service.released  # One learner hosts all three agents: it stays, without the retired ones.
    assert [config.agents[i] for i in stats["agents"]] == [n for n in config.agents if n not in retired]
    for j in sorted(config.agents.index(n) for n in retired):
        assert (ray_dir / "checkpoints" / f"retired-{j}.pt").exists()
