"""The order in which a tandem experiment replays a logged dataset (paper, Section 3.1 (a) and (b)).

*Streaming* replays the training transitions one per step in the order they were collected
(the tandem protocol of Ostrovski et al., 2021); *shuffled* replays them one per step in one fixed
random permutation, which keeps the data distribution stationary while the agent still sees new
points as it trains. The held-out set grows alongside (the paper evaluates TD error "on the
growing training/heldout replay buffer").
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Mode = Literal["streaming", "shuffled"]
MODES = ("streaming", "shuffled")


def stream_order(n: int, mode: Mode, shuffle_seed: int = 0) -> np.ndarray:
    """Indices of the n training transitions in the order they are replayed.

    Args:
        n: transitions in the training split (stored in collection order).
        mode: streaming (0, 1, …, n − 1) or shuffled (one permutation, fixed by `shuffle_seed`).
        shuffle_seed: seeds the permutation; the same seed gives the same permutation in every run,
            so every UTD and every training seed sees one and the same stream.
    """
    if mode == "streaming":
        return np.arange(n, dtype=np.int64)
    if mode == "shuffled":
        return np.random.default_rng([shuffle_seed, 11]).permutation(n).astype(np.int64)
    raise ValueError(f"mode must be one of {MODES}; got {mode!r}")


def heldout_order(n: int, mode: Mode, shuffle_seed: int = 0) -> np.ndarray:
    """Indices of the held-out transitions in the order they join the held-out buffer."""
    if mode == "streaming":
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([shuffle_seed, 12]).permutation(n).astype(np.int64)


def heldout_visible(train_order: np.ndarray, heldout_collection: np.ndarray, mode: Mode,
                    growing: bool = True) -> np.ndarray:
    """How many held-out transitions are in the held-out buffer after each replayed training step.

    Args:
        train_order: the global collection position of each training transition, in replay order.
        heldout_collection: the global collection position of each held-out transition, in the order
            they join (collection order for streaming).
        mode: streaming: a held-out transition is visible once the stream has passed the point where
            it was collected; shuffled: the held-out set grows in proportion to the stream.
        growing: False makes the whole held-out set visible from the first step.

    Returns:
        counts [n_train], non-decreasing; counts[t] is the number visible after t + 1 steps.
    """
    n, h = len(train_order), len(heldout_collection)
    if not growing:
        return np.full(n, h, np.int64)
    if mode == "streaming":
        # Held-out episodes were collected between training episodes: reveal those collected before
        # the latest streamed training transition.
        reached = np.maximum.accumulate(train_order)
        return np.searchsorted(np.sort(heldout_collection), reached, side="left").astype(np.int64)
    return (h * np.arange(1, n + 1) // n).astype(np.int64)
