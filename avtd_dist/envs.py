"""Environments: any Gymnasium id and every DMC task through Shimmy, as flat float32 boxes in [-1, 1]."""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping

import gymnasium as gym
import numpy as np

# Headless machines have no display for GLFW; physics needs no renderer at all.
os.environ.setdefault("MUJOCO_GL", "egl")


class UnknownEnvError(ValueError):
    """An environment id that is not registered."""


def _registry() -> Mapping[str, object]:
    try:  # Importing Shimmy registers the dm_control/<domain>-<task>-v0 ids.
        import shimmy

        gym.register_envs(shimmy)
    except ImportError:  # pragma: no cover - shimmy is a dependency
        pass
    return gym.registry


def check_env_id(env_id: str) -> None:
    """Raises UnknownEnvError, naming the closest registered ids, unless `env_id` is registered."""
    registry = _registry()
    if env_id not in registry:
        close = difflib.get_close_matches(env_id, list(registry), n=5, cutoff=0.5)
        hint = f"; closest: {', '.join(close)}" if close else "; e.g. Hopper-v5, dm_control/fish-swim-v0"
        raise UnknownEnvError(f"unknown environment id {env_id!r}{hint}")


class FlatFloat32(gym.ObservationWrapper):
    """Flattens any (Dict) observation to one float32 vector."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._space = env.observation_space
        flat = gym.spaces.flatten_space(self._space)
        if not isinstance(flat, gym.spaces.Box):
            raise ValueError(f"the observation space {self._space} does not flatten to a Box")
        self.observation_space = gym.spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32),
                                                dtype=np.float32)

    def observation(self, observation: object) -> np.ndarray:
        return np.asarray(gym.spaces.flatten(self._space, observation), dtype=np.float32)


def make_env(env_id: str, seed: int | None = None) -> gym.Env:
    """Builds an environment for the agents.

    Observations become flat float32 vectors and actions are rescaled to [-1, 1]. Termination
    and time-limit truncation stay apart (Gymnasium's `terminated` / `truncated`).

    Args:
        env_id: a Gymnasium id (``Hopper-v5``) or Shimmy's DMC id (``dm_control/fish-swim-v0``).
        seed: seeds the action space (the episodes are seeded at each reset by the caller).

    Raises:
        UnknownEnvError: the id is not registered (the message names the closest ids).
        ValueError: the action space is not a bounded Box.
    """
    check_env_id(env_id)
    env = gym.make(env_id)
    box = env.action_space
    if not isinstance(box, gym.spaces.Box) or not np.all(np.isfinite(box.low)) or not np.all(np.isfinite(box.high)):
        env.close()
        raise ValueError(f"{env_id}: needs a bounded continuous (Box) action space; got {box}")
    try:
        env = FlatFloat32(env)
    except ValueError:
        env.close()
        raise
    if not (np.allclose(box.low, -1) and np.allclose(box.high, 1)):
        ones = np.ones(box.shape, np.float32)
        env = gym.wrappers.RescaleAction(env, -ones, ones)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def env_dims(env: gym.Env) -> tuple[int, int]:
    """(obs_dim, act_dim) of a flat env from make_env."""
    obs, act = env.observation_space.shape, env.action_space.shape
    if obs is None or act is None:
        raise ValueError(f"env_dims: spaces without a shape ({env.observation_space}, {env.action_space})")
    return int(np.prod(obs)), int(np.prod(act))
