"""Cluster mode: a real head node on 127.0.0.1, a short `avtd-dist train --backend ray` submitted with `ray job submit`.

Run with token authentication on and off: with RAY_AUTH_MODE=token the head, the job's driver
and `ray job submit` all read the token from RAY_AUTH_TOKEN_PATH (a file made here, so the test
does not depend on ~/.ray/auth_token).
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

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
RAY = str(BIN / "ray")


def run(cmd: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("auth", ["disabled", "token"])
def test_job_submitted_to_a_head_node_succeeds(tmp_path, auth):
    temp_dir = Path("/tmp") / f"avtd-ray-{secrets.token_hex(3)}"  # Ray needs a short path for its sockets.
    ports = free_ports(7)
    gcs, dash = ports[0], ports[1]
    env = {**os.environ, "RAY_AUTH_MODE": auth, "PATH": f"{BIN}:{os.environ['PATH']}"}
    env.pop("RAY_ADDRESS", None)
    if auth == "token":
        token = tmp_path / "token"
        token.write_text(secrets.token_hex(32))
        env["RAY_AUTH_TOKEN_PATH"] = str(token)
    start = head_command(RAY, temp_dir, ports)
    run_dir = tmp_path / "run"
    try:
        started = run(start, env, timeout=180)
        assert started.returncode == 0, started.stderr[-3000:]
        address, job_id = f"--address=http://127.0.0.1:{dash}", f"avtd-test-{secrets.token_hex(4)}"
        submit = [RAY, "job", "submit", address, f"--submission-id={job_id}", "--no-wait", f"--working-dir={REPO}",
                  "--runtime-env-json", json.dumps({"excludes": [".venv", "runs", ".git", "*.npz", "*.pt"]}), "--",
                  "avtd-dist", "train", "--backend", "ray", "--env", "Pendulum-v1", "--agents", "ln", "wd0.01",
                  "--steps", "300", "--warmup", "100", "--utd", "1", "--eval-every", "150", "--eval-episodes", "1",
                  "--mc-trajectories", "1", "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32",
                  "--avtd.validate-every", "50", "--avtd.heldout-every", "1", "--service.tolerance", "8",
                  "--service.weight-sync-every", "5", "--no-progress", "--run-dir", str(run_dir)]
        job = run(submit, env, timeout=300)
        assert job.returncode == 0, (job.stdout[-3000:], job.stderr[-3000:])
        deadline, status = time.monotonic() + 600, ""
        while time.monotonic() < deadline:
            done = run([RAY, "job", "status", address, job_id], env, timeout=60)
            status = (done.stdout + done.stderr).lower()  # "Job '…' succeeded" / "… failed" / "… stopped".
            if any(f"' {s}" in status for s in ("succeeded", "failed", "stopped")):
                break
            time.sleep(2)
        logs = run([RAY, "job", "logs", address, job_id], env, timeout=60)
        logs = logs.stdout + logs.stderr
        assert "' succeeded" in status, (status[-2000:], logs[-4000:])  # The job reached SUCCEEDED.
        records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert [r["env_steps"] for r in records] == [150, 300]
        assert set(records[-1]["agents"]) == {"ln", "wd0.01"}
        assert (run_dir / "config.json").exists() and (run_dir / "checkpoints" / "learner-0.pt").exists()
    finally:
        stop_head(temp_dir, gcs)  # Not `ray stop`: that would stop every Ray instance on the machine.
        assert not head_processes(temp_dir, gcs)
        shutil.rmtree(temp_dir, ignore_errors=True)
