"""The selection rule: which agent acts at each environment step (paper, Algorithm 1 and Appendix)."""

from __future__ import annotations

import typing

import numpy as np

from avtd_dist.config import ExperimentConfig


class Selector:
    """Chooses the acting agent: with probability 1 − ε the one with the lowest score, else a uniform one.

    Algorithm 1's box swaps the branches and writes argmax; the appendix says a random agent is
    picked with probability ε = 0.1, and the lowest validation TD error is the one to follow. This
    implements the appendix. Before any score exists every choice is uniform.

    Args:
        names: agent names.
        metric: valid_td | train_td | q_gap | random | fixed:<agent>.
        epsilon: the probability of a uniform choice (1 for random, 0 for fixed: is the caller's).
        rng: the selector's own generator.
    """

    def __init__(self, names: list[str], metric: str, epsilon: float, rng: np.random.Generator) -> None:
        self.names, self.metric, self.epsilon, self.rng = list(names), metric, epsilon, rng
        self.scores: np.ndarray | None = None  # Lower is better; NaN marks an agent not to choose.
        self.fixed = names.index(metric[len("fixed:"):]) if metric.startswith("fixed:") else None
        self.counts = np.zeros(len(names), np.int64)  # Steps each agent acted, since the last reset_counts.
        self.active = np.ones(len(names), bool)  # False: retired by pruning (never chosen again).

    @staticmethod
    def from_config(config: ExperimentConfig, rng: np.random.Generator) -> Selector:
        return Selector(list(config.agents), config.avtd.selection, config.epsilon, rng)

    @property
    def greedy(self) -> int | None:
        """The agent with the lowest score among those with a score (None before any score)."""
        if self.fixed is not None:
            return self.fixed
        if self.scores is None or np.isnan(self.scores).all():
            return None
        return int(np.nanargmin(self.scores))

    def update_scores(self, scores: np.ndarray) -> None:
        """New scores, one per agent; NaN or inf excludes an agent (no report, or a stale one)."""
        scores = np.asarray(scores, np.float64)
        if scores.shape != (len(self.names),):
            raise ValueError(f"expected {len(self.names)} scores, got shape {scores.shape}")
        self.scores = np.where(np.isfinite(scores) & self.active, scores, np.nan)

    def retire(self, agent: int) -> None:
        """Agent `agent` no longer acts (pruning retired it): not greedy, not among the uniform choices."""
        if agent == self.fixed:
            raise ValueError(f"{self.names[agent]} is the fixed agent; it cannot be retired")
        self.active[agent] = False
        if self.scores is not None:
            self.scores[agent] = np.nan

    def choose(self) -> int:
        """The acting agent for one environment step (draws from the selector's generator)."""
        # Two uniform draws every step, whatever the scores, so the random stream does not depend on
        # them (the serial runner and the service stay in step).
        explore, pick = self.rng.random(), self.rng.random()
        greedy = self.greedy
        if greedy is not None and explore >= self.epsilon:
            choice = greedy
        else:
            # Uniform over the agents that have a current score (all active ones before any score).
            available = np.flatnonzero(self.active) if greedy is None or self.fixed is not None \
                else np.flatnonzero(~np.isnan(self.scores))  # type: ignore[arg-type]
            choice = int(available[int(pick * len(available))])
        self.counts[choice] += 1
        return choice

    def selected_fractions(self) -> dict[str, float]:
        total = max(1, int(self.counts.sum()))
        return {n: float(c) / total for n, c in zip(self.names, self.counts)}

    def state_dict(self) -> dict[str, object]:
        return {"scores": None if self.scores is None else self.scores.tolist(), "counts": self.counts.tolist(),
                "rng": self.rng.bit_generator.state, "active": self.active.tolist()}

    def load_state_dict(self, state: dict[str, typing.Any]) -> None:
        self.scores = None if state["scores"] is None else np.asarray(state["scores"], np.float64)
        self.counts = np.asarray(state["counts"], np.int64)
        self.rng.bit_generator.state = state["rng"]
        self.active = np.asarray(state.get("active", [True] * len(self.names)), bool)
