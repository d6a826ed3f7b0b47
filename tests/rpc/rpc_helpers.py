"""Helpers of the gRPC tests: a small experiment config and the example client, loaded from examples/."""

from __future__ import annotations

import dataclasses
import importlib.util
import time
from pathlib import Path
from types import ModuleType

from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig

ROOT = Path(__file__).resolve().parents[2]


def small_config(run_dir: str, **overrides: object) -> ExperimentConfig:
    """Pendulum-v1 with small networks: a few hundred steps run in seconds on one core."""
    base = ExperimentConfig(
        env="Pendulum-v1", agents=("ln", "wd0.01"), utd=2, steps=600, warmup=100, seed=3, eval_every=300,
        eval_episodes=1, mc_trajectories=1, checkpoint_every=0, progress=False, torch_threads=1, run_dir=run_dir,
        sac=SACConfig(hidden_dims=(32, 32), batch_size=32),
        avtd=AVTDConfig(heldout_every=2, validate_every=50, train_td_samples=64))
    return dataclasses.replace(base, **overrides)


def example_client() -> ModuleType:
    """examples/pendulum_client.py as a module (examples/ is not a package)."""
    spec = importlib.util.spec_from_file_location("pendulum_client", ROOT / "examples" / "pendulum_client.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def wait_done(client, timeout: float = 60.0):  # noqa: ANN001, ANN201
    """Status once the learners have processed the last step of the budget (the final evaluation included)."""
    end = time.monotonic() + timeout
    while not (status := client.status()).done:
        assert time.monotonic() < end, f"not done after {timeout} s: {status}"
        time.sleep(0.05)
    return status
