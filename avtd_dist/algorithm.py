"""Algorithm 1's per-step logic, written once: what is due after env step s, and the learners' part of it.

Every backend calls this: the serial runner after each env step it takes, `serve` after each
transition a client sends, and each Ray learner after each step of the timeline it replays (for the
agents it hosts). After env step s, with `train`/`heldout` transitions inserted so far:

1. updates: every agent has run UTD × (train − warm-up) critic updates (`learner.allowed_updates`);
2. resets: every agent's regularizer rules run for step s (reset, shrink-and-perturb);
3. scores: every `validate_every` steps the selection scores are recomputed (for `valid_td` once a
   held-out transition exists; for the other metrics once the warm-up is over; never for `random`
   and `fixed:`);
4. evaluation: every `eval_every` steps and at the last step, one metrics record
   (`evaluation.metrics_record`);
5. checkpoint: every `checkpoint_every` steps, at the first point after it where the backend can
   write one (the serial runner: an episode boundary; `serve`: learners caught up).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import Learner, allowed_updates
from avtd_dist.replay import Sampled


@dataclasses.dataclass(frozen=True)
class Counts:
    """What the data was after env step `env_steps`: transitions inserted and episodes ended, per split."""

    env_steps: int
    train_transitions: int
    heldout_transitions: int
    train_episodes: int = 0
    heldout_episodes: int = 0


class Schedule:
    """The timetable of Algorithm 1: pure functions of the step and the counts."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config

    def updates_due(self, train_transitions: int) -> int:
        """The critic updates every agent has run once `train_transitions` are in D."""
        return allowed_updates(train_transitions, self.config.warmup, self.config.utd)

    def scores_measurable(self, train_transitions: int, heldout_transitions: int) -> bool:
        """Whether the selection metric has a value (and selection uses scores at all)."""
        metric = self.config.avtd.selection
        if metric == "random" or metric.startswith("fixed:"):
            return False
        if metric == "valid_td":
            return heldout_transitions > 0  # Before the first held-out episode: uniform choices.
        return train_transitions > self.config.warmup

    def scores_due(self, s: int, train_transitions: int, heldout_transitions: int) -> bool:
        """Whether the selection scores are recomputed after env step s."""
        return s % self.config.avtd.validate_every == 0 and self.scores_measurable(train_transitions,
                                                                                   heldout_transitions)

    def eval_due(self, s: int) -> bool:
        """Whether an evaluation (one metrics record) follows env step s."""
        return s % self.config.eval_every == 0 or s == self.config.steps

    def checkpoint_due(self, s: int, next_checkpoint: int | None) -> bool:
        """Whether a periodic checkpoint is owed after env step s (`next_checkpoint`: None for none)."""
        return bool(next_checkpoint) and s >= next_checkpoint  # type: ignore[operator]

    def next_checkpoint(self, s: int) -> int | None:
        """The step the checkpoint after one written at step s is due at (None: no periodic checkpoints)."""
        every = self.config.checkpoint_every
        return None if not every else (s // every + 1) * every


@dataclasses.dataclass(frozen=True)
class StepOutcome:
    """What the learners' part of a step asks of its caller."""

    scores: np.ndarray | None  # Selection scores of the hosted agents, as AlgorithmStep.agents (None: not due).
    evaluate: bool  # An evaluation of step s is due.
    reset: list[str]  # Agents a regularizer rule changed at s.


class AlgorithmStep:
    """The learners' part of env step s, for the agents of `learners` (all of them, or a Ray learner's).

    `update` brings every learner to the updates due (a caller that interleaves other work, as a Ray
    learner does, may instead run them one at a time with `Learner.update(buffer, 1)` up to
    `schedule.updates_due`); `finish` then does the rest of the step.
    """

    def __init__(self, config: ExperimentConfig, learners: Sequence[Learner]) -> None:
        self.config, self.learners = config, list(learners)
        self.schedule = Schedule(config)

    @property
    def agents(self) -> list[int]:
        """The agents hosted, in the order of the scores `finish` returns."""
        return [i for learner in self.learners for i in learner.indices]

    def update(self, train: Sampled, train_transitions: int) -> int:
        """Runs the updates due after `train_transitions` insertions; how many were run."""
        due = self.schedule.updates_due(train_transitions)
        ran = 0
        for learner in self.learners:
            if due > learner.updates:
                ran += due - learner.updates
                learner.update(train, due - learner.updates)
        return ran

    def finish(self, counts: Counts, train: Sampled, heldout: Sampled) -> StepOutcome:
        """Resets, score refresh and the evaluation flag of step `counts.env_steps`."""
        s = counts.env_steps
        reset = [name for learner in self.learners for name in learner.maybe_reset(s)]
        scores = None
        if self.schedule.scores_due(s, counts.train_transitions, counts.heldout_transitions):
            metric = self.config.avtd.selection
            scores = np.concatenate([lr.score(metric, train, heldout) for lr in self.learners])  # type: ignore[arg-type]
        return StepOutcome(scores, self.schedule.eval_due(s), reset)

    def __call__(self, counts: Counts, train: Sampled, heldout: Sampled) -> StepOutcome:
        """The whole of it: updates, then `finish`."""
        self.update(train, counts.train_transitions)
        return self.finish(counts, train, heldout)
