"""The service on a real local Ray instance: lockstep agrees with the serial runner; bad requests fail fast."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

from avtd_dist import cli, rundir
from avtd_dist.config import ConfigError, ServiceConfig
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.service.driver import Service, ServiceError, call, run_service

pytestmark = pytest.mark.ray

KEYS = ("env_steps", "greedy_agent", "train_episodes", "heldout_episodes", "train_transitions", "heldout_transitions")


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["highest", "medium"])
def test_lockstep_service_reproduces_the_serial_runner(ray_local, tmp_path, make_config, capsys, precision):
    # At medium the learners and the evaluator must use bfloat16 products as the serial runner does, or
    # TD errors and returns part from it beyond 1e-5 (a single observation's action at these sizes is
    # the same either way; test_every_actor_that_runs_networks_takes_the_runs_torch_settings covers the
    # env worker).
    config = make_config(steps=400, eval_every=200, matmul_precision=precision)
    serial_dir = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "serial")))
    SerialRunner(config, serial_dir).run()
    ray_config = dataclasses.replace(config, backend="ray", run_dir=str(tmp_path / "ray"))
    ray_dir = rundir.create(ray_config)
    final = run_service(ray_config, ray_dir, resume=False)
    serial, ours = rundir.MetricsLog(serial_dir).read(), rundir.MetricsLog(ray_dir).read()
    assert [r["env_steps"] for r in ours] == [200, 400] and final == ours[-1]
    assert set(ours[0]) == set(serial[0]) and set(ours[0]["agents"]["ln"]) == set(serial[0]["agents"]["ln"])
    assert ours[-1]["greedy_agent"] is not None
    for a, b in zip(serial, ours, strict=True):
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
        assert b["eval_return"] == pytest.approx(a["eval_return"], rel=1e-5)
        for name in config.agents:
            x, y = a["agents"][name], b["agents"][name]
            assert (x["updates"], x["selected_frac"]) == (y["updates"], y["selected_frac"])
            assert (x["valid_td"] is None) == (y["valid_td"] is None)
            assert x["valid_td"] is None or y["valid_td"] == pytest.approx(x["valid_td"], rel=1e-5)
    # The learners' final checkpoints are in the run directory, and the replay's segments.
    assert sorted(p.name for p in (ray_dir / "checkpoints").glob("learner-*.pt")) == ["learner-0.pt", "learner-1.pt"]
    assert any((ray_dir / "checkpoints" / "replay").glob("seg-*.npz"))
    assert any(ray_dir.glob("events.out.tfevents.*"))  # TensorBoard, as the serial backend writes it.
    # `avtd-dist eval` of the Ray run: its learners' checkpoints and the persisted replay, at step 400.
    logged = (ray_dir / "metrics.jsonl").read_text()
    assert cli.main(["eval", str(ray_dir), "--episodes", "1"]) == 0
    shown = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    last = ours[-1]
    assert (shown["env_steps"], shown["greedy_agent"]) == (400, last["greedy_agent"])
    assert shown["returns"][last["greedy_agent"]] == pytest.approx(last["eval_return"], rel=1e-5)
    evaluated = json.loads((ray_dir / "eval.jsonl").read_text())
    assert {k: evaluated[k] for k in KEYS} == {k: last[k] for k in KEYS}
    assert (ray_dir / "metrics.jsonl").read_text() == logged


@pytest.mark.slow
def test_every_actor_that_runs_networks_takes_the_runs_torch_settings(ray_local, tmp_path, make_config):
    config = make_config(backend="ray", matmul_precision="medium", torch_threads=1)
    service = Service(config, rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "run"))))
    service.start()
    try:
        actors = [*service.learners, service.env_worker, service.evaluator]
        settings = [call(lambda h=h: h.torch_settings.remote(), "actor") for h in actors]
    finally:
        service.kill()
    assert settings == [{"threads": 1, "matmul_precision": "medium"}] * len(actors)


def test_a_learner_that_cannot_stop_does_not_keep_the_others_from_their_checkpoints(ray_local, tmp_path,
                                                                                  make_config):
    config = make_config(backend="ray", steps=100_000, service=ServiceConfig(learner_checkpoint_every=0))
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "run")))
    service = Service(config, run)
    service.start()
    try:
        deadline = time.monotonic() + 120
        while call(lambda: service.replay.status.remote(), "replay")["env_steps"] < 150:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        # Learner 0's final checkpoint cannot be written: its temporary file's name is taken by a folder.
        (run / "checkpoints" / "learner-0.pt.tmp").mkdir(parents=True)
        with pytest.raises(ServiceError, match="learner 0 did not stop cleanly: .*Is a directory"):
            service.stop()
        # The env worker, learner 1 and the selector were still stopped, learner 1 with its checkpoint.
        assert (run / "checkpoints" / "learner-1.pt").exists() and not (run / "checkpoints" / "learner-0.pt").exists()
        assert call(lambda: service.env_worker.status.remote(), "env worker")["env_steps"] < config.steps
        assert call(lambda: service.learners[1].stats.remote(), "learner")["updates"] > 0
    finally:
        service.kill()


def test_a_request_the_cluster_cannot_place_fails_fast(ray_local, tmp_path, make_config):
    config = make_config(backend="ray", service=ServiceConfig(learner_gpus=1.0))
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "gpu")))
    t = time.monotonic()
    with pytest.raises(ConfigError, match="learner_gpus.*2 GPUs.*cluster has 0"):
        Service(config, run).start()
    with pytest.raises(ConfigError, match="learner_cpus"):
        Service(dataclasses.replace(config, service=ServiceConfig(learner_cpus=1.5)), run).start()
    assert time.monotonic() - t < 10  # No actor was started, nothing waited for resources.
