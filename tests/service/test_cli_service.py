"""`avtd-dist train --backend ray` as a user runs it: Ctrl-C stops every actor with a final checkpoint, a killed
driver leaves a run that `avtd-dist resume` finishes at the exact step budget, and nothing is left running."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from avtd_dist import checkpoint
from avtd_dist.service.replay_store import ReplayStore

pytestmark = [pytest.mark.ray, pytest.mark.slow]

CLI = str(Path(sys.executable).parent / "avtd-dist")
STEPS = 2000
ARGS = ["--backend", "ray", "--env", "Pendulum-v1", "--agents", "ln", "wd0.01", "--steps", str(STEPS),
        "--warmup", "100", "--utd", "1", "--eval-every", "500", "--eval-episodes", "1", "--mc-trajectories", "1",
        "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32", "--avtd.validate-every", "50",
        "--avtd.heldout-every", "2",
        "--service.tolerance", "8", "--service.weight-sync-every", "5", "--service.chunk-size", "16",
        "--service.learner-checkpoint-every", "100", "--torch-threads", "1", "--no-progress"]


def session_processes(driver_pid: int) -> dict[int, str]:
    """Processes of the Ray instance a driver started: Ray names its session dir after the driver's pid, and
    every process of the instance keeps log files open in it (ray:: workers rewrite their cmdline and environ)."""
    mark = f"_{driver_pid}/"
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            links = [os.readlink(fd) for fd in (entry / "fd").iterdir()]
            if any("/session_" in x and mark in x for x in links):
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
        except OSError:
            continue
    return out


def actor_processes(processes: dict[int, str]) -> list[str]:
    """The command lines among `processes` of the service's actors' workers."""
    return [c for c in processes.values() if any(a in c for a in ACTORS)]


def wait_gone(driver_pid: int, timeout: float = 120, actors_only: bool = False) -> dict[int, str]:
    """Waits for the instance's processes to end (with `actors_only`, those of its actors: Ray's own
    agents can outlive a SIGKILLed driver for minutes); returns the processes left."""
    deadline = time.monotonic() + timeout
    while True:
        left = session_processes(driver_pid)
        if not (actor_processes(left) if actors_only else left) or time.monotonic() >= deadline:
            return left
        time.sleep(0.5)


ACTORS = ("ReplayActor", "LearnerActor", "EnvWorker", "SelectorActor", "EvaluatorActor")


def start(run_dir: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("RAY_ADDRESS", None)
    return subprocess.Popen([CLI, "train", *ARGS, "--run-dir", str(run_dir)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_data(run_dir: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Until the replay has written its first segment (the run is under way), and 0.5 s more (a whole run of
    these tiny agents can take only seconds)."""
    deadline = time.monotonic() + timeout
    while not any((run_dir / "checkpoints" / "replay").glob("seg-*.npz")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no data in time"
        time.sleep(0.2)
    time.sleep(0.5)


def resume(run_dir: Path) -> dict:
    env = dict(os.environ)
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([CLI, "resume", str(run_dir), "--no-progress"], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def replay_of(run_dir: Path) -> dict:
    store = ReplayStore(3, 1, STEPS, run_dir / "checkpoints" / "replay", block_size=10**6)
    return store.check()


def assert_uninterrupted_episodes(run_dir: Path, heldout_every: int = 2) -> None:
    """The episode structure of a run that was never stopped: Pendulum's episodes are 200 steps whatever the
    actions, so step s is in episode s // 200, whose split the schedule fixes (no episode cut short)."""
    from avtd_dist.schedule import EpisodeSchedule
    from avtd_dist.service.timeline import HELDOUT, TRAIN

    store = ReplayStore(3, 1, STEPS, run_dir / "checkpoints" / "replay", block_size=10**6)
    episode = np.arange(STEPS) // 200
    np.testing.assert_array_equal(store.episode[:STEPS], episode)
    schedule = EpisodeSchedule(heldout_every)
    splits = np.array([TRAIN if schedule.split_of(int(e)) == "train" else HELDOUT for e in episode])
    np.testing.assert_array_equal(store.timeline["split"][:STEPS], splits)
    np.testing.assert_array_equal(np.flatnonzero(store.timeline["done"][:STEPS]), np.arange(199, STEPS, 200))


@pytest.mark.parametrize("how", ["ctrl-c", "kill-driver"])
def test_stopped_or_killed_driver_then_resume_reaches_the_exact_budget(tmp_path, how):
    run_dir = tmp_path / how
    proc = start(run_dir)
    try:
        wait_for_data(run_dir, proc)
        if how == "ctrl-c":
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=300)
            assert proc.returncode == 130, err[-3000:]  # An incomplete run: 128 + SIGINT.
            assert "avtd-dist resume" in err  # It says how to go on.
            reached = int(err.split("stopped at env step ")[1].split()[0])
            # Every learner wrote a final checkpoint at the step it had reached.
            ckpts = sorted(p.name for p in (run_dir / "checkpoints").glob("learner-*.pt"))
            assert ckpts == ["learner-0.pt", "learner-1.pt"]

            done = [checkpoint.load(run_dir / "checkpoints" / c)["steps_done"] for c in ckpts]
            assert all(d > 0 for d in done)
        else:
            proc.kill()
            proc.wait(timeout=60)
        left = wait_gone(proc.pid, actors_only=how == "kill-driver")
        # No actor outlives the driver (none may write into the run directory while it resumes). Ray's own
        # dashboard/runtime-env agents can linger after a SIGKILLed driver: they are ended here.
        assert not actor_processes(left), left
        assert how == "kill-driver" or not left, left
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        stopped_at = replay_of(run_dir)["env_steps"]
        assert 0 < stopped_at < STEPS
        assert how == "kill-driver" or reached == stopped_at  # The closing line says the step reached.
    finally:
        if proc.poll() is None:
            proc.kill()
    final = resume(run_dir)
    assert final["env_steps"] == STEPS
    assert_uninterrupted_episodes(run_dir)  # The episode open at the stop went on; the schedule is unchanged.
    check = replay_of(run_dir)
    assert check["env_steps"] == STEPS and check["consistent"] and check["no_gaps"]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [500, 1000, 1500, 2000]

    for ckpt in sorted((run_dir / "checkpoints").glob("learner-*.pt")):  # UTD held through the stop and resume.
        state = checkpoint.load(ckpt)
        assert state["steps_done"] == STEPS
        assert abs(state["learner"]["group"]["critic_updates"] - 1 * (check["train"] - 100)) <= 8

    # The analysis reads the Ray run directory (its persisted replay): every transition, both splits.
    from avtd_dist.analysis import dataset

    data = dataset.export_run(run_dir)
    assert data.header["env_steps"] == STEPS
    assert (data.header["counts"]["train"], data.header["counts"]["heldout"]) == (check["train"], check["heldout"])
    assert len(data.train["reward"]) + len(data.heldout["reward"]) == STEPS


LOCKSTEP_STEPS = 600


def _lockstep_args() -> list[str]:
    """ARGS in lockstep (tolerance 0, weights every step: the default) and 600 steps."""
    out, skip = [], 0
    for a in ARGS:
        if skip:
            skip -= 1
            continue
        if a in ("--service.tolerance", "--service.weight-sync-every", "--steps", "--eval-every"):
            skip = 1
            continue
        out.append(a)
    return [*out, "--steps", str(LOCKSTEP_STEPS), "--eval-every", "300"]


def steps_held(run_dir: Path) -> int:
    """The steps the run's replay has persisted (0 while it has none, or while a fold replaces the files
    being read: read again)."""
    folder = run_dir / "checkpoints" / "replay"
    if not any(folder.glob("seg-*.npz")):  # (Not made here: a run directory that holds one is refused.)
        return 0
    try:
        return ReplayStore(3, 1, LOCKSTEP_STEPS, folder, block_size=10**6).n
    except (OSError, ValueError, EOFError):
        return 0


def test_in_lockstep_a_killed_driver_then_resume_equals_the_uninterrupted_run(tmp_path):
    env = dict(os.environ)
    env.pop("RAY_ADDRESS", None)
    args = _lockstep_args()
    full = subprocess.run([CLI, "train", *args, "--run-dir", str(tmp_path / "full")], env=env, capture_output=True,
                          text=True, timeout=900)
    assert full.returncode == 0, full.stderr[-3000:]
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen([CLI, "train", *args, "--run-dir", str(run_dir)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 600
        while True:  # Killed once the replay holds 250 steps: inside an episode, between checkpoints.
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run did not get under way"
            if steps_held(run_dir) >= 250:
                break
            time.sleep(0.5)
        proc.kill()
        proc.wait(timeout=60)
        for pid in wait_gone(proc.pid, actors_only=True):
            os.kill(pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
    stopped = ReplayStore(3, 1, LOCKSTEP_STEPS, run_dir / "checkpoints" / "replay", block_size=10**6).n
    assert 250 <= stopped < LOCKSTEP_STEPS
    assert resume(run_dir)["env_steps"] == LOCKSTEP_STEPS

    def course(d: Path) -> list[dict]:
        return [{k: v for k, v in json.loads(x).items() if k != "wall_time_s"}
                for x in (d / "metrics.jsonl").read_text().splitlines()]

    assert [r["env_steps"] for r in course(run_dir)] == [300, 600]
    assert course(run_dir) == course(tmp_path / "full")
    a, b = (ReplayStore(3, 1, LOCKSTEP_STEPS, d / "checkpoints" / "replay", block_size=10**6)
            for d in (tmp_path / "full", run_dir))
    for k, v in a.timeline.items():
        np.testing.assert_array_equal(v, b.timeline[k], err_msg=k)
    for split in ("train", "heldout"):
        x, y = getattr(a, split), getattr(b, split)
        assert x.available == y.available
        for name in ("obs", "action", "reward", "next_obs"):
            np.testing.assert_array_equal(x.field(name, np.arange(x.available)), y.field(name, np.arange(y.available)),
                                          err_msg=f"{split}.{name}")
