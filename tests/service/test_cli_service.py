"""`avtd-dist train --backend ray` as a user runs it: Ctrl-C stops every actor with a final checkpoint, a killed
driver leaves a run that `avtd-dist resume` finishes at the exact step budget, and nothing is left running."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from avtd_dist.service.replay_store import ReplayStore

pytestmark = [pytest.mark.ray, pytest.mark.slow]

CLI = str(Path(sys.executable).parent / "avtd-dist")
STEPS = 900
ARGS = ["--backend", "ray", "--env", "Pendulum-v1", "--agents", "ln", "wd0.01", "--steps", str(STEPS),
        "--warmup", "100", "--utd", "1", "--eval-every", "300", "--eval-episodes", "1", "--mc-trajectories", "1",
        "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32", "--avtd.validate-every", "50",
        "--avtd.heldout-every", "2",
        "--service.tolerance", "8", "--service.weight-sync-every", "5", "--service.chunk-size", "16",
        "--service.learner-checkpoint-every", "100", "--torch-threads", "1", "--no-progress"]


def tagged_processes(tag: str) -> list[int]:
    """Processes whose environment carries AVTD_TEST_TAG=tag: the CLI, its Ray instance and every actor."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if f"AVTD_TEST_TAG={tag}".encode() in (entry / "environ").read_bytes():
                    out.append(int(entry.name))
            except OSError:
                continue
    return out


def wait_gone(tag: str, timeout: float = 180) -> list[str]:
    """Waits for the run's processes to end (Ray's reaper ends a killed driver's instance); returns the left ones."""
    deadline = time.monotonic() + timeout
    while (left := tagged_processes(tag)) and time.monotonic() < deadline:
        time.sleep(0.5)
    names = []
    for pid in left:
        try:
            names.append(f"{pid}: " + Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120])
        except OSError:
            continue
    return names


def start(run_dir: Path, tag: str) -> subprocess.Popen:
    env = {**os.environ, "AVTD_TEST_TAG": tag}
    env.pop("RAY_ADDRESS", None)
    return subprocess.Popen([CLI, "train", *ARGS, "--run-dir", str(run_dir)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_record(run_dir: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    metrics = run_dir / "metrics.jsonl"
    while not (metrics.exists() and metrics.read_text().strip()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no evaluation record in time"
        time.sleep(0.5)


def resume(run_dir: Path, tag: str) -> dict:
    env = {**os.environ, "AVTD_TEST_TAG": tag}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([CLI, "resume", str(run_dir), "--no-progress"], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def replay_of(run_dir: Path) -> dict:
    store = ReplayStore(3, 1, STEPS, run_dir / "checkpoints" / "replay", block_size=10**6)
    return store.check()


@pytest.mark.parametrize("how", ["ctrl-c", "kill-driver"])
def test_stopped_or_killed_driver_then_resume_reaches_the_exact_budget(tmp_path, how):
    tag, run_dir = secrets.token_hex(6), tmp_path / how
    proc = start(run_dir, tag)
    try:
        wait_for_record(run_dir, proc)
        if how == "ctrl-c":
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=300)
            assert proc.returncode == 0, err[-3000:]
            assert "avtd-dist resume" in err  # It says how to go on.
            # Every learner wrote a final checkpoint at the step it had reached.
            ckpts = sorted(p.name for p in (run_dir / "checkpoints").glob("learner-*.pt"))
            assert ckpts == ["learner-0.pt", "learner-1.pt"]
            import torch

            done = [torch.load(run_dir / "checkpoints" / c, weights_only=False)["steps_done"] for c in ckpts]
            assert all(d > 0 for d in done)
        else:
            proc.kill()
            proc.wait(timeout=60)
        assert wait_gone(tag) == [], "processes of the stopped run are still alive"
        stopped_at = replay_of(run_dir)["env_steps"]
        assert 0 < stopped_at < STEPS
    finally:
        if proc.poll() is None:
            proc.kill()
    final = resume(run_dir, tag)
    assert final["env_steps"] == STEPS
    check = replay_of(run_dir)
    assert check["env_steps"] == STEPS and check["consistent"] and check["no_gaps"]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [300, 600, 900]
    assert wait_gone(tag) == []
    import torch

    for ckpt in sorted((run_dir / "checkpoints").glob("learner-*.pt")):  # UTD held through the stop and resume.
        state = torch.load(ckpt, weights_only=False)
        assert state["steps_done"] == STEPS
        assert abs(state["learner"]["group"]["critic_updates"] - 1 * (check["train"] - 100)) <= 8
