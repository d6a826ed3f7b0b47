"""The selector's bookkeeping: the learners' latest score reports, which are stale, the greedy agent."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np


@dataclasses.dataclass
class Report:
    env_steps: int
    scores: list[float]
    received: float  # time.monotonic() when it arrived.
    indices: list[int] | None = None  # The agents scored (None: the learner's whole group).


class ScoreBoard:
    """Per-learner reports → one score vector; NaN for agents whose learner is down or whose report is stale.

    A report is stale when its learner is down (its last poll failed), or when it is more than
    `stale_steps` env steps older than the newest report: a learner that restarted from an
    older checkpoint is not followed until it has measured again (docs/architecture.md).

    In lockstep (`lockstep=True`) no report is stale and a down learner's report still counts: the
    learners are never more than a step apart, and a learner that is down holds the tag at its last
    report (0 if none) until it is back and has measured again, so the scores pushed for a step are
    always every agent's scores of that step, as the serial runner has them.

    Args:
        groups: the agent indices of each learner.
        stale_steps: how far behind the newest report one may be.
        lockstep: the service runs in lockstep (tolerance 0, weights every step).
    """

    def __init__(self, groups: list[list[int]], stale_steps: int, lockstep: bool = False) -> None:
        self.groups, self.stale_steps, self.lockstep = groups, stale_steps, lockstep
        self.k = sum(len(g) for g in groups)
        self.reports: list[Report | None] = [None] * len(groups)
        self.down: list[bool] = [False] * len(groups)
        self.retired: set[int] = set()  # Agents pruning retired: never scored again.

    def retire(self, agents: list[int]) -> None:
        self.retired.update(agents)

    def ended(self, j: int) -> bool:
        """Whether every agent of learner j is retired (it is not waited for, polled or asked again)."""
        return all(i in self.retired for i in self.groups[j])

    def offer(self, j: int, report: dict[str, Any] | None) -> bool:
        """A learner's answer to a poll (None: it has no report, e.g. it just restarted). True if new."""
        self.down[j] = False
        if report is None:
            changed = self.reports[j] is not None
            self.reports[j] = None
            return changed
        old = self.reports[j]
        if old is not None and old.env_steps == report["env_steps"] and old.scores == report["scores"]:
            return False
        indices = report.get("indices")
        self.reports[j] = Report(int(report["env_steps"]), list(report["scores"]), time.monotonic(),
                                 None if indices is None else [int(i) for i in indices])
        return True

    def mark_down(self, j: int) -> bool:
        changed = not self.down[j]
        self.down[j] = True
        return changed

    @property
    def newest(self) -> int:
        return max((r.env_steps for j, r in enumerate(self.reports) if r is not None and not self.ended(j)), default=0)

    def fresh(self, j: int) -> bool:
        r = self.reports[j]
        if self.lockstep:
            return r is not None
        return r is not None and not self.down[j] and r.env_steps >= self.newest - self.stale_steps

    def tag(self) -> int:
        """The step every fresh report has reached (the scores are complete for it).

        A live learner that has not reported yet holds the tag at 0: otherwise the first scores of
        one learner would pass for complete, and a lockstep env worker would act on them while the
        serial runner waits for every agent's.
        """
        steps = []
        for j, r in enumerate(self.reports):
            if self.ended(j):
                continue
            if r is None and (not self.down[j] or self.lockstep):
                steps.append(0)
            elif r is not None and self.fresh(j):
                steps.append(r.env_steps)
        return min(steps, default=0)

    def vector(self) -> list[float]:
        out = [math.nan] * self.k
        for j, group in enumerate(self.groups):
            r = self.reports[j]
            if r is not None and self.fresh(j) and not self.ended(j):
                for i, s in zip(group if r.indices is None else r.indices, r.scores, strict=True):
                    if i not in self.retired:
                        out[i] = s
        return out

    def greedy(self) -> int | None:
        v = np.asarray(self.vector(), np.float64)
        v = np.where(np.isfinite(v), v, np.nan)
        return None if np.isnan(v).all() else int(np.nanargmin(v))


class PushOrder:
    """Drops score pushes that arrive after a newer one (Ray runs a threaded actor's calls concurrently).

    Each push carries (selector incarnation, push number); incarnations are the selector's start
    time in ns, so a restarted selector's pushes rank after the old one's. Unnumbered pushes pass.
    """

    def __init__(self) -> None:
        self.last: tuple[int, int] | None = None

    def accept(self, order: tuple[int, int] | list[int] | None) -> bool:
        if order is None:
            return True
        key = (int(order[0]), int(order[1]))
        if self.last is not None and key <= self.last:
            return False
        self.last = key
        return True
