"""Evaluation in its own process: deterministic rollouts of snapshot policies, so collection never waits.

`EvaluatorCore.record` builds the metrics.jsonl line of one evaluation point (evaluation.metrics_record,
as the serial runner does) from the env worker's part (greedy agent, selection fractions, counts) and
each learner's snapshot taken at that step.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Collection, Sequence
from typing import TYPE_CHECKING, Any

from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.envs import make_env
from avtd_dist.evaluation import EvalPoint, evaluate_agents, evaluated_agents, evaluation_videos, metrics_record
from avtd_dist.learner import Learner
from avtd_dist.runtime import configure_torch, headless_rendering, torch_settings
from avtd_dist.service.peers import Peer, PeerDown, RayPeer

if TYPE_CHECKING:
    from avtd_dist.agent import SACGroup

SNAPSHOT_TIMEOUT_S = 600.0


class EvaluatorCore:
    """Args:
        config: the experiment.
        obs_dim, act_dim: environment dimensions.
    """

    def __init__(self, config: ExperimentConfig, obs_dim: int, act_dim: int) -> None:
        config = dataclasses.replace(config, device="cpu")  # Snapshots arrive as CPU tensors.
        self.config = config
        self.dims = (obs_dim, act_dim)
        self.groups = learner_groups(config)
        self.eval_env = make_env(config.env, config.seed + 1, config.env_options)
        # Model containers only, per set of agents a learner hosts (pruning makes a group smaller):
        # each learner's networks, loaded from its snapshot before use.
        self.models: dict[tuple[int, ...], SACGroup] = {}

    def model(self, indices: Sequence[int]) -> SACGroup:
        key = tuple(indices)
        if key not in self.models:
            self.models[key] = Learner(self.config, list(key), *self.dims).group
        return self.models[key]

    def ended(self, retired: Collection[int]) -> list[bool]:
        """Per learner: whether pruning retired all its agents (it has no snapshot to give)."""
        return [all(i in retired for i in g) for g in self.groups]

    def record(self, point: dict[str, Any], snapshots: Sequence[dict[str, Any] | None],
               started: float) -> dict[str, Any]:
        """One metrics.jsonl record.

        Args:
            point: EnvCore.eval_point() of the step (with the agents retired by then).
            snapshots: LearnerCore.snapshot() of that step, one per learner (None for a learner whose
                agents are all retired).
            started: the time (time.time()) the service started, for wall_time_s.
        """
        cfg = self.config
        k = len(cfg.agents)
        retired = {int(a): e for a, e in point.get("retired", {}).items()}
        slots: list[Any] = [None] * k
        updates, resets = [0] * k, [0] * k
        diag: dict[str, list[Any]] = {}
        for j, snap in enumerate(snapshots):
            if snap is None:
                continue
            indices = snap.get("indices", self.groups[j])
            model = self.model(indices)
            model.actor.load_state_dict(snap["actor"])
            model.critic.load_state_dict(snap["critic"])
            for m, i in enumerate(indices):
                slots[i], updates[i], resets[i] = (model, m), snap["updates"], snap["resets"][m]
            for key, vals in snap["diag"].items():
                column = diag.setdefault(key, [None] * k)
                for i, v in zip(indices, vals):
                    column[i] = v
        for a, entry in retired.items():
            updates[a], resets[a] = int(entry["updates"]), int(entry["resets"])
        greedy = point["greedy"]
        evaluated = evaluated_agents(greedy, k, cfg.eval_all_agents, retired)
        returns, biases = evaluate_agents(self.eval_env, slots, evaluated, cfg.eval_episodes, cfg.seed,
                                          cfg.mc_trajectories, cfg.sac.gamma)
        if slots[0 if greedy is None else greedy] is not None:
            evaluation_videos(cfg, slots, greedy, point["env_steps"])
        data = EvalPoint(point["env_steps"], greedy, point["fractions"], point["train_episodes"],
                         point["heldout_episodes"], point["train_transitions"], point["heldout_transitions"],
                         point["nan_rejections"], max(0.0, point["time"] - started))
        return metrics_record(cfg.agents, data, diag, returns, biases, updates, resets, retired)


def gather_snapshots(learners: Sequence[Peer], env_steps: int, timeout_s: float = SNAPSHOT_TIMEOUT_S,
                     sleep: Callable[[float], None] = time.sleep,
                     skip: Sequence[bool] | None = None) -> list[dict[str, Any] | None]:
    """Every learner's snapshot of step `env_steps` (None for those `skip` names: pruning ended them),
    asking again those that are down (a restarted learner reaches the step again from its checkpoint
    and snapshots it anew)."""
    deadline = time.monotonic() + timeout_s
    snapshots: list[dict[str, Any] | None] = [None] * len(learners)
    wanted = [not (skip and skip[j]) for j in range(len(learners))]
    while any(s is None and w for s, w in zip(snapshots, wanted)):
        if time.monotonic() > deadline:
            missing = [j for j, s in enumerate(snapshots) if s is None and wanted[j]]
            raise RuntimeError(f"learners {missing} gave no snapshot of step {env_steps}")
        for j, learner in enumerate(learners):
            if snapshots[j] is None and wanted[j]:
                try:
                    snapshots[j] = learner.call("eval_snapshot", env_steps, 5.0).result(60)
                except PeerDown:
                    sleep(0.5)
    return snapshots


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
        skip = self.core.ended([int(a) for a in point.get("retired", {})])
        return self.core.record(point, gather_snapshots(self.learners, point["env_steps"], skip=skip), started)

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
