"""A batching queue for Act (the SEED RL pattern): concurrent calls share one policy forward pass.

Each caller enqueues one observation and blocks; a single inference thread takes the first
waiting request, gathers more until `max_batch` are waiting or `max_wait_s` has passed since
the first, and runs one forward pass per (agent, mode) in the batch — usually a single pass,
since the selected agent acts with probability 1 − ε. Callers announce themselves when their
call begins (`caller()`), so the thread waits only for requests that are on their way: a lone
client never pays `max_wait_s`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future

import numpy as np


@dataclasses.dataclass
class ActItem:
    obs: np.ndarray  # [obs_dim] float32.
    agent: int
    deterministic: bool
    future: Future


# forward(agent, obs [B, obs_dim], deterministic) -> actions [B, act_dim]
Forward = Callable[[int, np.ndarray, bool], np.ndarray]


class ActBatcher:
    """Runs `forward` on batches of concurrent requests in one background thread.

    Args:
        forward: the policy (called only from the batcher's thread).
        max_batch: the most requests in one batch.
        max_wait_s: how long the first request of a batch waits for company.
    """

    def __init__(self, forward: Forward, max_batch: int = 64, max_wait_s: float = 0.002) -> None:
        if max_batch < 1 or max_wait_s < 0:
            raise ValueError(f"max_batch must be ≥ 1 and max_wait_s ≥ 0; got {max_batch}, {max_wait_s}")
        self.forward, self.max_batch, self.max_wait_s = forward, max_batch, max_wait_s
        self.queue: queue.SimpleQueue[ActItem | None] = queue.SimpleQueue()
        self.batches = self.requests = 0  # Counters for the benchmark and tests.
        self.callers = 0  # Calls in progress that will (or did) submit a request.
        self._callers_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="act-batcher", daemon=True)
        self._thread.start()

    @contextlib.contextmanager
    def caller(self) -> Iterator[None]:
        """Marks a call that will submit: the batch it joins waits for it (up to max_wait_s)."""
        with self._callers_lock:
            self.callers += 1
        try:
            yield
        finally:
            with self._callers_lock:
                self.callers -= 1

    def submit(self, obs: np.ndarray, agent: int, deterministic: bool) -> Future:
        item = ActItem(obs, agent, deterministic, Future())
        self.queue.put(item)
        return item.future

    def __call__(self, obs: np.ndarray, agent: int, deterministic: bool, timeout: float | None = None) -> np.ndarray:
        return self.submit(obs, agent, deterministic).result(timeout)

    def close(self) -> None:
        self.queue.put(None)
        self._thread.join(timeout=5)

    def _gather(self, first: ActItem) -> tuple[list[ActItem], bool]:
        items, deadline = [first], time.monotonic() + self.max_wait_s
        while len(items) < self.max_batch:
            if self.queue.empty() and len(items) >= self.callers:
                break  # Nobody else is on the way.
            try:
                nxt = self.queue.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if nxt is None:
                return items, True
            items.append(nxt)
        return items, False

    def _loop(self) -> None:
        while True:
            first = self.queue.get()
            if first is None:
                return
            items, closing = self._gather(first)
            self.batches += 1
            self.requests += len(items)
            groups: dict[tuple[int, bool], list[ActItem]] = {}
            for it in items:
                groups.setdefault((it.agent, it.deterministic), []).append(it)
            for (agent, det), group in groups.items():
                try:
                    actions = self.forward(agent, np.stack([it.obs for it in group]), det)
                except Exception as e:  # noqa: BLE001 - handed to every caller of the batch
                    for it in group:
                        it.future.set_exception(e)
                    continue
                for it, a in zip(group, actions, strict=True):
                    it.future.set_result(np.asarray(a, np.float32))
            if closing:
                return
