"""LearnerActor: one agent (or a fused group) training on a local replica (a thin adapter over LearnerCore).

A background thread pulls new chunks from the replay (long-polling when idle, never per
minibatch) and runs LearnerCore one unit at a time; the methods answer the env worker, the
selector and the evaluator between units. A killed learner is restarted by Ray with the same
arguments: it loads its checkpoint and refills its replica from the replay.
"""

from __future__ import annotations

import math
import os
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import ray
import torch
from ray.exceptions import GetTimeoutError, RayActorError

from avtd_dist.allocator import keep_freed_memory
from avtd_dist.config import ExperimentConfig
from avtd_dist.runtime import configure_torch, torch_settings
from avtd_dist.service.learner_core import LearnerCore
from avtd_dist.service.timeline import resolve


def _smaps(keys: tuple[str, ...]) -> int:
    """Sum of /proc/self/smaps_rollup fields, in bytes (Linux)."""
    total = 0
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name in keys:
                total += int(rest.split()[0]) * 1024
    return total


def object_store_memory() -> tuple[int, int]:
    """(private, shared) bytes of this process's mappings of Ray's shared-memory object store."""
    private = shared = 0
    inside = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(maxsplit=1)[0]
            if "-" in head and not head.endswith(":"):  # A mapping's header line: its path is last.
                inside = "plasma" in line or "/dev/shm" in line
            elif inside and head in ("Private_Clean:", "Private_Dirty:"):
                private += int(line.split()[1]) * 1024
            elif inside and head in ("Shared_Clean:", "Shared_Dirty:"):
                shared += int(line.split()[1]) * 1024
    return private, shared


def private_memory() -> int:
    """Memory only this process maps (USS): shared-memory blocks do not count."""
    return _smaps(("Private_Clean", "Private_Dirty"))


def shared_memory() -> int:
    return _smaps(("Shared_Clean", "Shared_Dirty"))


FETCH_EVERY = 64  # Units of work between replay polls while there is work.
IDLE_WAIT_S = 0.5  # Long-poll when idle: the replay answers as soon as a step arrives.
CAUGHT_UP_FETCH_S = 0.05  # Replay polls while caught up but updating on the tolerance.


