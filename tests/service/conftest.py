"""Fixtures of the service suite: one local Ray instance on loopback (2 CPUs, small object store), tiny configs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig, ServiceConfig

torch.set_num_threads(1)


def tiny_config(**overrides) -> ExperimentConfig:  # noqa: ANN003
    """Pendulum, two agents, 32-unit networks: a run of a few hundred steps takes seconds."""
    service = overrides.pop("service", ServiceConfig(tolerance=0, weight_sync_every=1, learner_checkpoint_every=100))
    avtd = overrides.pop("avtd", AVTDConfig(validate_every=50, heldout_every=1))
    base = dict(env="Pendulum-v1", agents=("ln", "wd0.01"), utd=1, steps=400, warmup=100, eval_every=200,
                eval_episodes=1, mc_trajectories=1, checkpoint_every=0, progress=False, seed=3, torch_threads=1,
                sac=SACConfig(hidden_dims=(32, 32), batch_size=32), avtd=avtd, service=service)
    base.update(overrides)
    return ExperimentConfig(**base)


@pytest.fixture
def make_config():  # noqa: ANN201
    return tiny_config


@pytest.fixture(scope="session")
def ray_local():  # noqa: ANN201
    """A real local Ray instance for the in-process service tests; shut down after the session."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", object_store_memory=256 * 2**20,
             logging_level="WARNING")
    yield ray
    ray.shutdown()
