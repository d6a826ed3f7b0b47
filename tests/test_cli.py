"""The `avtd-dist` CLI as a user runs it: bad input → exit 2 and one line naming the field, fast."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from avtd_dist import checkpoint

CLI = str(Path(sys.executable).with_name("avtd-dist"))
FAST_S = 30.0  # Only a sanity bound: on an idle 2-core machine these exit in 0.1–1.5 s; load varies.
HEAVY = ("torch", "ray")  # Bad input must be refused before these are even imported.


def avtd(*args: str, cwd: Path | None = None, timeout: float = 120) -> tuple[int, str, str, float]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")
    t = time.perf_counter()
    p = subprocess.run([CLI, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
    return p.returncode, p.stdout, p.stderr, time.perf_counter() - t


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip()]


def heavy_imports(*args: str, cwd: Path | None = None) -> list[str]:
    """The heavy top-level packages the CLI imports for these arguments (python -X importtime)."""
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "avtd_dist.cli", *args], capture_output=True,
                       text=True, timeout=120, cwd=cwd, env=dict(os.environ, MUJOCO_GL="egl"))
    mods = {line.split("|")[-1].strip() for line in p.stderr.splitlines() if line.startswith("import time:")}
    return sorted(m for m in mods if m in HEAVY)


@pytest.mark.parametrize(("args", "field", "mentions"), [
    (["train", "--agents", "ln,bogus"], "agents", ["bogus", "ln+wd0.01"]),
    (["train", "--env", "Hoper-v5"], "env", ["Hoper-v5", "Hopper-v5"]),
    (["train", "--preset", "nope"], "preset", ["nope", "demo", "paper-gym", "paper-dmc"]),
    (["train", "--utd", "0"], "utd", ["positive"]),
    (["train", "--avtd.epsilon", "1.5"], "avtd.epsilon", ["[0, 1]"]),
    (["train", "--avtd.selection", "best"], "avtd.selection", ["valid_td", "fixed:<agent>"]),
    (["train", "--env", "CartPole-v1"], "env", ["CartPole-v1", "Box"]),
    (["train", "--agents", "sn", "--sac.hidden-dims", "256"], "sac.hidden_dims", ["sn", "two hidden layers"]),
    (["train", "--sac.target-entropy", "nan"], "sac.target_entropy", ["finite"]),
    (["train", "--sac.init-temperature", "inf"], "sac.init_temperature", ["finite"]),
    (["train", "--service.max-restarts", "-5"], "service.max_restarts", ["-1", "-5"]),
    (["train", "--service.learner-checkpoint-every", "-1"], "service.learner_checkpoint_every", ["≥ 0"]),
    (["train", "--service.cluster-timeout-s", "0"], "service.cluster_timeout_s", ["> 0", "got 0"]),
    (["resume", "{tmp}"], "run_dir", ["not a run directory"]),
    (["eval", "{tmp}"], "run_dir", ["not a run directory"]),
    (["train", "--dry-run", "--run-dir", "{tmp}/a-file"], "run_dir", ["is a file"]),
])
def test_bad_input_exits_2_with_one_line_naming_the_field(args: list[str], field: str, mentions: list[str],
                                                          tmp_path: Path) -> None:
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    (tmp_path / "a-file").write_text("")
    rc, out, err, elapsed = avtd(*args, cwd=tmp_path)
    assert rc == 2, (out, err)
    lines = error_lines(err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"avtd-dist: error: {field}:"), lines[0]
    for word in mentions:
        assert word in lines[0], (word, lines[0])
    assert elapsed < FAST_S, elapsed
    assert not (tmp_path / "runs").exists()  # Nothing was started.
    assert heavy_imports(*args, cwd=tmp_path) == []


def test_unknown_command_exits_2() -> None:
    rc, _, err, _ = avtd("frobnicate")
    assert rc == 2 and "frobnicate" in err and "train" in err


def test_dry_run_prints_the_resolved_config() -> None:
    rc, out, _, _ = avtd("train", "--preset", "paper-gym", "--dry-run", "--steps", "1234", "--agents", "ln", "sn")
    assert rc == 0
    config = json.loads(out)
    assert config["steps"] == 1234 and config["agents"] == ["ln", "sn"]
    # The rest is the preset's: paper-gym is UTD 20, actor every 20 critic updates, 5k warm-up, Hopper.
    resolved = (config["env"], config["utd"], config["actor_update_period"], config["warmup"])
    assert resolved == ("Hopper-v5", 20, 20, 5000)
    rc, out, _, _ = avtd("train", "--dry-run")
    assert rc == 0 and json.loads(out)["env"] == "Pendulum-v1"  # The demo preset is the default.


def test_train_then_resume_a_finished_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    rc, out, err, _ = avtd("train", "--agents", "none", "--steps", "300", "--warmup", "100", "--eval-every", "300",
                           "--eval-episodes", "1", "--mc-trajectories", "1", "--no-progress", "--torch-threads", "1",
                           "--sac.hidden-dims", "32", "32", "--run-dir", str(run_dir), cwd=tmp_path)
    assert rc == 0, err
    assert json.loads(out.strip().splitlines()[-1])["env_steps"] == 300
    assert json.loads((run_dir / "config.json").read_text())["steps"] == 300
    metrics = run_dir / "metrics.jsonl"
    assert [json.loads(line)["env_steps"] for line in metrics.read_text().splitlines()] == [300]
    # `eval` reads the checkpoint and leaves metrics.jsonl alone, records past the checkpoint included
    # (as a run still training has them); its record goes to eval.jsonl.
    with metrics.open("a") as f:
        f.write(json.dumps({"env_steps": 400}) + "\n")
    rc, out, err, _ = avtd("eval", str(run_dir), "--episodes", "1", cwd=tmp_path)
    assert rc == 0, err
    assert json.loads(out.strip().splitlines()[-1])["env_steps"] == 300
    assert [json.loads(line)["env_steps"] for line in metrics.read_text().splitlines()] == [300, 400]
    assert [json.loads(line)["env_steps"] for line in (run_dir / "eval.jsonl").read_text().splitlines()] == [300]
    rc, out, err, _ = avtd("resume", str(run_dir), "--no-progress", cwd=tmp_path)
    assert rc == 0, err
    assert json.loads(out.strip().splitlines()[-1])["env_steps"] == 300
    # A resume goes on from the checkpoint: what was logged after it is dropped (to be redone).
    assert [json.loads(line)["env_steps"] for line in metrics.read_text().splitlines()] == [300]
    # A second `train` into the same directory is refused by name.
    rc, _, err, _ = avtd("train", "--run-dir", str(run_dir), "--steps", "300", cwd=tmp_path)
    assert rc == 2 and error_lines(err)[-1].startswith("avtd-dist: error: run_dir:")


def test_resume_of_a_directory_with_a_broken_config_names_run_dir(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"utd": 1, "no_such_field": 3}))
    rc, _, err, elapsed = avtd("resume", str(tmp_path))
    assert rc == 2 and elapsed < FAST_S
    lines = error_lines(err)
    assert len(lines) == 1 and lines[0].startswith("avtd-dist: error: run_dir:") and "no_such_field" in lines[0]


def test_version_and_usage() -> None:
    from avtd_dist import __version__

    rc, out, _, _ = avtd("--version")
    assert rc == 0 and out.strip() == f"avtd-dist {__version__}"
    rc, out, _, _ = avtd("--help")
    assert rc == 0 and all(f"  {verb} " in out for verb in ("train", "resume", "eval", "serve", "bench", "plot",
                                                             "analyze"))


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_cuda_device_is_refused_by_dry_run(tmp_path: Path) -> None:
    rc, _, err, _ = avtd("train", "--dry-run", "--device", "cuda", cwd=tmp_path)
    lines = error_lines(err)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("avtd-dist: error: device: cuda: this machine has no")


TINY = ("--agents", "none", "--warmup", "100", "--eval-every", "200", "--eval-episodes", "1", "--mc-trajectories",
        "1", "--no-progress", "--torch-threads", "1", "--sac.hidden-dims", "32", "32", "--checkpoint-every", "200")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_checkpoints_says_where_and_exits_128_plus_it(tmp_path: Path, sig: int) -> None:
    run_dir = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")
    proc = subprocess.Popen([CLI, "train", *TINY, "--steps", "100000", "--run-dir", str(run_dir)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    deadline = time.monotonic() + 300
    while not (run_dir / "metrics.jsonl").exists() or not (run_dir / "metrics.jsonl").read_text():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-2000:]
    state = checkpoint.load(run_dir / "checkpoints" / "state.pt")
    assert 200 <= state["env_steps"] < 100_000
    assert f"stopped at env step {state['env_steps']} of 100000" in err and f"avtd-dist resume {run_dir}" in err
    assert out == ""  # No closing line of a finished run.


@pytest.mark.slow
def test_resume_steps_extends_a_finished_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    rc, _, err, _ = avtd("train", *TINY, "--steps", "200", "--run-dir", str(run_dir), cwd=tmp_path)
    assert rc == 0, err
    rc, _, err, _ = avtd("resume", str(run_dir), "--steps", "100", cwd=tmp_path)
    assert rc == 2 and "steps: a resume can extend the budget, not shorten it" in err
    rc, out, err, _ = avtd("resume", str(run_dir), "--steps", "400", "--no-progress", cwd=tmp_path)
    assert rc == 0, err
    final = json.loads(out.strip().splitlines()[-1])
    assert final["env_steps"] == 400 and "greedy_agent" in final
    assert [json.loads(line)["env_steps"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()] == [
        200, 400]
    assert json.loads((run_dir / "config.json").read_text())["steps"] == 400
