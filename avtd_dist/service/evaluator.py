"""Evaluation in its own process: deterministic rollouts of snapshot policies, so collection never waits.

`EvaluatorCore.record` builds the metrics.jsonl line of one evaluation point (evaluation.metrics_record,
as the serial runner does) from the env worker's part (greedy agent, selection fractions, counts) and
each learner's snapshot taken at that step.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from avtd_dist.config import ExperimentConfig
from avtd_dist.envs import make_env
from avtd_dist.evaluation import EvalPoint, evaluate_agents, evaluated_agents, evaluation_videos, metrics_record
from avtd_dist.learner import Learner, learner_groups
from avtd_dist.runtime import configure_torch, headless_rendering, torch_settings
from avtd_dist.service.peers import Peer, PeerDown, RayPeer

SNAPSHOT_TIMEOUT_S = 600.0


class EvaluatorCore:
    """Args:
        config: the experiment.
        obs_dim, act_dim: environment dimensions.
    """

    def __init__(self, config: ExperimentConfig, obs_dim: int, act_dim: int) -> None:
        config = dataclasses.replace(config, device="cpu")  # Snapshots arrive as CPU tensors.
        self.config = config
        self.groups = learner_groups(config)
        self.eval_env = make_env(config.env, config.seed + 1, config.env_options)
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
        diag: dict[str, list[float]] = {}
        for snap in snapshots:
            for key, vals in snap["diag"].items():
                diag.setdefault(key, []).extend(vals)
        slots = [(self.models[j], m) for j, m in self.slots]
        evaluated = evaluated_agents(greedy, len(slots), cfg.eval_all_agents)
        returns, biases = evaluate_agents(self.eval_env, slots, evaluated, cfg.eval_episodes, cfg.seed,
                                          cfg.mc_trajectories, cfg.sac.gamma)
        evaluation_videos(cfg, slots, greedy, point["env_steps"])
        data = EvalPoint(point["env_steps"], greedy, point["fractions"], point["train_episodes"],
                         point["heldout_episodes"], point["train_transitions"], point["heldout_transitions"],
                         point["nan_rejections"], max(0.0, point["time"] - started))
        return metrics_record(cfg.agents, data, diag, returns, biases,
                              [snapshots[j]["updates"] for j, _ in self.slots],
                              [snapshots[j]["resets"][m] for j, m in self.slots])


def gather_snapshots(learners: Sequence[Peer], env_steps: int, timeout_s: float = SNAPSHOT_TIMEOUT_S,
                     sleep: Callable[[float], None] = time.sleep) -> list[dict[str, Any]]:
    """Every learner's snapshot of step `env_steps`, asking again those that are down (a restarted
    learner reaches the step again from its checkpoint and snapshots it anew)."""
    deadline = time.monotonic() + timeout_s
    snapshots: list[dict[str, Any] | None] = [None] * len(learners)
    while any(s is None for s in snapshots):
        if time.monotonic() > deadline:
            missing = [j for j, s in enumerate(snapshots) if s is None]
            raise RuntimeError(f"learners {missing} gave no snapshot of step {env_steps}")
        for j, learner in enumerate(learners):
            if snapshots[j] is None:
                try:
                    snapshots[j] = learner.call("eval_snapshot", env_steps, 5.0).result(60)
                except PeerDown:
                    sleep(0.5)
    return snapshots  # type: ignore[return-value]


class EvaluatorActor:
    """Ray actor over EvaluatorCore: gathers every learner's snapshot of the step, then evaluates
    (stateless, restartable)."""

    def __init__(self, config: dict[str, Any], obs_dim: int, act_dim: int, learners: list[Any]) -> None:
        cfg = ExperimentConfig.from_dict(config)
        headless_rendering()
        configure_torch(1, cfg.matmul_precision)
        self.core = EvaluatorCore(cfg, obs_dim, act_dim)
        self.learners = [RayPeer(h) for h in learners]

    def evaluate(self, point: dict[str, Any], started: float) -> dict[str, Any]:
        return self.core.record(point, gather_snapshots(self.learners, point["env_steps"]), started)

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
