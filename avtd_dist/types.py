"""The typed batch that flows from replay to the learner."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    import numpy as np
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
        import torch

        return Batch(*(torch.stack(ts) for ts in zip(*batches)))

    @staticmethod
    def from_numpy(arrays: Sequence[np.ndarray], device: torch.device | str = "cpu") -> Batch:
        """A batch of one array per field, in `Batch._fields` order, on `device`."""
        import torch  # Here, not at import: the replay actor stores and ships arrays and never loads torch.

        return Batch(*(torch.from_numpy(a).to(device) for a in arrays))
