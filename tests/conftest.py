"""Shared fixtures of the core suite: one torch thread (the machine is shared), small SAC configs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from avtd_dist.config import SACConfig
from avtd_dist.types import Batch

torch.set_num_threads(1)

OBS_DIM, ACT_DIM = 3, 2


@pytest.fixture(autouse=True)
def _float32_matmuls():  # noqa: ANN202
    """Every test starts at float32 matmul precision, and a test that lowers it cannot leak it."""
    torch.set_float32_matmul_precision("highest")
    yield
    torch.set_float32_matmul_precision("highest")


@pytest.fixture(scope="session")
def bf16_matmuls() -> bool:
    """Whether `medium` really changes a float32 product on this machine (oneDNN bf16 kernels)."""
    a, b = torch.randn(2, 64, 64, generator=torch.Generator().manual_seed(0)).unbind(0)
    exact = torch.bmm(a[None], b[None])
    torch.set_float32_matmul_precision("medium")
    try:
        low = torch.bmm(a[None], b[None])
    finally:
        torch.set_float32_matmul_precision("highest")
    return not torch.equal(exact, low)


@pytest.fixture
def small_sac() -> SACConfig:
    """A SAC config small enough for millisecond updates."""
    return SACConfig(hidden_dims=(16, 16), batch_size=8)


def _random_batch(n: int, seed: int = 0, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM,
                 terminated_frac: float = 0.3) -> Batch:
    """A batch of n made-up transitions [n, ·] with some terminations."""
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(n, obs_dim, generator=g),
        action=torch.rand(n, act_dim, generator=g) * 2 - 1,
        reward=torch.randn(n, generator=g),
        next_obs=torch.randn(n, obs_dim, generator=g),
        terminated=(torch.rand(n, generator=g) < terminated_frac).float(),
    )


def _fill_buffer(buffer, n: int, seed: int = 0, episode_len: int = 10) -> None:  # noqa: ANN001
    """Adds n made-up transitions to a ReplayBuffer, an episode every `episode_len` steps."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        buffer.add(rng.normal(size=buffer.obs_dim).astype(np.float32),
                   rng.uniform(-1, 1, buffer.act_dim).astype(np.float32), float(rng.normal()),
                   rng.normal(size=buffer.obs_dim).astype(np.float32),
                   # Even episodes end by termination, odd ones by a time-limit truncation.
                   terminated=(i % episode_len == episode_len - 1) and (i // episode_len) % 2 == 0,
                   truncated=(i % episode_len == episode_len - 1) and (i // episode_len) % 2 == 1,
                   episode=i // episode_len)


@pytest.fixture
def make_batch():  # noqa: ANN201
    """make_batch(n, seed=0, obs_dim=3, act_dim=2, terminated_frac=0.3) -> Batch [n, ·]."""
    return _random_batch


@pytest.fixture
def fill_buffer():  # noqa: ANN201
    """fill_buffer(buffer, n, seed=0, episode_len=10): adds n made-up transitions."""
    return _fill_buffer
