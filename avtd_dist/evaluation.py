"""Evaluation of deterministic policies, the Monte-Carlo bias of their critics, and the metrics record.

`metrics_record` is the one place a metrics.jsonl line is built (the serial runner, `serve` and the
Ray service's evaluator call it); docs/metrics.md documents its keys.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

if TYPE_CHECKING:
    from avtd_dist.agent import SACGroup
    from avtd_dist.config import ExperimentConfig

TRAINING_KEYS = ("critic_loss", "actor_loss", "alpha", "entropy")  # Learner.training_stats
EVAL_SEED_OFFSET = 10_000_000  # Evaluation episodes never share seeds with training episodes.


@dataclasses.dataclass
class Rollouts:
    returns: list[float]
    obs: list[np.ndarray]  # Per episode, [T, obs_dim].
    actions: list[np.ndarray]
    rewards: list[np.ndarray]


def rollout(env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
            keep: int = 0) -> Rollouts:
    """Runs `episodes` episodes of `policy`; keeps the trajectories of the first `keep`."""
    out = Rollouts([], [], [], [])
    obs_shape, act_shape = env.observation_space.shape or (), env.action_space.shape or ()
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_OFFSET + seed * 1_000 + i)
        # A non-finite first observation: the episode has no valid step (return 0, nothing kept).
        total, done = 0.0, not np.all(np.isfinite(obs))
        o, a, r = [], [], []
        while not done:
            action = np.asarray(policy(obs), np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            if not (np.all(np.isfinite(next_obs)) and np.isfinite(float(reward))):
                break  # A non-finite step ends the episode and adds nothing to its return.
            if i < keep:
                o.append(obs)
                a.append(action)
                r.append(reward)
            total += float(reward)
            obs, done = next_obs, terminated or truncated
        out.returns.append(total)
        if i < keep:  # Shaped even when empty (an episode whose first step was non-finite).
            out.obs.append(np.asarray(o, np.float32).reshape(len(o), *obs_shape))
            out.actions.append(np.asarray(a, np.float32).reshape(len(a), *act_shape))
            out.rewards.append(np.asarray(r, np.float32))
    return out


def evaluated_agents(greedy: int | None, agents: int, all_agents: bool,
                     retired: Collection[int] = ()) -> list[int]:
    """The agents an evaluation rolls out: the selected one (or every active one), and every active
    one while none is selected (before the first scores, and always for the uniform ensemble)."""
    if greedy is None or all_agents:
        return [a for a in range(agents) if a not in retired]
    return [greedy]


def reported_return(greedy: int | None, returns: dict[int, float]) -> float:
    """The return an evaluation reports: the selected agent's; with none selected, the mean over all
    agents, the expected return of acting with a uniformly chosen agent (the uniform ensemble's rule)."""
    if greedy is not None:
        return returns[greedy]
    return float(np.mean([returns[a] for a in sorted(returns)]))


def discounted_reward_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Q̂_t = Σ_{k ≥ t} γ^{k−t} r_k within one trajectory."""
    out = np.zeros(len(rewards), np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


def mc_bias(q: np.ndarray, rewards: list[np.ndarray], gamma: float) -> float:
    """E_π[Q(s, a) − Q̂(s, a)] over every step of the trajectories (paper, Section 3.2).

    Args:
        q: the critic's values at the trajectories' (s, a), concatenated in order.
        rewards: each trajectory's rewards.
    """
    q_hat = np.concatenate([discounted_reward_to_go(r, gamma) for r in rewards])
    if len(q_hat) != len(q):
        raise ValueError(f"{len(q)} Q values for {len(q_hat)} steps")
    return float(np.mean(q - q_hat))


@dataclasses.dataclass(frozen=True)
class EvalPoint:
    """The data side of an evaluation at env step `env_steps`: what the acting process knows then."""

    env_steps: int
    greedy: int | None  # The selected agent (None: none yet, or the uniform ensemble).
    fractions: Mapping[str, float]  # Each agent's share of the env steps it acted on.
    train_episodes: int
    heldout_episodes: int
    train_transitions: int
    heldout_transitions: int
    nan_rejections: int
    wall_time_s: float


def evaluate_agents(env: gym.Env, slots: Sequence[tuple[SACGroup, int]], evaluated: Sequence[int], episodes: int,
                    seed: int, keep: int, gamma: float) -> tuple[dict[int, float], dict[int, float]]:
    """Deterministic rollouts of each agent in `evaluated` (slots[a]: its group and member): the mean
    return of each, and the Monte-Carlo bias of its critic on the first `keep` trajectories."""
    import torch

    returns: dict[int, float] = {}
    biases: dict[int, float] = {}
    for a in evaluated:
        group, m = slots[a]

        def policy(obs: np.ndarray, group: SACGroup = group, m: int = m) -> np.ndarray:
            return group.act(m, obs, True)

        ro = rollout(env, policy, episodes, seed, keep=keep)
        returns[a] = float(np.mean(ro.returns))
        if ro.obs and sum(len(o) for o in ro.obs):
            obs = torch.from_numpy(np.concatenate(ro.obs)).to(group.device)
            act = torch.from_numpy(np.concatenate(ro.actions)).to(group.device)
            biases[a] = mc_bias(group.q_values(obs, act)[m].cpu().numpy(), ro.rewards, gamma)
    return returns, biases


def metrics_record(agents: Sequence[str], point: EvalPoint, diagnostics: Mapping[str, Sequence[Any]],
                   returns: Mapping[int, float], biases: Mapping[int, float], updates: Sequence[int],
                   resets: Sequence[int], retired: Mapping[int, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """One metrics.jsonl record.

    Args:
        agents: the agents' names (config.agents), in order.
        point: the data side of the evaluation.
        diagnostics: per agent, in order, `valid_td`, `train_td` and `q_gap`, and where present the
            block means `valid_td_blocks` and the training figures `critic_loss`, `actor_loss`, `alpha`,
            `entropy` (Learner.diagnostics); a retired agent's entries are not read.
        returns, biases: evaluate_agents' results (agents not evaluated have none: null).
        updates, resets: per agent, critic updates run and resets done.
        retired: agent → its pruning decision (pruning.Decision.record); its diagnostics are null.
    """
    retired = retired or {}

    def measured(a: int) -> dict[str, Any]:
        if a in retired:
            return {"valid_td": None, "train_td": None, "q_gap": None}
        out: dict[str, Any] = {
            "valid_td": float(diagnostics["valid_td"][a]), "train_td": float(diagnostics["train_td"][a]),
            "q_gap": float(diagnostics["q_gap"][a]),
            **{k: float(diagnostics[k][a]) for k in TRAINING_KEYS if k in diagnostics}}
        if "valid_td_blocks" in diagnostics:
            out["valid_td_blocks"] = [float(x) for x in diagnostics["valid_td_blocks"][a]]
        return out

    return {
        "env_steps": point.env_steps,
        "greedy_agent": None if point.greedy is None else agents[point.greedy],
        "eval_return": reported_return(point.greedy, dict(returns)),
        "train_episodes": point.train_episodes,
        "heldout_episodes": point.heldout_episodes,
        "train_transitions": point.train_transitions,
        "heldout_transitions": point.heldout_transitions,
        "nan_rejections": point.nan_rejections,
        "wall_time_s": point.wall_time_s,
        "agents": {
            name: {
                **measured(a), "mc_bias": biases.get(a), "eval_return": returns.get(a),
                "updates": int(updates[a]), "selected_frac": point.fractions[name], "resets": int(resets[a]),
                "active": a not in retired, "retired": dict(retired[a]) if a in retired else None,
            }
            for a, name in enumerate(agents)
        },
    }


def record_videos(make: Callable[[], gym.Env], group: SACGroup, m: int, episodes: int, seed: int, folder: Path,
                  prefix: str) -> list[Path]:
    """MP4s of `episodes` deterministic episodes of agent m (the evaluation's first seeds) into `folder`.

    make: builds the environment with render_mode="rgb_array" (envs.make_env). Gymnasium's RecordVideo
    writes the files (it needs moviepy: the [video] extra).
    """
    from gymnasium.wrappers import RecordVideo

    folder.mkdir(parents=True, exist_ok=True)
    before = set(folder.glob(f"{prefix}*.mp4"))
    env = RecordVideo(make(), str(folder), episode_trigger=lambda _: True, name_prefix=prefix,
                      disable_logger=True)
    try:
        rollout(env, lambda obs: group.act(m, obs, True), episodes, seed)
    finally:
        env.close()
    return sorted(set(folder.glob(f"{prefix}*.mp4")) - before)


def evaluation_videos(config: ExperimentConfig, slots: Sequence[tuple[SACGroup, int]], greedy: int | None,
                      env_steps: int) -> list[Path]:
    """An evaluation's videos, when `config.eval_video` asks for them: the selected agent's (the first
    agent's while none is selected) into RUN_DIR/videos/step<env_steps>/<agent>-episode-<i>.mp4."""
    if not config.eval_video or not config.run_dir:
        return []
    from avtd_dist.envs import make_env

    a = 0 if greedy is None else greedy
    group, m = slots[a]  # While none is selected: the first agent (retired or not, it has its weights).
    return record_videos(lambda: make_env(config.env, config.seed + 1, config.env_options, "rgb_array"), group, m,
                         config.eval_video, config.seed, Path(config.run_dir) / "videos" / f"step{env_steps}",
                         config.agents[a])
