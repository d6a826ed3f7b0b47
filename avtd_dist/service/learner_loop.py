"""A learner's protocol, without Ray: pull the replay's new data, run LearnerCore a unit at a time, answer.

`LearnerLoop.run` (the learner's training thread) polls the replay peer's `since` (long-polling when
idle, never per minibatch), gives LearnerCore what arrived, and runs it one unit (an update, or the
bookkeeping that ends a step) at a time; `sync`, `report`, `eval_snapshot` and `release` answer the
env worker, the selector and the evaluator between units, each waiting on the loop's condition.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import torch

from avtd_dist.service.learner_core import LearnerCore
from avtd_dist.service.peers import Peer, PeerDown

FETCH_EVERY = 64  # Units of work between replay polls while there is work.
IDLE_WAIT_S = 0.5  # Long-poll when idle: the replay answers as soon as a step arrives.
CAUGHT_UP_FETCH_S = 0.05  # Replay polls while caught up but updating on the tolerance.
REPLAY_TIMEOUT_S = 120.0
REPLAY_RETRY_S = 0.5


class LearnerLoop:
    """Args:
        core: the learner's state and work.
        replay: the replay peer (`since`, `block_handles`).
        sleep: how to wait before a retry (tests pass a no-op).
    """

    def __init__(self, core: LearnerCore, replay: Peer, sleep: Callable[[float], None] = time.sleep) -> None:
        self.core, self.replay, self.sleep = core, replay, sleep
        self.cond = threading.Condition()
        self.wake_at = math.inf  # Update count a sync() caller waits for (steps wake waiters anyway).
        self.thread_cpu = 0.0
        self.stopping = False
        self.started = time.perf_counter()
        self.wait_time = 0.0  # Seconds spent waiting for the replay.
        self.replay_id: str | None = None
        self.queued: list[Callable[[], Any]] = []  # in_training_thread's calls.
        self.threads = torch.get_num_threads()  # The training thread's intra-op threads.

    # ----------------------------------------------------------------- the training thread
    def fetch(self, wait_s: float) -> None:
        """New timeline and blocks from the replay (waiting up to wait_s for a new step)."""
        with self.cond:
            step, train_have, heldout_have = self.core.cursors()
        t = time.perf_counter()
        data = self.replay.call("since", step, train_have, heldout_have, wait_s).result(wait_s + REPLAY_TIMEOUT_S)
        train = self.replay.resolve(data["train"][0], REPLAY_TIMEOUT_S)
        heldout = self.replay.resolve(data["heldout"][0], REPLAY_TIMEOUT_S)
        if self.replay_id is not None and data["incarnation"] != self.replay_id:
            self.refresh_blocks()
        self.replay_id = data["incarnation"]
        self.wait_time += time.perf_counter() - t
        with self.cond:
            if (step, train_have, heldout_have) == self.core.cursors():
                self.core.receive(data, train, heldout)

    def refresh_blocks(self) -> None:
        """After a replay restart, maps the blocks it put again (the old ones belonged to the dead process)."""
        train, heldout = self.replay.call("block_handles").result(REPLAY_TIMEOUT_S)
        with self.cond:
            for buffer, handles in ((self.core.train, train), (self.core.heldout, heldout)):
                held = len(buffer.blocks)
                if held:
                    buffer.blocks[:] = self.replay.resolve(handles[:held], REPLAY_TIMEOUT_S)

    def run_once(self, idle: bool, units: int, fetched: float) -> tuple[bool, int, float]:
        """One turn of the loop: a replay poll when due, then one unit of work. Returns the loop's state."""
        # Poll the replay when idle (a long poll), every FETCH_EVERY units while there is work, and every
        # CAUGHT_UP_FETCH_S while caught up and running ahead on the tolerance (a poll per update there
        # cost ~7% of the loop; this bounds how late a new step is seen).
        if idle or units >= FETCH_EVERY or (self.core.pending == 0 and time.monotonic() - fetched > CAUGHT_UP_FETCH_S):
            try:
                self.fetch(IDLE_WAIT_S if idle else 0.0)
            except PeerDown:
                self.sleep(REPLAY_RETRY_S)  # The replay is restarting: its handle stays valid.
                return idle, units, fetched
            units, fetched = 0, time.monotonic()
        with self.cond:
            while self.queued:
                self.queued.pop(0)()
                self.threads = torch.get_num_threads()
                self.cond.notify_all()
            steps = self.core.steps_done
            idle = not self.core.step_once()
            # Waiters want a finished step (its report, its snapshot) or an update count: wake them only
            # then. A wake-up per update makes them take the GIL off this loop ~5%.
            if idle or self.core.steps_done != steps or self.core.updates >= self.wake_at:
                self.wake_at = math.inf
                self.cond.notify_all()
            self.thread_cpu = time.thread_time()  # This thread's CPU seconds (stats: time off the CPU).
        return idle, units + 1, fetched

    def run(self) -> None:
        """Trains until `stop`."""
        state = (True, FETCH_EVERY, 0.0)
        self.threads = torch.get_num_threads()
        while not self.stopping:
            state = self.run_once(*state)

    # ----------------------------------------------------------------- answers
    def sync(self, min_steps: int = 0, min_updates: int = 0, weights: bool = False, wait_s: float = 0.0) -> dict:
        """Progress (and actor weights), once at least min_steps steps and min_updates updates are done."""
        def ready() -> bool:
            if self.core.done or self.core.steps_done >= min_steps and self.core.updates >= min_updates:
                return True  # (A learner whose agents pruning all retired has nothing more to do.)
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
        """The snapshot of step `env_steps` for the evaluator, once taken (None after wait_s)."""
        with self.cond:
            self.cond.wait_for(lambda: env_steps in self.core.snapshots, timeout=wait_s)
            return self.core.snapshots.get(env_steps)

    def prune_blocks(self, env_steps: int, wait_s: float = 0.0) -> dict[str, Any] | None:
        """The pruning rule's data of step `env_steps` (LearnerCore.prune_blocks), once the step is done
        (None after wait_s)."""
        with self.cond:
            self.cond.wait_for(lambda: env_steps in self.core.prune_data, timeout=wait_s)
            return self.core.prune_data.get(env_steps)

    def retire(self, agents: list[int]) -> list[int]:
        """Retires those of `agents` hosted here (LearnerCore.retire), between two units of work."""
        with self.cond:
            out = self.core.retire(agents)
            self.cond.notify_all()
            return out

    def in_training_thread(self, fn: Callable[[], Any], wait_s: float = 30.0) -> Any:
        """Runs `fn` on the training thread between two units of work (what must happen on that thread,
        as OpenMP's thread count, which is per thread); its result, or None if the loop did not get to it."""
        box: dict[str, Any] = {}
        with self.cond:
            self.queued.append(lambda: box.setdefault("out", fn()))
            self.cond.wait_for(lambda: "out" in box or self.stopping, timeout=wait_s)
        return box.get("out")

    def release(self, env_steps: int) -> None:
        """The evaluation of env_steps is logged: its snapshot (and older ones) can go."""
        with self.cond:
            for t in [t for t in self.core.snapshots if t <= env_steps]:
                del self.core.snapshots[t]

    def finish(self) -> dict[str, Any]:
        """After `run` returned: wakes waiters and writes a final checkpoint."""
        with self.cond:
            self.cond.notify_all()  # Waiters see the final state now, not at their timeout.
            if self.core.path is not None:
                self.core.save_checkpoint()
            return self.core.sync_info(False)

    def stats(self) -> dict[str, Any]:
        """Progress and the time split."""
        with self.cond:
            return {"updates": self.core.updates, "steps_done": self.core.steps_done,
                    "update_s": self.core.update_time, "wait_s": self.wait_time,
                    "wall_s": time.perf_counter() - self.started, "restored": self.core.restored,
                    "replica_private_bytes": self.core.train.private_bytes() + self.core.heldout.private_bytes(),
                    "thread_cpu_s": self.thread_cpu, "threads": self.threads,
                    "agents": list(self.core.learner.indices), "retired": list(self.core.retired)}
