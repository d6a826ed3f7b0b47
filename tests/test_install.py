"""A bare install (no extras) trains on the core alone, and each feature that needs an extra says which."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def bare(tmp_path_factory) -> Path:  # noqa: ANN001
    """A fresh venv with `pip install torch==2.13.0 <repo>`: the core dependencies and nothing else."""
    venv = tmp_path_factory.mktemp("bare") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    done = subprocess.run([str(venv / "bin" / "pip"), "install", "--quiet", "torch==2.13.0", str(ROOT)],
                          capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    return venv / "bin"


def test_the_core_install_has_no_extra(bare: Path) -> None:
    code = "import importlib.util as u; print([m for m in ('ray', 'grpc', 'prometheus_client', 'tensorboard', " \
           "'scipy', 'matplotlib', 'dm_control', 'shimmy', 'onnx', 'moviepy', 'wandb') if u.find_spec(m)])"
    out = subprocess.run([str(bare / "python"), "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "[]", out


def test_the_core_install_trains_the_demo(bare: Path, tmp_path: Path) -> None:
    done = subprocess.run([str(bare / "avtd-dist"), "train", "--preset", "demo", "--steps", "300", "--no-progress",
                           "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["env_steps"] == 300
    assert "[observability] extra" in done.stderr  # No TensorBoard events, and it says so once.
    from avtd_dist import __version__

    version = subprocess.run([str(bare / "avtd-dist"), "--version"], capture_output=True, text=True, timeout=60)
    assert version.stdout.strip() == f"avtd-dist {__version__}"


@pytest.mark.parametrize(("args", "field", "extra"), [
    (["train", "--dry-run", "--backend", "ray"], "backend", "ray"),
    (["serve"], "serve", "grpc"),
    (["train", "--dry-run", "--service.metrics-port", "9464"], "service.metrics_port", "observability"),
    (["train", "--dry-run", "--env", "dm_control/cartpole-swingup-v0"], "env", "dmc"),
    (["analyze", "tables"], "analyze", "analysis"),
    (["plot", "somewhere"], "plot", "analysis"),
    (["train", "--dry-run", "--eval-video", "1"], "eval_video", "video"),
    (["train", "--dry-run", "--wandb-project", "x"], "wandb_project", "wandb"),
])
def test_a_feature_without_its_extra_names_it(bare: Path, args: list[str], field: str, extra: str) -> None:
    done = subprocess.run([str(bare / "avtd-dist"), *args], capture_output=True, text=True, timeout=120)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"avtd-dist: error: {field}:") and f"pip install 'avtd-dist[{extra}]'" in lines[0]
