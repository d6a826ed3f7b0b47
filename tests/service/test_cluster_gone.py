"""A cluster that goes away mid-job: the driver fails with a clear message and the run directory resumes.

A real head node on 127.0.0.1 runs `avtd-dist train --backend ray` (the driver joins it through
RAY_ADDRESS, as under `ray job submit`); once the first evaluation is logged every process of the
head is killed. The driver must exit non-zero naming the failure and the resume command, and
`avtd-dist resume RUN_DIR` (here on a fresh local instance) must finish at the exact step budget.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ray_head import free_ports, head_command, head_processes, stop_head

pytestmark = [pytest.mark.ray, pytest.mark.slow]

BIN = Path(sys.executable).parent
STEPS, EVAL_EVERY = 1200, 200
GONE_AFTER_S = 10  # service.cluster_timeout_s (default 45 s): the test waits this long after the kill.


def records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_driver_fails_clearly_when_the_cluster_goes_away_and_the_run_resumes(tmp_path):
    temp_dir = Path("/tmp") / f"avtd-ray-{secrets.token_hex(3)}"
    ports = free_ports(7)
    gcs = ports[0]
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PATH": f"{BIN}:{os.environ['PATH']}"}
    env.pop("RAY_ADDRESS", None)
    run_dir = tmp_path / "run"
    train = [str(BIN / "avtd-dist"), "train", "--backend", "ray", "--env", "Pendulum-v1", "--agents", "ln", "wd0.01",
             "--steps", str(STEPS), "--warmup", "100", "--utd", "1", "--eval-every", str(EVAL_EVERY),
             "--eval-episodes", "1", "--mc-trajectories", "1", "--sac.hidden-dims", "32", "32",
             "--sac.batch-size", "32", "--avtd.validate-every", "50", "--avtd.heldout-every", "1",
             "--service.tolerance", "8", "--service.weight-sync-every", "5",
             "--service.learner-checkpoint-every", "100", "--service.cluster-timeout-s", str(GONE_AFTER_S),
             "--torch-threads", "1", "--no-progress",
             "--run-dir", str(run_dir)]
    driver = None
    try:
        started = subprocess.run(head_command(str(BIN / "ray"), temp_dir, ports), env=env, capture_output=True,
                                 text=True, timeout=180)
        assert started.returncode == 0, started.stderr[-3000:]
        driver = subprocess.Popen(train, env={**env, "RAY_ADDRESS": f"127.0.0.1:{gcs}"}, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while not records(run_dir):
            assert driver.poll() is None, driver.communicate()
            assert time.monotonic() < deadline, "no evaluation logged in 300 s"
            time.sleep(0.5)
        killed = stop_head(temp_dir, gcs)  # The whole cluster: GCS, raylet, every actor's worker.
        assert killed
        try:
            out, err = driver.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            driver.kill()
            raise AssertionError("the driver hung after its cluster went away") from None
    finally:
        if driver is not None and driver.poll() is None:
            driver.kill()
        stop_head(temp_dir, gcs)
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert not head_processes(temp_dir, gcs)
    assert driver.returncode != 0, (out[-2000:], err[-2000:])
    assert "the Ray service failed" in err and f"avtd-dist resume {run_dir}" in err, err[-3000:]
    assert f"has not accepted a connection for {GONE_AFTER_S}s" in err, err[-3000:]  # The watch, not Ray's 60 s.
    done = records(run_dir)
    assert done and done[-1]["env_steps"] < STEPS
    # A fresh (local) Ray instance continues the run to its exact budget from what the run directory holds.
    resume = [str(BIN / "avtd-dist"), "resume", str(run_dir), "--no-progress", "--ray-address", "local"]
    resumed = subprocess.run(resume, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    steps = [r["env_steps"] for r in records(run_dir)]
    assert steps == list(range(EVAL_EVERY, STEPS + 1, EVAL_EVERY)), steps
    assert json.loads(resumed.stdout.strip().splitlines()[-1])["env_steps"] == STEPS