class LearnerActor:
    def __init__(self, config: dict[str, Any], index: int, indices: list[int], obs_dim: int, act_dim: int,
                 block_size: int, checkpoint_dir: str | None, replay: Any, threads: int) -> None:
        self.config = ExperimentConfig.from_dict(config)
        configure_torch(threads, self.config.matmul_precision)  # Threads: the CPU share Ray gave this actor.
        keep_freed_memory()  # The learner's activations stay mapped between updates (allocator.py).
        self.core = LearnerCore(self.config, index, indices, obs_dim, act_dim, block_size,
                                None if checkpoint_dir is None else Path(checkpoint_dir))
        self.replay = resolve(replay)
        self.cond = threading.Condition()
        self.wake_at = math.inf  # Update count a sync() caller waits for (steps wake waiters anyway).
        self.thread_cpu = 0.0
        self.stopping = False
        self.started = time.perf_counter()
        self.wait_time = 0.0  # Seconds spent waiting for the replay.
        self.replay_id: str | None = None
        self.thread = threading.Thread(target=self._run, name="learner", daemon=True)
        self.thread.start()

    # ----------------------------------------------------------------- the training thread
    def _fetch(self, wait_s: float) -> None:
        with self.cond:
            step, train_have, heldout_have = self.core.cursors()
        t = time.perf_counter()
        data = ray.get(self.replay.since.remote(step, train_have, heldout_have, wait_s), timeout=wait_s + 120)
        train = ray.get(data["train"][0]) if data["train"][0] else []
        heldout = ray.get(data["heldout"][0]) if data["heldout"][0] else []
        if self.replay_id is not None and data["incarnation"] != self.replay_id:
            self._refresh_blocks()
        self.replay_id = data["incarnation"]
        self.wait_time += time.perf_counter() - t
        with self.cond:
            if (step, train_have, heldout_have) == self.core.cursors():
                self.core.receive(data, train, heldout)

    def _refresh_blocks(self) -> None:
        """After a replay restart, maps the blocks it put again (the old ones belonged to the dead process)."""
        train, heldout = ray.get(self.replay.block_handles.remote(), timeout=120)
        with self.cond:
            for buffer, handles in ((self.core.train, train), (self.core.heldout, heldout)):
                held = len(buffer.blocks)
                if held:
                    buffer.blocks[:] = ray.get(handles[:held])

    def _run(self) -> None:
        try:
            idle, units, fetched = True, FETCH_EVERY, 0.0
            while not self.stopping:
                # Poll the replay when idle (a long poll), every FETCH_EVERY units while there is work,
                # and every CAUGHT_UP_FETCH_S while caught up and running ahead on the tolerance (a poll
                # per update there cost ~7% of the loop; this bounds how late a new step is seen).
                if idle or units >= FETCH_EVERY or (self.core.pending == 0
                                                    and time.monotonic() - fetched > CAUGHT_UP_FETCH_S):
                    try:
                        self._fetch(IDLE_WAIT_S if idle else 0.0)
                    except (RayActorError, GetTimeoutError):
                        time.sleep(0.5)  # The replay is restarting: its handle stays valid.
                        continue
                    units, fetched = 0, time.monotonic()
                with self.cond:
                    steps = self.core.steps_done
                    idle = not self.core.step_once()
                    # Waiters want a finished step (its report, its snapshot) or an update count: wake
                    # them only then. A wake-up per update makes them take the GIL off this loop ~5%.
                    if idle or self.core.steps_done != steps or self.core.updates >= self.wake_at:
                        self.wake_at = math.inf
                        self.cond.notify_all()
                    self.thread_cpu = time.thread_time()  # This thread's CPU seconds (stats: time off the CPU).
                units += 1
        except Exception:  # noqa: BLE001 - a broken learner must die so Ray restarts it from its checkpoint.
            traceback.print_exc()
            os._exit(1)

    # ----------------------------------------------------------------- answers
    def sync(self, min_steps: int = 0, min_updates: int = 0, weights: bool = False, wait_s: float = 0.0) -> dict:
        """Progress (and actor weights), once at least min_steps steps and min_updates updates are done."""
        def ready() -> bool:
            if self.core.steps_done >= min_steps and self.core.updates >= min_updates:
                return True
            if self.core.updates < min_updates:  # The loop wakes us at that count; a step's end wakes us anyway.
                self.wake_at = min(self.wake_at, min_updates)
            return False

        with self.cond:
            self.cond.wait_for(ready, timeout=wait_s)
            return self.core.sync_info(weights)

    def report(self, after: int = -1, wait_s: float = 0.0) -> dict[str, Any] | None:
        """The latest selection scores; waits up to wait_s for one whose step differs from `after`."""
        with self.cond:
            self.cond.wait_for(lambda: self.core.report is not None and self.core.report["env_steps"] != after,
                               timeout=wait_s)
            return self.core.report

    def eval_snapshot(self, env_steps: int, wait_s: float = 0.0) -> dict[str, Any] | None:
        with self.cond:
            self.cond.wait_for(lambda: env_steps in self.core.snapshots, timeout=wait_s)
            return self.core.snapshots.get(env_steps)

    def release(self, env_steps: int) -> None:
        """The evaluation of env_steps is logged: its snapshot (and older ones) can go."""
        with self.cond:
            for t in [t for t in self.core.snapshots if t <= env_steps]:
                del self.core.snapshots[t]

    def stop(self) -> dict[str, Any]:
        """Stops training and writes a final checkpoint."""
        self.stopping = True
        self.thread.join(timeout=60)
        with self.cond:
            self.cond.notify_all()  # Waiters see the final state now, not at their timeout.
            if self.core.path is not None:
                self.core.save_checkpoint()
            return self.core.sync_info(False)

    def stats(self, memory: bool = False) -> dict[str, Any]:
        """Progress and time split; with `memory`, the memory figures of the replica measurement too.

        The memory figures read /proc/self/smaps (tens of ms in a process this size), so they are
        opt-in and taken outside the lock the update loop holds.
        """
        with self.cond:
            out = {"updates": self.core.updates, "steps_done": self.core.steps_done,
                   "update_s": self.core.update_time, "wait_s": self.wait_time,
                   "wall_s": time.perf_counter() - self.started, "restored": self.core.restored,
                   "replica_private_bytes": self.core.train.private_bytes() + self.core.heldout.private_bytes(),
                   "thread_cpu_s": self.thread_cpu, "threads": torch.get_num_threads()}
        if memory:
            store_private, store_shared = object_store_memory()
            out.update(store_private_bytes=store_private, store_shared_bytes=store_shared,
                       private_bytes=private_memory(), shared_bytes=shared_memory(), pss_bytes=_smaps(("Pss",)))
        return out

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
