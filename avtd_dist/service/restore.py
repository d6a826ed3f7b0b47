"""A Ray run's persisted state, read without Ray: every learner's checkpoint and the replay's segments
(for `avtd-dist eval` of a Ray run, which evaluates in one process)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import Learner, restore_learner
from avtd_dist.replay import FIELDS
from avtd_dist.service.blocks import default_block_size
from avtd_dist.service.replay_store import ReplayStore


@dataclasses.dataclass
class ServiceRun:
    env_steps: int  # The earliest step any learner checkpointed at.
    train: Any  # The replay's D and D_heldout as persisted (ReplayBuffer-like).
    heldout: Any
    episodes: dict[str, int]
    nan_rejections: int
    counts: np.ndarray  # Times each agent acted.


def read_run(run_dir: Path, config: ExperimentConfig, learners: Sequence[Learner], obs_dim: int,
             act_dim: int) -> ServiceRun | None:
    """Loads each learner's checkpoint into `learners` (in learner order) and reads the replay; None
    if a learner checkpoint or the replay is missing."""
    ckpt = Path(run_dir) / rundir.CHECKPOINTS
    paths = [rundir.learner_checkpoint(ckpt, j) for j in range(len(learners))]
    if not all(p.exists() for p in paths) or not (ckpt / rundir.REPLAY_DIR).is_dir():
        return None
    steps = [int(restore_learner(lr, path)["steps_done"]) for lr, path in zip(learners, paths)]
    store = ReplayStore(obs_dim, act_dim, config.steps, ckpt / rundir.REPLAY_DIR, default_block_size(obs_dim, act_dim))
    worker = store.worker_state()
    counts = np.zeros(len(config.agents), np.int64)
    counts[: len(worker["counts"])] = worker["counts"]
    return ServiceRun(min(steps), store.train, store.heldout, dict(worker["episodes"]), int(worker["nan_rejections"]),
                      counts)


def replay_state(run_dir: Path, config: ExperimentConfig, obs_dim: int, act_dim: int) -> dict[str, Any] | None:
    """A Ray run's persisted replay as the serial checkpoint holds its buffers (`ReplayBuffer.state_dict`
    of each split, and `env_steps`), for the analysis' export; None if the run has no replay."""
    directory = Path(run_dir) / rundir.CHECKPOINTS / rundir.REPLAY_DIR
    if not directory.is_dir():
        return None
    store = ReplayStore(obs_dim, act_dim, config.steps, directory, default_block_size(obs_dim, act_dim))
    out: dict[str, Any] = {"env_steps": store.n}
    for name, buffer in (("train", store.train), ("heldout", store.heldout)):
        rows = np.arange(buffer.available)
        out[name] = {**{f: buffer.field(f, rows) for f in FIELDS}, "inserted": buffer.available,
                     "capacity": config.steps}
    return out
