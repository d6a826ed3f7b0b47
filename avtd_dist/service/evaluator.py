"""Evaluation in its own process: deterministic rollouts of snapshot policies, so collection never waits.

`EvaluatorCore.record` builds the metrics.jsonl line of one evaluation point from the env
worker's part (greedy agent, selection fractions, counts) and each learner's snapshot taken at
that step, with the keys and the numbers SerialRunner.evaluate writes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from avtd_dist.config import ExperimentConfig
from avtd_dist.envs import make_env
from avtd_dist.evaluation import evaluated_agents, mc_bias, reported_return, rollout
from avtd_dist.learner import Learner
from avtd_dist.runtime import configure_torch, torch_settings
from avtd_dist.service.env_core import learner_groups
from avtd_dist.service.timeline import resolve


class EvaluatorCore:
    """Args:
        config: the experiment.
        obs_dim, act_dim: environment dimensions.
    """

    def __init__(self, config: ExperimentConfig, obs_dim: int, act_dim: int) -> None:
        config = dataclasses.replace(config, device="cpu")  # Snapshots arrive as CPU tensors.
        self.config = config
        self.groups = learner_groups(config)
        self.eval_env = make_env(config.env, config.seed + 1)
        # Model containers only: each learner's networks, loaded from its snapshot before use.
        self.models = [Learner(config, g, obs_dim, act_dim).group for g in self.groups]
        self.slots = [(j, m) for j, g in enumerate(self.groups) for m in range(len(g))]

    def record(self, point: dict[str, Any], snapshots: list[dict[str, Any]], started: float) -> dict[str, Any]:
        """One metrics.jsonl record.

        Args:
            point: EnvCore.eval_point() of the step.
            snapshots: LearnerCore.snapshot() of that step, one per learner.
            started: the time (time.time()) the service started, for wall_time_s.
        """
        cfg = self.config
        for model, snap in zip(self.models, snapshots, strict=True):
            model.actor.load_state_dict(snap["actor"])
            model.critic.load_state_dict(snap["critic"])
        greedy = point["greedy"]
        evaluated = evaluated_agents(greedy, len(self.slots), cfg.eval_all_agents)
        diag: dict[str, list[float]] = {}
        for snap in snapshots:
            for key, vals in snap["diag"].items():
                diag.setdefault(key, []).extend(vals)
        returns: dict[int, float] = {}
        biases: dict[int, float] = {}
        for a in evaluated:
            j, m = self.slots[a]
            group = self.models[j]
            def policy(obs: np.ndarray, g: Any = group, m: int = m) -> np.ndarray:
                return g.act(m, obs, True)

            ro = rollout(self.eval_env, policy, cfg.eval_episodes, cfg.seed, keep=cfg.mc_trajectories)
            returns[a] = float(np.mean(ro.returns))
            if ro.obs and sum(len(o) for o in ro.obs):
                obs, act = np.concatenate(ro.obs), np.concatenate(ro.actions)
                q = group.q_values(torch.from_numpy(obs), torch.from_numpy(act))
                biases[a] = mc_bias(q[m].cpu().numpy(), ro.rewards, cfg.sac.gamma)
        return {
            "env_steps": point["env_steps"],
            "greedy_agent": None if greedy is None else cfg.agents[greedy],
            "eval_return": reported_return(greedy, returns),
            "train_episodes": point["train_episodes"],
            "heldout_episodes": point["heldout_episodes"],
            "train_transitions": point["train_transitions"],
            "heldout_transitions": point["heldout_transitions"],
            "nan_rejections": point["nan_rejections"],
            "wall_time_s": max(0.0, point["time"] - started),
            "agents": {
                name: {
                    "valid_td": diag["valid_td"][a], "train_td": diag["train_td"][a], "q_gap": diag["q_gap"][a],
                    "mc_bias": biases.get(a), "eval_return": returns.get(a),
                    "updates": snapshots[self.slots[a][0]]["updates"],
                    "selected_frac": point["fractions"][name],
                    "resets": snapshots[self.slots[a][0]]["resets"][self.slots[a][1]],
                }
                for a, name in enumerate(cfg.agents)
            },
        }


class EvaluatorActor:
    """Ray adapter: waits for every learner's snapshot of the step, then evaluates (stateless, restartable)."""

    SNAPSHOT_TIMEOUT_S = 600.0

    def __init__(self, config: dict[str, Any], obs_dim: int, act_dim: int, learners: list[Any]) -> None:
        cfg = ExperimentConfig.from_dict(config)
        configure_torch(1, cfg.matmul_precision)
        self.core = EvaluatorCore(cfg, obs_dim, act_dim)
        self.learners = [resolve(h) for h in learners]

    def evaluate(self, point: dict[str, Any], started: float) -> dict[str, Any]:
        import time

        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        t, deadline = point["env_steps"], time.monotonic() + self.SNAPSHOT_TIMEOUT_S
        snapshots: list[dict[str, Any] | None] = [None] * len(self.learners)
        while any(s is None for s in snapshots):
            if time.monotonic() > deadline:
                missing = [j for j, s in enumerate(snapshots) if s is None]
                raise RuntimeError(f"learners {missing} gave no snapshot of step {t}")
            for j, learner in enumerate(self.learners):
                if snapshots[j] is None:
                    try:  # A restarted learner reaches t again from its checkpoint and snapshots it anew.
                        snapshots[j] = ray.get(learner.eval_snapshot.remote(t, 5.0), timeout=60)
                    except (RayActorError, GetTimeoutError):
                        time.sleep(0.5)
        return self.core.record(point, snapshots, started)  # type: ignore[arg-type]

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        import os

        return os.getpid()
