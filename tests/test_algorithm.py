"""Algorithm 1's per-step logic (algorithm.py), without any runner: the schedule and the learners' step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avtd_dist.algorithm import AlgorithmStep, Counts, Schedule
from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig, learner_groups
from avtd_dist.learner import Learner
from avtd_dist.replay import ReplayBuffer


def config(**kw: object) -> ExperimentConfig:
    base = dict(env="Pendulum-v1", agents=("ln", "reset300"), utd=3, steps=1_000, warmup=100, eval_every=250,
                checkpoint_every=400, progress=False, seed=1, sac=SACConfig(hidden_dims=(16, 16), batch_size=8),
                avtd=AVTDConfig(validate_every=50))
    base.update(kw)
    return ExperimentConfig(**base)  # type: ignore[arg-type]


def test_updates_due_follow_the_utd_rule():
    s = Schedule(config())
    assert [s.updates_due(n) for n in (0, 100, 101, 150)] == [0, 0, 3, 150]


@pytest.mark.parametrize("selection,train,heldout,due", [
    ("valid_td", 500, 0, False),  # No held-out transition yet: choices stay uniform.
    ("valid_td", 50, 1, True),  # Validation TD needs no warm-up, only held-out data.
    ("train_td", 100, 10, False),  # The training metrics wait for the warm-up.
    ("train_td", 101, 0, True),
    ("q_gap", 101, 0, True),
    ("random", 500, 50, False),
    ("fixed:ln", 500, 50, False),
])
def test_scores_are_due_every_validate_every_steps_when_the_metric_has_a_value(selection, train, heldout, due):
    s = Schedule(config(avtd=AVTDConfig(validate_every=50, selection=selection)))
    assert s.scores_due(100, train, heldout) is due
    assert s.scores_due(101, train, heldout) is False
    assert s.scores_measurable(train, heldout) is due


def test_evaluations_and_checkpoints():
    s = Schedule(config())
    assert [t for t in range(1, 1001) if s.eval_due(t)] == [250, 500, 750, 1000]
    assert Schedule(config(steps=990)).eval_due(990)  # The last step is always evaluated.
    assert not s.checkpoint_due(399, 400) and s.checkpoint_due(400, 400) and s.checkpoint_due(450, 400)
    assert s.next_checkpoint(450) == 800 and s.next_checkpoint(400) == 800
    assert not s.checkpoint_due(10_000, None) and Schedule(config(checkpoint_every=0)).next_checkpoint(5) is None


def filled(cfg: ExperimentConfig, n: int) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(3, 1, cfg.steps)
    for i in range(n):
        buf.add(rng.normal(size=3), rng.uniform(-1, 1, 1), float(rng.normal()), rng.normal(size=3), False, False,
                i // 200)
    return buf


def test_the_learners_step_runs_the_updates_resets_scores_and_evaluation_flag():
    cfg = config()
    learners = [Learner(cfg, g, 3, 1) for g in learner_groups(cfg)]
    step = AlgorithmStep(cfg, learners)
    train, heldout = filled(cfg, 120), filled(cfg, 30)
    out = step(Counts(120 + 30, 120, 30), train, heldout)  # Step 150: 60 updates due, scores due.
    assert [lr.updates for lr in learners] == [60] * len(learners)
    assert out.scores is not None and out.scores.shape == (2,) and np.all(np.isfinite(out.scores))
    assert not out.evaluate and out.reset == []
    assert step.update(train, 120) == 0  # Nothing more is due at the same count.
    out = step(Counts(250, 121, 30), train, heldout)
    assert [lr.updates for lr in learners] == [63] * len(learners) and out.evaluate
    assert step.finish(Counts(251, 121, 30), train, heldout).scores is None  # Not a multiple of 50.
    out = step.finish(Counts(300, 121, 30), train, heldout)  # reset300: the second agent re-initialized.
    assert out.reset == ["reset300"] and out.scores is not None
    resets = [r for lr in learners for r in lr.group.resets]
    assert resets == [0, 1]


def test_a_subset_of_the_agents_scores_its_own():
    cfg = config(agents=("ln", "wd0.01", "droq0.01"), service=dataclasses.replace(config().service,
                                                                                  agents_per_learner=1))
    learners = [Learner(cfg, g, 3, 1) for g in learner_groups(cfg)]
    out = AlgorithmStep(cfg, learners[1:2]).finish(Counts(50, 10, 10), filled(cfg, 10), filled(cfg, 10))
    assert out.scores is not None and out.scores.shape == (1,)
