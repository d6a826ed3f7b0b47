"""The typed batch that flows from replay to the learner."""

from __future__ import annotations

from typing import NamedTuple

import torch


class Batch(NamedTuple):
    """Transitions, [B, ·] for one agent or [K, B, ·] for a group (one batch per agent).

    ``terminated`` is the bootstrap mask's complement: 1 only where the MDP ended, never on a
    time-limit truncation (which still bootstraps).
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor

    def grouped(self) -> Batch:
        """Adds the leading agent dimension to a single agent's batch."""
        if self.reward.dim() == 2:
            return self
        return Batch(*(t.unsqueeze(0) for t in self))

    @staticmethod
    def stack(batches: list[Batch]) -> Batch:
        return Batch(*(torch.stack(ts) for ts in zip(*batches)))
