"""Pruning: retire the agents validation TD has ruled out, so their updates go unspent.

AVTD trains K full agents for the whole run although, well before the end, some of them are plainly
worse on the held-out data than the best one. With `avtd.prune = "halving"`, at each point of
`avtd.prune_at` (fractions of the step budget) the rule below looks at every active agent's
validation TD on D_heldout, cut into `avtd.prune_blocks` contiguous blocks of transitions (the same
blocks for every agent, so the comparison is paired), and retires the agents that are worse than the
best one with confidence (each point is rounded to a step the selection scores are measured at, a
multiple of `avtd.validate_every`):

1. the best agent is the one with the lowest mean validation TD;
2. for every other agent a, d_j = TD_a(block j) − TD_best(block j); a paired block bootstrap
   resamples the blocks `BOOTSTRAP` times, and a is *worse with confidence* when the
   (1 − prune_confidence) quantile of the resampled mean of d is above 0;
3. of those, the worst are retired, at most half of the active agents per point (successive
   halving) and never so many that fewer than `avtd.min_agents` remain; the greedy agent (the one
   selection follows now) and a `fixed:` agent are never retired.

A retired agent stops updating and acting; its last state is kept (RUN_DIR/checkpoints/retired-<agent>.pt
on the serial backend), and each later metrics record shows it with `active: false` and the decision
that retired it (`retired`: the step, the scores then, the bootstrap interval). `avtd-dist analyze
prune` replays the rule over recorded runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

BOOTSTRAP = 2000  # Resamples of the blocks per comparison.
NO_UPDATES = "no updates yet: the critics have not trained"  # Why the rule does not run inside the warm-up.


def prune_steps(prune_at: Sequence[float], steps: int, every: int = 1) -> list[int]:
    """The env steps the rule runs after: each fraction of the budget, rounded to a multiple of `every`
    (avtd.validate_every: the steps the selection scores are measured at), at least `every`."""
    return sorted({max(every, round(f * steps / every) * every) for f in prune_at})


def split_blocks(errors: np.ndarray, blocks: int) -> np.ndarray:
    """Per-transition errors [K, N] → block means [K, min(blocks, N)] over contiguous blocks (in the
    buffer's order: a block is a stretch of held-out episodes, so it keeps most of their correlation)."""
    n = errors.shape[-1]
    if n == 0:
        return np.zeros((*errors.shape[:-1], 0))
    parts = np.array_split(np.arange(n), min(blocks, n))
    return np.stack([errors[..., p].mean(-1) for p in parts], axis=-1)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Agent `agent` against the best agent at one point: the paired bootstrap's interval of the mean
    block difference (agent − best) at the rule's confidence, two-sided."""

    agent: int
    score: float
    low: float
    high: float

    @property
    def worse(self) -> bool:
        return self.low > 0.0


@dataclasses.dataclass(frozen=True)
class Decision:
    """What the rule did at env step `env_steps`."""

    env_steps: int
    active: list[int]  # The agents active before it.
    scores: dict[int, float]  # Their mean validation TD over the blocks.
    best: int | None
    comparisons: list[Comparison]
    retired: list[int]
    reason: str  # Why no agent was retired, or "retired".

    def record(self, names: Sequence[str], agent: int, updates: int, resets: int) -> dict[str, Any]:
        """The `retired` entry of agent `agent`'s metrics records from now on (JSON: names, not indices):
        when, its critic updates and resets then, and why (the scores, the bootstrap interval)."""
        c = next(c for c in self.comparisons if c.agent == agent)
        return {"env_steps": self.env_steps, "updates": updates, "resets": resets,
                "best": names[self.best] if self.best is not None else None, "valid_td": c.score,
                "best_valid_td": self.scores[self.best] if self.best is not None else None,
                "delta_low": c.low, "delta_high": c.high, "scores": {names[a]: s for a, s in self.scores.items()}}

    def summary(self, names: Sequence[str], records: Mapping[int, Mapping[str, Any]]) -> dict[str, Any]:
        """Its line in RUN_DIR/pruning.jsonl: readable fields by name, the retired agents' record entries
        (`records`: agent → Decision.record) and the decision itself (`decision`, for a restart)."""
        return {"env_steps": self.env_steps, "active": [names[a] for a in self.active],
                "scores": {names[a]: s for a, s in self.scores.items()},
                "best": None if self.best is None else names[self.best],
                "comparisons": {names[c.agent]: {"valid_td": c.score, "delta_low": c.low, "delta_high": c.high,
                                                 "worse": c.worse} for c in self.comparisons},
                "retired": [names[a] for a in self.retired], "reason": self.reason,
                "records": {names[a]: dict(records[a]) for a in self.retired}, "decision": dataclasses.asdict(self)}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Decision:
        return Decision(**{**d, "scores": {int(k): v for k, v in d["scores"].items()},
                           "comparisons": [Comparison(**c) for c in d["comparisons"]]})


def halving(env_steps: int, blocks: Mapping[int, np.ndarray], protected: Sequence[int], min_agents: int,
            confidence: float, rng: np.random.Generator) -> Decision:
    """The rule at one point (module docstring).

    Args:
        env_steps: the step it runs after.
        blocks: every active agent's validation TD per block ([B] each, the same blocks for all).
        protected: agents never retired (the greedy agent, a fixed: agent).
        min_agents: the fewest agents left active.
        confidence: the bootstrap interval's level (0.5 < confidence < 1).
        rng: the bootstrap's generator.
    """
    active = sorted(blocks)
    mat = np.stack([np.asarray(blocks[a], np.float64) for a in active]) if active else np.zeros((0, 0))
    scores = {a: float(mat[i].mean()) if mat.shape[1] else float("nan") for i, a in enumerate(active)}

    def none(reason: str, best: int | None = None, comparisons: list[Comparison] | None = None) -> Decision:
        return Decision(env_steps, active, scores, best, comparisons or [], [], reason)

    if len(active) <= min_agents:
        return none(f"{len(active)} active agents, min_agents is {min_agents}")
    if mat.shape[1] < 2:
        return none(f"{mat.shape[1]} held-out blocks: too few to compare")
    if not np.isfinite(mat).all():
        return none("a validation TD is not finite")
    best_row = int(np.argmin(mat.mean(1)))
    best = active[best_row]
    n_blocks = mat.shape[1]
    draws = rng.integers(0, n_blocks, size=(BOOTSTRAP, n_blocks))
    alpha = 1.0 - confidence
    comparisons = []
    for i, a in enumerate(active):
        if a == best:
            continue
        d = mat[i] - mat[best_row]
        means = d[draws].mean(1)
        low, high = np.quantile(means, [alpha / 2, 1 - alpha / 2])
        comparisons.append(Comparison(a, scores[a], float(low), float(high)))
    budget = min(len(active) // 2, len(active) - min_agents)
    worse = sorted((c for c in comparisons if c.worse and c.agent not in protected), key=lambda c: -c.score)
    retired = sorted(c.agent for c in worse[:budget])
    if not retired:
        return none("no agent is worse than the best with confidence", best, comparisons)
    return Decision(env_steps, active, scores, best, comparisons, retired, "retired")


class Pruner:
    """The rule's schedule and history for one run (the serial runner's and `serve`'s).

    Args:
        steps: the env-step budget; prune_at, confidence, min_agents, blocks: the avtd.prune_* fields.
        seed: the bootstrap's seed (with the step, so a resumed run draws the same).
    """

    def __init__(self, steps: int, prune_at: Sequence[float], confidence: float, min_agents: int, blocks: int,
                 seed: int, every: int = 1) -> None:
        self.points = prune_steps(prune_at, steps, every)
        self.confidence, self.min_agents, self.blocks, self.seed = confidence, min_agents, blocks, seed
        self.decisions: list[Decision] = []

    @staticmethod
    def from_config(config: Any) -> Pruner | None:
        avtd = config.avtd
        if avtd.prune == "none":
            return None
        return Pruner(config.steps, avtd.prune_at, avtd.prune_confidence, avtd.min_agents, avtd.prune_blocks,
                      config.seed, avtd.validate_every)

    def due(self, env_steps: int) -> bool:
        return env_steps in self.points and all(d.env_steps != env_steps for d in self.decisions)

    def decide(self, env_steps: int, blocks: Mapping[int, np.ndarray], protected: Sequence[int],
               not_ready: str | None = None) -> Decision:
        """The rule at `env_steps` (`not_ready`: why it may not run now, e.g. before the first updates)."""
        if not_ready is not None:
            scores = {a: float(np.mean(b)) if len(b) else float("nan") for a, b in sorted(blocks.items())}
            decision = Decision(env_steps, sorted(blocks), scores, None, [], [], not_ready)
        else:
            rng = np.random.default_rng([self.seed, 11, env_steps])
            decision = halving(env_steps, blocks, protected, self.min_agents, self.confidence, rng)
        self.decisions.append(decision)
        return decision

    def state_dict(self) -> dict[str, Any]:
        return {"decisions": [dataclasses.asdict(d) for d in self.decisions]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.decisions = [Decision.from_dict(d) for d in state["decisions"]]

    def log_lines(self, names: Sequence[str], records: Mapping[int, Mapping[str, Any]]) -> list[dict[str, Any]]:
        """RUN_DIR/pruning.jsonl's lines (Decision.summary), `records` holding every retired agent's entry."""
        return [d.summary(names, records) for d in self.decisions]

    def load_log(self, lines: Sequence[Mapping[str, Any]], names: Sequence[str]) -> dict[int, dict[str, Any]]:
        """Takes the decisions of RUN_DIR/pruning.jsonl's lines; the retired agents' record entries."""
        self.decisions = [Decision.from_dict(line["decision"]) for line in lines]
        return {list(names).index(n): dict(e) for line in lines for n, e in line["records"].items()}
