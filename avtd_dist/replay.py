"""Replay storage: the training buffer D and the held-out set D_heldout, with seeded sampling."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from avtd_dist.types import Batch

if TYPE_CHECKING:
    import torch

FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")


class Sampled(Protocol):
    """What `stacked_sample` reads: a buffer's seeded indices and its rows (ReplayBuffer, BlockBuffer)."""

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray: ...

    def batch(self, idx: np.ndarray, device: torch.device | str = "cpu") -> Batch: ...


def stacked_sample(buffer: Sampled, batch_size: int, rngs: Sequence[np.random.Generator],
                   device: torch.device | str = "cpu") -> Batch:
    """One uniform sample per generator, stacked [len(rngs), batch_size, ·].

    The same transitions, and the same generator states after, as stacking `buffer.sample(batch_size,
    rng)` over `rngs`, but gathered in one pass per field (a fused learner's K minibatches).
    """
    if not rngs:
        raise ValueError("stacked_sample needs at least one generator")
    idx = np.concatenate([buffer.sample_indices(batch_size, rng) for rng in rngs])
    k = len(rngs)
    return Batch(*(t.view(k, batch_size, *t.shape[1:]) for t in buffer.batch(idx, device)))


class ReplayBuffer:
    """A ring buffer of transitions kept as numpy arrays, in insertion order.

    Besides SAC's fields it keeps `truncated` (time-limit end) and the episode index of each
    transition, so the stream can be exported and replayed in collection order (tandem analysis).

    Args:
        obs_dim, act_dim: transition dimensions.
        capacity: transitions kept; the oldest are overwritten past it.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1; got {capacity}")
        self.obs_dim, self.act_dim, self.capacity = obs_dim, act_dim, capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.truncated = np.zeros(capacity, np.float32)
        self.episode = np.zeros(capacity, np.int64)
        self.inserted = 0  # Transitions ever inserted (the sequence number of the next one).

    def __len__(self) -> int:
        return min(self.inserted, self.capacity)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool, episode: int) -> None:
        i = self.inserted % self.capacity
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i] = obs, action, reward, next_obs
        self.terminated[i], self.truncated[i], self.episode[i] = terminated, truncated, episode
        self.inserted += 1

    def add_many(self, chunk: dict[str, np.ndarray]) -> None:
        """Appends a chunk of transitions (arrays keyed by FIELDS, equal lengths)."""
        n = len(chunk["reward"])
        if n == 0:
            return
        if n > self.capacity:
            chunk = {k: v[-self.capacity :] for k, v in chunk.items()}
            self.inserted += n - self.capacity
            n = self.capacity
        idx = (self.inserted + np.arange(n)) % self.capacity
        for name in FIELDS:
            getattr(self, name)[idx] = chunk[name]
        self.inserted += n

    def chunk(self, start: int, stop: int | None = None) -> dict[str, np.ndarray]:
        """Transitions with sequence numbers in [start, stop), as arrays (for replicas and export)."""
        stop = self.inserted if stop is None else min(stop, self.inserted)
        start = max(start, self.inserted - len(self))
        idx = np.arange(start, max(start, stop)) % self.capacity
        return {name: getattr(self, name)[idx].copy() for name in FIELDS}

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        if len(self) == 0:
            raise ValueError("cannot sample from an empty buffer")
        return rng.integers(0, len(self), size=batch_size)

    def batch(self, idx: np.ndarray, device: torch.device | str = "cpu") -> Batch:
        """The transitions at storage indices `idx` as a torch Batch."""
        # np.take: half a[idx]'s time on rows.
        return Batch.from_numpy([np.take(getattr(self, n), idx, axis=0) for n in Batch._fields], device)

    def sample(self, batch_size: int, rng: np.random.Generator, device: torch.device | str = "cpu") -> Batch:
        """A uniform sample with replacement."""
        return self.batch(self.sample_indices(batch_size, rng), device)

    def all(self, device: torch.device | str = "cpu") -> Batch:
        return self.batch(np.arange(len(self)), device)

    # ----------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, np.ndarray | int]:
        n = len(self)
        return {**{name: getattr(self, name)[:n].copy() for name in FIELDS}, "inserted": self.inserted,
                "capacity": self.capacity}

    def load_state_dict(self, state: dict[str, np.ndarray | int]) -> None:
        old, inserted = int(state["capacity"]), int(state["inserted"])
        # A larger buffer takes a smaller one's contents if they never wrapped (a run extended by resume --steps).
        if old != self.capacity and not (old < self.capacity and inserted <= old):
            raise ValueError(f"checkpoint buffer capacity {old} ≠ {self.capacity}")
        n = len(state["reward"])  # type: ignore[arg-type]
        for name in FIELDS:
            getattr(self, name)[:n] = state[name]
        self.inserted = int(state["inserted"])

    def save(self, path: Path) -> None:
        np.savez(path, **self.state_dict())  # type: ignore[arg-type]

    def load(self, path: Path) -> None:
        with np.load(path) as data:
            self.load_state_dict({k: data[k] for k in data.files})
