"""The episode schedule: which episodes go to the training buffer and which to the held-out set."""

from __future__ import annotations

import dataclasses
from typing import Literal

Split = Literal["train", "heldout"]


@dataclasses.dataclass
class EpisodeSchedule:
    """After every `heldout_every` training episodes, one episode goes to D_heldout (paper, Appendix "AVTD").

    The schedule is a pure function of how many episodes have begun, so a restarted env worker
    continues it from the episode counter alone.
    """

    heldout_every: int = 10
    episodes_started: int = 0

    def split_of(self, episode: int) -> Split:
        """The split of the episode with index `episode` (0-based): T×n, H, T×n, H, …"""
        return "heldout" if episode % (self.heldout_every + 1) == self.heldout_every else "train"

    def next_episode(self) -> tuple[int, Split]:
        """Begins the next episode; returns its index and split."""
        episode = self.episodes_started
        self.episodes_started += 1
        return episode, self.split_of(episode)
