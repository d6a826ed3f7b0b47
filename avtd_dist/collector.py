"""Environment stepping with the episode schedule, warm-up, and the rejection of non-finite data."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from avtd_dist.schedule import EpisodeSchedule, Split


def episode_seed(seed: int, episode: int) -> int:
    """Every episode is reset with its own seed, so a run resumed at an episode boundary replays exactly."""
    return seed * 1_000_003 + episode


@dataclasses.dataclass
class Step:
    """One environment step as the collector saw it."""

    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    episode: int
    split: Split
    agent: int
    rejected: bool  # Non-finite observation or reward: not to be inserted.

    def transition(self) -> dict[str, np.ndarray | np.generic]:
        return {"obs": self.obs, "action": self.action, "reward": np.float32(self.reward),
                "next_obs": self.next_obs, "terminated": np.float32(self.terminated),
                "truncated": np.float32(self.truncated), "episode": np.int64(self.episode)}


MAX_BAD_RESETS = 100  # Consecutive resets to a non-finite observation before the collector gives up.


class Collector:
    """Steps one environment; starts episodes by the schedule and ends one on non-finite data.

    Args:
        env: a flat env from make_env.
        schedule: which episodes are held out.
        seed: the experiment seed (episode seeds and the warm-up action stream derive from it).
    """

    def __init__(self, env: gym.Env, schedule: EpisodeSchedule, seed: int) -> None:
        self.env, self.schedule, self.seed = env, schedule, seed
        self.rng = np.random.default_rng([seed, 3])
        self.obs: np.ndarray | None = None
        self.episode = -1
        self.split: Split = "train"
        self.episode_return, self.episode_length = 0.0, 0
        self.nan_rejections = 0
        self.finished: list[tuple[Split, float, int]] = []  # (split, return, length) of ended episodes.

    def begin_if_needed(self) -> None:
        """Starts the next episode if none is running; a reset to a non-finite observation is counted
        and the next episode is tried, up to MAX_BAD_RESETS in a row (then RuntimeError)."""
        bad = 0
        while self.obs is None:
            if bad >= MAX_BAD_RESETS:
                raise RuntimeError(f"{self.env.spec.id if self.env.spec else self.env}: {bad} resets in a row "
                                   f"returned a non-finite observation")
            bad += 1
            self.episode, self.split = self.schedule.next_episode()
            obs, _ = self.env.reset(seed=episode_seed(self.seed, self.episode))
            self.episode_return, self.episode_length = 0.0, 0
            if np.all(np.isfinite(obs)):
                self.obs = obs
            else:
                self.nan_rejections += 1

    def random_action(self) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.env.action_space.shape).astype(np.float32)

    def step(self, agent: int, policy: Callable[[np.ndarray], np.ndarray] | None) -> Step:
        """One step with `policy` (None: a uniform random action, the warm-up)."""
        self.begin_if_needed()
        obs = self.obs
        assert obs is not None
        action = self.random_action() if policy is None else np.asarray(policy(obs), np.float32)
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        rejected = not (np.all(np.isfinite(next_obs)) and np.isfinite(float(reward)))
        step = Step(obs, action, float(reward), np.asarray(next_obs, np.float32), bool(terminated),
                    bool(truncated), self.episode, self.split, agent, rejected)
        self.episode_length += 1
        if rejected:
            # A NaN/inf from the environment: nothing is inserted and the episode ends here,
            # since no valid state remains to continue from.
            self.nan_rejections += 1
            self._end()
        else:
            self.episode_return += float(reward)
            self.obs = step.next_obs
            if terminated or truncated:
                self._end()
        return step

    def _end(self) -> None:
        self.finished.append((self.split, self.episode_return, self.episode_length))
        self.obs = None

    def resume_episode(self, episode: int, split: Split, actions: np.ndarray, next_obs: np.ndarray,
                       episode_return: float) -> bool:
        """Continues an episode a stopped run was in: resets with its seed and replays its recorded actions,
        so the environment is where it was (checked against the recorded observations). False, and no
        episode in progress, if the replay does not reproduce them (a nondeterministic environment)."""
        obs, _ = self.env.reset(seed=episode_seed(self.seed, episode))
        for a, expected in zip(actions, next_obs):
            obs, _, terminated, truncated, _ = self.env.step(np.asarray(a, np.float32))
            if terminated or truncated or not np.allclose(obs, expected, rtol=1e-5, atol=1e-6):
                self.obs = None
                return False
        if len(actions) and not np.allclose(obs, next_obs[-1], rtol=1e-5, atol=1e-6):
            self.obs = None
            return False
        self.episode, self.split = episode, split
        self.obs = np.asarray(obs, np.float32)
        self.episode_return, self.episode_length = float(episode_return), len(actions)
        return True

    def open_episode(self) -> dict[str, object] | None:
        """The episode in progress (id, split, return, length), None at a boundary."""
        if self.obs is None:
            return None
        return {"episode": self.episode, "split": self.split, "return": self.episode_return,
                "length": self.episode_length}

    @property
    def at_boundary(self) -> bool:
        return self.obs is None
