"""Fixtures of the analysis tests: one torch thread, a tiny real run and its exported dataset."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses
from pathlib import Path

import pytest
import torch

from avtd_dist import rundir
from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig

torch.set_num_threads(1)


def tiny_config(run_dir: Path, **over: object) -> ExperimentConfig:
    """Pendulum with 16-unit networks: a run of a few hundred steps takes seconds."""
    base = ExperimentConfig(
        env="Pendulum-v1", agents=("ln", "wd0.01"), utd=1, steps=600, warmup=100, eval_every=300, eval_episodes=1,
        mc_trajectories=1, checkpoint_every=0, progress=False, torch_threads=1, run_dir=str(run_dir),
        sac=SACConfig(hidden_dims=(16, 16), batch_size=16), avtd=AVTDConfig(validate_every=100, heldout_every=1),
    )
    return dataclasses.replace(base, **over)  # type: ignore[arg-type]


@pytest.fixture(name="tiny_config")
def tiny_config_fixture():  # noqa: ANN201
    """tiny_config(run_dir, **overrides) -> ExperimentConfig."""
    return tiny_config


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished real run (SerialRunner): 600 Pendulum steps, every second episode held out."""
    from avtd_dist.runners.serial import SerialRunner

    d = tmp_path_factory.mktemp("analysis") / "run"
    config = tiny_config(d)
    rundir.create(config)
    SerialRunner(config, d).run()
    return d


@pytest.fixture(scope="session")
def tiny_dataset(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from avtd_dist.analysis import dataset

    return dataset.save(dataset.export_run(tiny_run), tmp_path_factory.mktemp("data") / "pendulum.npz")
