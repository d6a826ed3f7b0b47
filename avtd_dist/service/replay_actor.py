"""The replay as a served component: ReplayServer (plain: the lock, long polls, the incarnation) over
ReplayStore, and ReplayActor, its Ray actor (sealed blocks go to the object store)."""

from __future__ import annotations

import os
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist.service.replay_store import ReplayStore


class ReplayServer:
    """The replay's answers to the env worker (insert), the learners (since, block_handles) and the driver.

    Threaded: learners long-poll `since` while the env worker inserts. `seal` puts a sealed block
    where readers map it (None: the arrays themselves, in one process).
    """

    def __init__(self, obs_dim: int, act_dim: int, steps: int, directory: str | None, block_size: int,
                 seal: Callable[[dict[str, np.ndarray]], tuple[Any, dict[str, np.ndarray]]] | None = None) -> None:
        self.cond = threading.Condition()
        self.incarnation = uuid.uuid4().hex  # Readers notice a restart: the blocks were put again.
        self.store = ReplayStore(obs_dim, act_dim, steps, None if directory is None else Path(directory),
                                 block_size, seal=seal)

    def insert(self, seq: int, chunk: dict[str, np.ndarray], events: dict[int, dict[str, Any]],
               streams: dict[str, Any] | None = None) -> int:
        with self.cond:
            ack = self.store.insert(seq, chunk, events, streams=streams)
            self.cond.notify_all()
            return ack

    def since(self, step_cursor: int, train_have: tuple[int, int], heldout_have: tuple[int, int],
              wait_s: float = 0.0) -> dict[str, Any]:
        """New timeline and data since the cursors; waits up to wait_s for a step past step_cursor."""
        with self.cond:
            if wait_s > 0:
                self.cond.wait_for(lambda: self.store.n > step_cursor, timeout=wait_s)
            return {**self.store.since(step_cursor, train_have, heldout_have), "incarnation": self.incarnation}

    def block_handles(self) -> tuple[list[Any], list[Any]]:
        """References to every sealed block (train, heldout), for readers after a replay restart."""
        with self.cond:
            return list(self.store.train.handles), list(self.store.heldout.handles)

    def worker_state(self) -> dict[str, Any]:
        with self.cond:
            return self.store.worker_state()

    def eval_points(self, after: int) -> list[tuple[int, dict[str, Any]]]:
        with self.cond:
            return self.store.eval_points(after)

    def check(self) -> dict[str, Any]:
        with self.cond:
            return self.store.check()

    def status(self) -> dict[str, Any]:
        with self.cond:
            return {"env_steps": self.store.n, "train": self.store.train.available,
                    "heldout": self.store.heldout.available, "blocks": len(self.store.train.blocks),
                    "block_size": self.store.train.block_size}



class ReplayActor(ReplayServer):
    """Ray actor. Sealed blocks are `ray.put` once into the node's shared-memory object store; learners
    receive their references and map the same memory, so K learners on one node share one copy."""

    def __init__(self, obs_dim: int, act_dim: int, steps: int, directory: str | None, block_size: int) -> None:
        super().__init__(obs_dim, act_dim, steps, directory, block_size, seal=self._seal)

    @staticmethod
    def _seal(arrays: dict[str, np.ndarray]) -> tuple[Any, dict[str, np.ndarray]]:
        import ray

        ref = ray.put(arrays)
        return ref, ray.get(ref)  # A read-only view of the shared copy: the replay keeps no other.

    def pid(self) -> int:
        return os.getpid()
