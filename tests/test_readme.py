"""Every command the README gives is run: here (train lines with --dry-run, the run-directory verbs on a
small run, `make lint`, `make train`), or by the test or CI script named for it below."""

from __future__ import annotations

import contextlib
import io
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from avtd_dist.cli import main
from avtd_dist.config import preset

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
AVTD = str(Path(sys.executable).with_name("avtd-dist"))

# Commands run elsewhere: a pattern → (the file that runs it, what that file must contain).
ELSEWHERE = {
    r"^make test$": (".ci/run", "make test"),
    r"^make test-fast$": ("Makefile", 'test-fast: setup\n\t$(BIN)/pytest tests -m "not slow"'),
    r"^ray start --head": ("tests/service/ray_head.py", '"start", "--head"'),
    r"^ray job submit .* -- avtd-dist train --backend ray": ("tests/service/test_cluster_job.py", '"job", "submit"'),
    r"^avtd-dist serve --preset demo --bind 127\.0\.0\.1:\d+ --exit-when-done &$":
        ("tests/rpc/test_rpc_learning.py", '"serve"'),
    r"^python examples/pendulum_client\.py --target 127\.0\.0\.1:\d+ --stop$":
        ("tests/rpc/test_rpc_learning.py", '"pendulum_client.py"'),
    r"^python tools/import_graph\.py --write$": ("tests/test_layers.py", "doc_with_drawing"),
}
RUN_DIR_VERBS = ("resume", "eval", "plot", "export")  # Run here, on a small run in runs/mine.
HERE = (r"^make train$", r"^make lint$", r"^avtd-dist train --help$")


def commands() -> list[str]:
    out = []
    for block in re.findall(r"```bash\n(.*?)```", README, re.S):
        for line in block.splitlines():
            line = re.split(r"\s+# ", line)[0].strip()
            if line:
                out.append(line)
    return out


def test_every_readme_command_is_covered():
    uncovered = []
    for cmd in commands():
        words = shlex.split(cmd.rstrip("&"))
        if words[:2] == ["avtd-dist", "train"] and "--help" not in words:
            continue  # Dry-run below.
        if words[0] == "avtd-dist" and words[1] in RUN_DIR_VERBS:
            continue
        if any(re.search(p, cmd) for p in HERE):
            continue
        hits = [(f, needle) for p, (f, needle) in ELSEWHERE.items() if re.search(p, cmd)]
        if not hits:
            uncovered.append(cmd)
        for f, needle in hits:
            assert needle in (ROOT / f).read_text(), f"{f} no longer runs {cmd!r}"
    assert not uncovered, f"README commands nothing runs: {uncovered}"


def test_every_readme_train_line_is_a_valid_invocation(monkeypatch):
    monkeypatch.chdir(ROOT)  # The README's commands run from the repository's root.
    lines = [c for c in commands() if c.startswith("avtd-dist train") and "--help" not in c]
    lines += [c[c.index("avtd-dist train"):] for c in commands() if c.startswith("ray job submit")]
    assert len(lines) >= 6
    for cmd in lines:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["train", "--dry-run", *shlex.split(cmd)[2:]]) == 0, cmd
        assert json.loads(out.getvalue())["env"], cmd


@pytest.mark.slow
def test_train_help_and_the_run_directory_verbs(tmp_path):
    assert subprocess.run([AVTD, "train", "--help"], capture_output=True, timeout=120).returncode == 0
    # runs/mine as the README's train line makes it, at a size that runs in seconds.
    small = ["--steps", "400", "--warmup", "100", "--eval-every", "200", "--eval-episodes", "1",
             "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32", "--no-progress"]
    line = next(c for c in commands() if c.endswith("--run-dir runs/mine"))
    words = shlex.split(line)
    words[words.index("--utd") + 1], words[words.index("--steps") + 1] = "1", "400"
    subprocess.run([AVTD, *words[1:], *small[2:]], cwd=tmp_path, check=True, capture_output=True, timeout=600)
    for cmd in commands():
        words = shlex.split(cmd)
        if words[0] == "avtd-dist" and words[1] in RUN_DIR_VERBS:
            done = subprocess.run([AVTD, *words[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, (cmd, done.stderr[-2000:])
    assert (tmp_path / "runs/mine/eval.jsonl").exists() and list((tmp_path / "runs/mine/plots").glob("*.png"))
    assert list((tmp_path / "runs/mine/export").glob("*.onnx"))


@pytest.mark.slow
def test_make_lint_is_clean():
    done = subprocess.run(["make", "lint"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


# The demo preset's own budget (6,000 steps, about ten minutes on two quiet cores and twice that on a
# busy one) is more than a test run should spend: the test runs the README's command, preset and all,
# with a shorter budget and an early held-out episode through `make train ARGS=...`.
DEMO_TEST_ARGS = "--steps 1200 --eval-every 600 --avtd.heldout-every 2"


@pytest.mark.slow
def test_make_train_runs_the_demo():
    done = subprocess.run(["make", "train", f"ARGS={DEMO_TEST_ARGS}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=850)
    assert done.returncode == 0, done.stderr[-3000:]
    # The run's closing line (make, called from make, may add its own "Leaving directory" lines).
    final = json.loads(next(line for line in reversed(done.stdout.splitlines()) if line.startswith("{")))
    run_dir = ROOT / final["run_dir"]
    try:
        records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
        config = json.loads((run_dir / "config.json").read_text())
        demo = preset("demo")  # The preset the README's command runs, apart from ARGS.
        assert (config["env"], tuple(config["agents"])) == (demo.env, demo.agents)
        assert (config["utd"], config["avtd"]["validate_every"]) == (demo.utd, demo.avtd.validate_every)
        assert [r["env_steps"] for r in records] == [600, 1200] and final["env_steps"] == 1200
        assert final["greedy_agent"] in config["agents"]
    finally:
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)
