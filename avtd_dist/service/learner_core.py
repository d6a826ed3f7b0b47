"""A learner's work in the service: replay the step timeline on a local replica, under the rate limiter.

At env step s a LearnerCore does Algorithm 1's step (algorithm.AlgorithmStep) for its agents: show
the step's transition to its replica, run updates up to UTD × (inserted − warm-up) one at a time,
then `finish` the step (resets, its selection scores when due, a snapshot for the evaluation when
due). It gets there at its own pace (the env worker waits for it only as far as the rate limiter
says), so with tolerance 0 it computes exactly what the serial runner computes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avtd_dist import checkpoint, rundir
from avtd_dist.algorithm import AlgorithmStep, Counts
from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import Learner, restore_learner
from avtd_dist.pruning import prune_steps
from avtd_dist.service.blocks import BlockBuffer
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.timeline import TRAIN


def _clone(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in sd.items()}


class LearnerCore:
    """Learner `index` of the service, hosting agents `indices`.

    Args:
        config: the experiment.
        index: the learner's number (its checkpoint file).
        indices: which of config.agents it hosts.
        obs_dim, act_dim: environment dimensions.
        block_size: the replay's block size.
        checkpoint_dir: where learner-<index>.pt lives (None: no checkpoints).
    """

    def __init__(self, config: ExperimentConfig, index: int, indices: Sequence[int], obs_dim: int, act_dim: int,
                 block_size: int, checkpoint_dir: Path | None) -> None:
        self.config, self.index = config, index
        self.hosted = list(indices)  # The agents this learner was made for (pruning may retire some).
        self.dims = (obs_dim, act_dim)
        self.checkpoint_dir = checkpoint_dir
        self._set_learner(Learner(config, indices, obs_dim, act_dim))
        self.retired: list[int] = []  # Hosted agents pruning retired.
        # Pruning's points: the validation TD per held-out block of each is kept for the selector.
        avtd = config.avtd
        self.prune_points = set(prune_steps(avtd.prune_at, config.steps, avtd.validate_every)) \
            if avtd.prune != "none" else set()
        self.prune_data: dict[int, dict[str, Any]] = {}
        self.limiter = RateLimiter.from_config(config)
        self.train = BlockBuffer(obs_dim, act_dim, block_size)
        self.heldout = BlockBuffer(obs_dim, act_dim, block_size)
        self.steps_done = 0  # Env steps processed.
        self.pend_split = np.zeros(0, np.int8)
        self.pend_inserted = np.zeros(0, bool)
        self.pos = 0  # Into the pending arrays.
        self.exposed = False  # Whether the step at `pos` has shown its transition to the replica.
        self.report: dict[str, Any] | None = None  # The latest selection scores, tagged with their step.
        self.snapshots: dict[int, dict[str, Any]] = {}  # Evaluation snapshots not yet released.
        self.update_time = 0.0  # Seconds spent in update math.
        self.every = config.service.learner_checkpoint_every
        self.next_checkpoint = self.every
        self.path = None if checkpoint_dir is None else rundir.learner_checkpoint(checkpoint_dir, index)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # A node that has not seen the run directory.
        self.restored = self.load_checkpoint()

    def _set_learner(self, learner: Learner) -> None:
        self.learner = learner
        self.algorithm = AlgorithmStep(self.config, [learner])  # Algorithm 1's step, for the agents hosted here.
        self.names = learner.names

    @property
    def done(self) -> bool:
        """Every agent hosted here is retired: nothing more to train."""
        return len(self.retired) == len(self.hosted)

    @property
    def updates(self) -> int:
        return self.learner.updates

    @property
    def pending(self) -> int:
        return len(self.pend_split) - self.pos

    def cursors(self) -> tuple[int, tuple[int, int], tuple[int, int]]:
        """What to ask the replay for: (next step, (train blocks, available), (heldout blocks, available))."""
        return (self.steps_done + self.pending, (len(self.train.blocks), self.train.available),
                (len(self.heldout.blocks), self.heldout.available))

    def receive(self, data: dict[str, Any], train_blocks: list[Any], heldout_blocks: list[Any]) -> None:
        """Applies a ReplayStore.since answer (with its blocks resolved to arrays)."""
        self.train.extend(train_blocks, data["train"][1])
        self.heldout.extend(heldout_blocks, data["heldout"][1])
        if len(data["split"]):
            self.pend_split = np.concatenate([self.pend_split[self.pos :], data["split"]])
            self.pend_inserted = np.concatenate([self.pend_inserted[self.pos :], data["inserted"]])
            self.pos = 0

    # ----------------------------------------------------------------- the work, one unit at a time
    def _update(self) -> None:
        t = time.perf_counter()
        self.learner.update(self.train, 1)
        self.update_time += time.perf_counter() - t

    def step_once(self) -> bool:
        """One unit of work (one update, or the bookkeeping that ends a step); False when idle."""
        if self.done:
            return False
        if self.pending == 0:
            # Nothing new: a learner may run ahead of the ratio by the tolerance (Reverb's slack).
            if self.train.available >= self.train.inserted > 0 and \
                    self.updates < self.limiter.learner_limit(self.train.inserted):
                self._update()
                return True
            return False
        split, inserted = int(self.pend_split[self.pos]), bool(self.pend_inserted[self.pos])
        is_train = split == TRAIN
        if not self.exposed:
            if inserted:
                buffer = self.train if is_train else self.heldout
                buffer.inserted += 1
                assert buffer.inserted <= buffer.available, "timeline ahead of the replica"
            self.exposed = True
        if is_train and inserted and self.updates < self.limiter.target(self.train.inserted):
            self._update()
            return True
        self._finish_step(self.steps_done + 1)
        return True

    def _finish_step(self, s: int) -> None:
        outcome = self.algorithm.finish(Counts(s, self.train.inserted, self.heldout.inserted), self.train,
                                        self.heldout)
        if outcome.scores is not None:
            self.report = {"env_steps": s, "scores": [float(x) for x in outcome.scores], "updates": self.updates,
                           "indices": list(self.learner.indices)}
        if outcome.evaluate:
            self.snapshots[s] = self.snapshot(s)
        if s in self.prune_points:
            self.prune_data[s] = self.prune_blocks(s)
        self.steps_done, self.pos, self.exposed = s, self.pos + 1, False
        if self.path is not None and self.every and self.updates >= self.next_checkpoint:
            self.save_checkpoint()
            self.next_checkpoint = (self.updates // self.every + 1) * self.every

    def snapshot(self, s: int) -> dict[str, Any]:
        """What the evaluation of step s needs from this learner, taken at s (evaluation.metrics_record)."""
        diag = self.learner.diagnostics(self.train, self.heldout)  # type: ignore[arg-type]
        group = self.learner.group
        return {"env_steps": s, "diag": {k: v.tolist() for k, v in diag.items()}, "indices": list(self.learner.indices),
                "updates": self.updates, "resets": list(group.resets),
                "actor": _clone(group.actor.state_dict()), "critic": _clone(group.critic.state_dict())}

    # ----------------------------------------------------------------- pruning
    def prune_blocks(self, s: int) -> dict[str, Any]:
        """What the pruning rule needs from this learner at step s: its agents' validation TD per
        held-out block, and whether updates have run yet."""
        ready = self.algorithm.schedule.updates_due(self.train.inserted) > 0
        blocks = self.learner.valid_td_blocks(self.heldout)  # type: ignore[arg-type]
        return {"env_steps": s, "indices": list(self.learner.indices), "updates": self.updates,
                "resets": list(self.learner.group.resets), "ready": ready,
                "blocks": [list(map(float, b)) for b in blocks]}

    def retire(self, agents: Sequence[int]) -> list[int]:
        """Retires those of `agents` hosted here: each one's state goes to its retired-<agent>.pt, and
        the others go on as a group without it. The agents retired here so far."""
        gone = [i for i in agents if i in self.learner.indices and i not in self.retired]
        if not gone:
            return list(self.retired)
        keep = [i for i in self.learner.indices if i not in gone]
        if self.checkpoint_dir is not None:
            for i in gone:
                path = rundir.retired_checkpoint(self.checkpoint_dir, i)
                if path.exists():  # Retired before a restart from an older checkpoint: that state stays.
                    continue
                frozen = self.learner if len(self.learner.indices) == 1 else self.learner.subset([i])
                checkpoint.save({"names": frozen.names, "learner": frozen.state_dict(), "env_steps": self.steps_done},
                                path)
        self.retired = sorted([*self.retired, *gone])
        if keep:
            self._set_learner(self.learner.subset(keep))
        if self.path is not None:
            self.save_checkpoint()
        return list(self.retired)

    def sync_info(self, weights: bool) -> dict[str, Any]:
        """Progress for the env worker's rate limiter, with the actor weights if asked."""
        info: dict[str, Any] = {"steps_done": self.steps_done, "updates": self.updates}
        if weights:
            info["weights"] = self.learner.group.actor_state()
            info["indices"] = list(self.learner.indices)  # The agents of those weights (pruning may drop some).
        return info

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        train, heldout = self.train.inserted, self.heldout.inserted
        if self.exposed and self.pend_inserted[self.pos]:
            # Stopped inside a step: the restored learner shows its transition again when it redoes the
            # step (the updates done so far in it stay done; their generator states are in the checkpoint).
            if self.pend_split[self.pos] == TRAIN:
                train -= 1
            else:
                heldout -= 1
        return {"learner": self.learner.state_dict(), "steps_done": self.steps_done,
                "train_visible": train, "heldout_visible": heldout,
                "snapshots": self.snapshots, "next_checkpoint": self.next_checkpoint, "names": self.names,
                "retired": list(self.retired), "prune_data": self.prune_data, "report": self.report}

    def save_checkpoint(self) -> None:
        assert self.path is not None
        checkpoint.save(self.state_dict(), self.path)

    def load_checkpoint(self) -> bool:
        """Restores the last checkpoint; the replica is then refilled from the replay up to it."""
        if self.path is None or not self.path.exists():
            return False
        retired = list(checkpoint.load(self.path).get("retired", []))
        keep = [i for i in self.hosted if i not in retired]
        if retired and keep:  # A group pruning left smaller: rebuilt as it was, then loaded.
            self._set_learner(Learner(self.config, keep, *self.dims))
        self.retired = retired
        state = restore_learner(self.learner, self.path)
        self.prune_data = state.get("prune_data", {})
        # The scores of the last validation before the checkpoint: a learner checkpointed right at a
        # stop measures again only at the next validation step, and lockstep waits for its scores first.
        self.report = state.get("report")
        self.steps_done = state["steps_done"]
        self.train.inserted, self.heldout.inserted = state["train_visible"], state["heldout_visible"]
        self.snapshots = state["snapshots"]
        self.next_checkpoint = state["next_checkpoint"]
        return True
