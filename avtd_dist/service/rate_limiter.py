"""The rate limiter's arithmetic: Reverb's SampleToInsertRatio semantics (docs/architecture.md).

Learner i may run its u-th update only while u ≤ UTD × (train transitions inserted − warm-up) +
tolerance; the env worker waits while any live learner is more than `tolerance` updates behind
UTD × (inserted − warm-up). With tolerance 0 (and weight sync every step) the service does what
Algorithm 1 does, step for step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import allowed_updates


@dataclasses.dataclass(frozen=True)
class RateLimiter:
    utd: int
    warmup: int
    tolerance: int

    @staticmethod
    def from_config(config: ExperimentConfig) -> RateLimiter:
        return RateLimiter(config.utd, config.warmup, config.service.tolerance)

    def target(self, train_inserted: int) -> int:
        """The update count Algorithm 1 has reached after `train_inserted` insertions."""
        return allowed_updates(train_inserted, self.warmup, self.utd)

    def learner_limit(self, train_inserted: int) -> int:
        """The most updates a learner may have run so far (it may run ahead by `tolerance`)."""
        if train_inserted <= self.warmup:
            return 0  # No update before the warm-up is over, tolerance or not.
        return allowed_updates(train_inserted, self.warmup, self.utd, self.tolerance)

    def behind(self, train_inserted: int, updates: int) -> int:
        """How many updates a learner is behind the ratio (negative: ahead)."""
        return self.target(train_inserted) - updates

    def env_must_wait(self, train_inserted: int, live_updates: Iterable[int]) -> bool:
        """True while a live learner is more than `tolerance` updates behind."""
        return any(self.behind(train_inserted, u) > self.tolerance for u in live_updates)

    def within_tolerance(self, train_inserted: int, updates: int) -> bool:
        """The invariant a finished run keeps: |updates − UTD·(inserted − warm-up)| ≤ tolerance."""
        return abs(self.behind(train_inserted, updates)) <= self.tolerance
