"""The timed workloads: one update of this SAC (with replay sampling) and of Stable-Baselines3's SAC.

Every case includes drawing the minibatch from a replay buffer of random transitions on both
sides (this project's ReplayBuffer.sample; SB3's ReplayBuffer.sample inside `SAC.train`), so the
comparison is of what a training loop pays per update.
"""

from __future__ import annotations

import typing
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from avtd_dist.agent import SACGroup
from avtd_dist.config import SACConfig
from avtd_dist.replay import ReplayBuffer, stacked_sample
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

BUFFER = 20_000  # Random transitions in each replay buffer (sampling cost hardly depends on it).


def random_buffer(obs_dim: int, act_dim: int, n: int = BUFFER, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(obs_dim, act_dim, n)
    buf.add_many({
        "obs": rng.standard_normal((n, obs_dim), np.float32),
        "action": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "reward": rng.standard_normal(n, np.float32), "next_obs": rng.standard_normal((n, obs_dim), np.float32),
        "terminated": (rng.random(n) < 0.01).astype(np.float32), "truncated": np.zeros(n, np.float32),
        "episode": np.zeros(n, np.int64),
    })
    return buf


class AVTDWorkload:
    """A group of agents (one SACGroup) and one sampling stream per agent, as a Learner holds them."""

    def __init__(self, agents: Sequence[str], obs_dim: int, act_dim: int, hidden: Sequence[int], batch: int,
                 seeds: Sequence[int] | None = None, device: str = "cpu", compile: bool = False,
                 matmul: str = "auto") -> None:
        config = SACConfig(hidden_dims=tuple(hidden), batch_size=batch, matmul=matmul)  # type: ignore[arg-type]
        seeds = list(seeds) if seeds is not None else list(range(len(agents)))
        self.group = SACGroup([parse_agent_spec(a) for a in agents], obs_dim, act_dim, config, seeds, device,
                              compile=compile)
        self.buffer = random_buffer(obs_dim, act_dim)
        self.rngs = [np.random.default_rng([s, 1]) for s in seeds]
        self.batch, self.device = batch, device

    def sample(self) -> Batch:
        return stacked_sample(self.buffer, self.batch, self.rngs, self.device)  # As Learner.sample.

    def step(self, update_actor: bool) -> Callable[[], object]:
        return lambda: self.group.update(self.sample(), update_actor)


class SB3Workload:
    """Stable-Baselines3's SAC with the same network and batch, its buffer filled with random data."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], batch: int, seed: int = 0) -> None:
        import gymnasium as gym

        from avtd_dist.bench.common import fill_sb3_buffer, sb3_sac

        class Dummy(gym.Env):  # Only the spaces matter: `train` never steps an environment.
            observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
            action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

            def reset(self, *, seed: int | None = None, options: dict | None = None):  # noqa: ANN202
                super().reset(seed=seed)
                return np.zeros(obs_dim, np.float32), {}

            def step(self, action: np.ndarray):  # noqa: ANN202
                return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

        self.model = sb3_sac(Dummy(), seed, hidden, batch, buffer_size=BUFFER)
        self.model._setup_learn(total_timesteps=1)  # What `train` reads besides its logger (sb3_sac set that).
        fill_sb3_buffer(self.model, 2 * batch, np.random.default_rng(seed))
        self.batch = batch

    def full(self) -> None:
        """SB3's own update: critic, actor and temperature, then the Polyak step (SAC.train)."""
        self.model.train(gradient_steps=1, batch_size=self.batch)

    def critic(self) -> None:
        """SB3's critic step alone, written with its own modules exactly as SAC.train does it."""
        m = self.model
        data = m.replay_buffer.sample(self.batch, env=m._vec_normalize_env)
        ent_coef = torch.exp(m.log_ent_coef.detach())
        with torch.no_grad():
            next_actions, next_log_prob = m.actor.action_log_prob(data.next_observations)
            next_q = torch.cat(m.critic_target(data.next_observations, next_actions), dim=1)
            next_q, _ = torch.min(next_q, dim=1, keepdim=True)
            next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
            target = data.rewards + (1 - data.dones) * m.gamma * next_q
        current = m.critic(data.observations, data.actions)
        loss = typing.cast(torch.Tensor, 0.5 * sum(F.mse_loss(q, target) for q in current))  # SB3's expression.
        m.critic.optimizer.zero_grad()
        loss.backward()
        m.critic.optimizer.step()
        from stable_baselines3.common.utils import polyak_update

        polyak_update(m.critic.parameters(), m.critic_target.parameters(), m.tau)
