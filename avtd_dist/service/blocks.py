"""Append-only transition storage in fixed-size sealed blocks plus an open tail.

Sealed blocks are immutable, so one node's learners can all map the same copy from Ray's
shared-memory object store (the replay actor `ray.put`s each block once); only the open tail,
at most one block, is copied into each learner. `sample` and `batch` give exactly what
`ReplayBuffer.sample` / `batch` give for the same contents and generator, so a learner on a
replica draws the same minibatches as the serial runner on its buffer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from avtd_dist.replay import FIELDS
from avtd_dist.types import Batch

if TYPE_CHECKING:
    import torch

Arrays = dict[str, np.ndarray]
# Objects at or above 100 KiB go to Ray's shared-memory store; smaller ones are copied inline.
TARGET_BLOCK_BYTES = 1 << 20


def transition_bytes(obs_dim: int, act_dim: int) -> int:
    return 4 * (2 * obs_dim + act_dim + 3) + 8


def default_block_size(obs_dim: int, act_dim: int) -> int:
    """Transitions per sealed block: about 1 MiB, so every block lives in shared memory."""
    return max(256, TARGET_BLOCK_BYTES // transition_bytes(obs_dim, act_dim))


def empty(obs_dim: int, act_dim: int, n: int) -> Arrays:
    shapes = {"obs": (n, obs_dim), "action": (n, act_dim), "next_obs": (n, obs_dim)}
    return {k: np.zeros(shapes.get(k, (n,)), np.int64 if k == "episode" else np.float32) for k in FIELDS}


class BlockBuffer:
    """Transitions 0 … available−1 in blocks of `block_size`; the first `inserted` are visible.

    Args:
        obs_dim, act_dim: transition dimensions.
        block_size: transitions per sealed block.
        seal: turns a full block into (handle, arrays): the replay actor's puts it in the object
            store and keeps the reference; by default the block is kept as it is.
    """

    def __init__(self, obs_dim: int, act_dim: int, block_size: int,
                 seal: Callable[[Arrays], tuple[Any, Arrays]] | None = None) -> None:
        self.obs_dim, self.act_dim, self.block_size = obs_dim, act_dim, block_size
        self.seal = seal or (lambda a: (a, a))
        self.handles: list[Any] = []  # What a reader receives for each sealed block.
        self.blocks: list[Arrays] = []  # The sealed blocks' arrays (shared-memory views in Ray).
        self.tail = empty(obs_dim, act_dim, block_size)
        self.tail_len = 0
        self.inserted = 0  # Visible transitions: what len() and sampling see.

    @property
    def sealed(self) -> int:
        return len(self.blocks) * self.block_size

    @property
    def available(self) -> int:
        return self.sealed + self.tail_len

    def __len__(self) -> int:
        return self.inserted

    # ----------------------------------------------------------------- writing (the replay)
    def append(self, chunk: Arrays, visible: bool = True) -> None:
        """Appends transitions (arrays keyed by FIELDS), sealing every block that fills up."""
        n, done = len(chunk["reward"]), 0
        while done < n:
            take = min(n - done, self.block_size - self.tail_len)
            for k in FIELDS:
                self.tail[k][self.tail_len : self.tail_len + take] = chunk[k][done : done + take]
            self.tail_len += take
            done += take
            if self.tail_len == self.block_size:
                handle, arrays = self.seal({k: v.copy() for k, v in self.tail.items()})
                self.handles.append(handle)
                self.blocks.append(arrays)
                self.tail_len = 0
        if visible:
            self.inserted = self.available

    def since(self, blocks_have: int, available: int) -> tuple[list[Any], Arrays]:
        """What a reader holding `blocks_have` blocks and `available` transitions lacks.

        Returns (handles of the blocks past `blocks_have`, the tail transitions past max(available,
        the sealed end)); `extend` applies them.
        """
        start = max(available, self.sealed) - self.sealed
        return self.handles[blocks_have:], {k: v[start : self.tail_len].copy() for k, v in self.tail.items()}

    # ----------------------------------------------------------------- reading (a replica)
    def extend(self, blocks: list[Arrays], tail: Arrays) -> None:
        """Adds sealed blocks (resolved arrays) and then tail transitions; `inserted` is not moved."""
        if blocks:
            old_start, old = self.sealed, {k: v[: self.tail_len] for k, v in self.tail.items()}
            self.blocks.extend(blocks)
            self.handles.extend([None] * len(blocks))
            # Tail rows the new blocks now cover are dropped; any beyond stay in the tail.
            keep = max(0, old_start + self.tail_len - self.sealed)
            fresh = empty(self.obs_dim, self.act_dim, self.block_size)
            for k in FIELDS:
                fresh[k][:keep] = old[k][self.tail_len - keep :]
            self.tail, self.tail_len = fresh, keep
        n = len(tail["reward"])
        if n:
            if self.tail_len + n > self.block_size:
                raise ValueError("tail overflow: the replay sent more than one block of unsealed data")
            for k in FIELDS:
                self.tail[k][self.tail_len : self.tail_len + n] = tail[k]
            self.tail_len += n

    def field(self, name: str, idx: np.ndarray) -> np.ndarray:
        """Rows `idx` (sequence numbers < available) of one field, in the order of `idx`."""
        if not self.blocks:
            return np.take(self.tail[name], idx, axis=0)
        src = self.tail[name]
        out = np.empty((len(idx), *src.shape[1:]), src.dtype)
        which, offset = np.divmod(idx, self.block_size)
        for b in np.unique(which):
            sel = which == b
            out[sel] = (self.blocks[b][name] if b < len(self.blocks) else src)[offset[sel]]
        return out

    def batch(self, idx: np.ndarray, device: torch.device | str = "cpu") -> Batch:
        """As ReplayBuffer.batch: the transitions at `idx` as a torch Batch."""
        return Batch.from_numpy([self.field(n, idx) for n in Batch._fields], device)

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """As ReplayBuffer.sample_indices: uniform with replacement over the visible transitions."""
        if self.inserted == 0:
            raise ValueError("cannot sample from an empty buffer")
        return rng.integers(0, self.inserted, size=batch_size)

    def sample(self, batch_size: int, rng: np.random.Generator, device: torch.device | str = "cpu") -> Batch:
        """As ReplayBuffer.sample: uniform with replacement over the visible transitions."""
        return self.batch(self.sample_indices(batch_size, rng), device)

    def chunk(self, start: int, stop: int) -> Arrays:
        """Transitions [start, stop) as arrays (snapshots and export)."""
        idx = np.arange(start, min(stop, self.available))
        return {k: self.field(k, idx) for k in FIELDS}

    def private_bytes(self) -> int:
        """Bytes this buffer owns itself (the tail; sealed blocks may be shared)."""
        return sum(v.nbytes for v in self.tail.values())
