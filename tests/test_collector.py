"""The Collector on a real env: splits follow the schedule; NaN/inf data is rejected, counted, ends the episode."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from avtd_dist import rundir
from avtd_dist.collector import Collector, episode_seed
from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig
from avtd_dist.envs import make_env
from avtd_dist.evaluation import rollout
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.schedule import EpisodeSchedule


class InjectNonFinite(gym.Wrapper):
    """A real env whose `at`-th steps (counted over its whole life, 1-based) return NaN obs or inf reward."""

    def __init__(self, env: gym.Env, nan_obs_at: set[int], inf_reward_at: set[int]) -> None:
        super().__init__(env)
        self.nan_obs_at, self.inf_reward_at, self.count = nan_obs_at, inf_reward_at, 0

    def step(self, action):  # noqa: ANN001, ANN201
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        if self.count in self.nan_obs_at:
            obs = obs.copy()
            obs[0] = np.nan
        if self.count in self.inf_reward_at:
            reward = float("inf")
        return obs, reward, terminated, truncated, info


def test_splits_follow_the_schedule_and_episodes_are_seeded() -> None:
    env = make_env("Pendulum-v1")
    col = Collector(env, EpisodeSchedule(heldout_every=2), seed=4)
    steps = [col.step(0, None) for _ in range(200 * 6)]
    by_episode = {s.episode: s.split for s in steps}
    assert by_episode == {0: "train", 1: "train", 2: "heldout", 3: "train", 4: "train", 5: "heldout"}
    assert [s.episode for s in steps] == [t // 200 for t in range(1200)]
    assert [(split, length) for split, _, length in col.finished] == [
        ("train", 200), ("train", 200), ("heldout", 200), ("train", 200), ("train", 200), ("heldout", 200)]
    # Pendulum ends only by the time limit: the 200th step of each episode is truncated, none terminated.
    assert [i for i, s in enumerate(steps) if s.truncated] == [200 * e + 199 for e in range(6)]
    assert not any(s.terminated for s in steps)
    # Each episode begins from env.reset(seed=episode_seed(seed, episode)).
    fresh = make_env("Pendulum-v1")
    for e in (0, 3):
        first, _ = fresh.reset(seed=episode_seed(4, e))
        assert np.array_equal(steps[200 * e].obs, first)
    # Returns are the sums of the steps' rewards.
    assert np.isclose(col.finished[0][1], sum(s.reward for s in steps[:200]))
    assert all(np.all(np.abs(s.action) <= 1) for s in steps)
    env.close()
    fresh.close()


def test_non_finite_steps_are_rejected_counted_and_end_the_episode() -> None:
    env = InjectNonFinite(make_env("Pendulum-v1"), nan_obs_at={50}, inf_reward_at={300})
    col = Collector(env, EpisodeSchedule(10), seed=0)
    steps = [col.step(0, None) for _ in range(450)]
    rejected = [i for i, s in enumerate(steps) if s.rejected]
    assert rejected == [49, 299]  # The 50th and 300th steps.
    assert col.nan_rejections == 2
    # The NaN step ended episode 0 after 50 steps; episode 1 ran its full 200; the inf ended episode 2.
    assert [length for _, _, length in col.finished] == [50, 200, 50]
    assert steps[50].episode == 1 and steps[250].episode == 2 and steps[300].episode == 3
    assert all(np.all(np.isfinite(s.obs)) for s in steps)  # Nothing continues from a NaN state.
    assert np.isfinite(col.finished[0][1])  # The rejected reward is not added to the return.
    env.close()


class NonFiniteResets(gym.Wrapper):
    """A real env whose first `bad` resets return a NaN observation."""

    def __init__(self, env: gym.Env, bad: int) -> None:
        super().__init__(env)
        self.bad = bad

    def reset(self, **kwargs):  # noqa: ANN003, ANN201
        obs, info = self.env.reset(**kwargs)
        if self.bad > 0:
            self.bad -= 1
            obs = np.full_like(obs, np.nan)
        return obs, info


def test_non_finite_resets_are_counted_and_an_env_that_never_recovers_is_an_error() -> None:
    col = Collector(NonFiniteResets(make_env("Pendulum-v1"), bad=3), EpisodeSchedule(heldout_every=10), seed=0)
    step = col.step(0, None)
    assert col.nan_rejections == 3 and step.episode == 3 and np.all(np.isfinite(step.obs))
    stuck = Collector(NonFiniteResets(make_env("Pendulum-v1"), bad=10**9), EpisodeSchedule(heldout_every=10), seed=0)
    with pytest.raises(RuntimeError, match="Pendulum-v1: 100 resets in a row returned a non-finite observation"):
        stuck.step(0, None)


def test_an_evaluation_episode_without_a_valid_step_keeps_an_empty_trajectory() -> None:
    env = InjectNonFinite(make_env("Pendulum-v1"), nan_obs_at={1}, inf_reward_at=set())
    ro = rollout(env, lambda obs: np.zeros(1, np.float32), episodes=2, seed=0, keep=2)
    assert [len(r) for r in ro.rewards] == [0, 200] and ro.returns[0] == 0.0
    assert [o.shape for o in ro.obs] == [(0, 3), (200, 3)] and [a.shape for a in ro.actions] == [(0, 1), (200, 1)]
    assert np.concatenate(ro.obs).shape == (200, 3)  # The MC-bias evaluation concatenates them.
    nan_start = rollout(NonFiniteResets(make_env("Pendulum-v1"), bad=1), lambda obs: np.zeros(1, np.float32),
                        episodes=1, seed=0, keep=1)
    assert nan_start.returns == [0.0] and nan_start.obs[0].shape == (0, 3)


def test_policy_is_used_after_warmup() -> None:
    env = make_env("Pendulum-v1")
    col = Collector(env, EpisodeSchedule(10), seed=0)
    step = col.step(1, lambda obs: np.full(1, 0.25, np.float32))
    assert step.agent == 1 and step.action.tolist() == [0.25]
    env.close()


def test_serial_runner_does_not_insert_rejected_steps_and_reports_them(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = ExperimentConfig(env="Pendulum-v1", agents=("none",), utd=1, steps=600, warmup=100, eval_every=300,
                           eval_episodes=1, mc_trajectories=1, checkpoint_every=0, progress=False, torch_threads=1,
                           sac=SACConfig(hidden_dims=(32, 32), batch_size=32), avtd=AVTDConfig(validate_every=100,
                           heldout_every=1), run_dir=str(tmp_path / "run"))
    path = rundir.create(cfg)
    runner = SerialRunner(dataclasses.replace(cfg, run_dir=str(path)), path)
    runner.collector.env = InjectNonFinite(runner.env, nan_obs_at={120, 500}, inf_reward_at={333})
    runner.run()
    train, heldout = runner.train, runner.heldout
    assert train.inserted + heldout.inserted == 600 - 3
    for buf in (train, heldout):
        for field in ("obs", "next_obs", "reward"):
            assert np.all(np.isfinite(getattr(buf, field)[: len(buf)]))
    records = rundir.MetricsLog(path).read()
    assert [r["env_steps"] for r in records] == [300, 600]
    assert [r["nan_rejections"] for r in records] == [1, 3]  # Steps 120 by the first evaluation; 333, 500 after.
