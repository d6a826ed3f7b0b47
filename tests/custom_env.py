"""A user's own environment, for the env-factory and module:Env-v0 tests: a point that should reach a goal."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class PointMass(gym.Env):
    """x' = x + 0.1·a on a line, reward −|x − goal|, 50 steps (truncated)."""

    def __init__(self, goal: float = 1.0, steps: int = 50) -> None:
        self.goal, self.steps = goal, steps
        self.observation_space = gym.spaces.Box(-10, 10, (2,), np.float32)
        self.action_space = gym.spaces.Box(-2, 2, (1,), np.float32)
        self.x, self.t = 0.0, 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # noqa: ANN201
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1, 1)), 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.goal], np.float32)

    def step(self, action):  # noqa: ANN001, ANN201
        self.x = float(np.clip(self.x + 0.1 * float(np.asarray(action)[0]), -10, 10))
        self.t += 1
        return self._obs(), -abs(self.x - self.goal), False, self.t >= self.steps, {}


class Discrete(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)


def make_point(goal: float = 1.0, steps: int = 50) -> gym.Env:
    return PointMass(goal, steps)


def make_discrete() -> gym.Env:
    return Discrete()


def make_nothing() -> str:
    return "not an env"


gym.register("PointMass-v0", entry_point=PointMass)
