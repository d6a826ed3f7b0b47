"""In-process stand-ins for the service's peers (as Acme's testing/fakes.py): no Ray anywhere."""

from __future__ import annotations

import concurrent.futures
from typing import Any

from avtd_dist.service.peers import Done, PeerDown


class ThreadCall:
    def __init__(self, future: concurrent.futures.Future) -> None:
        self.future = future

    def result(self, timeout: float | None = None) -> Any:
        try:
            return self.future.result(timeout)
        except concurrent.futures.TimeoutError:
            raise PeerDown("no answer in time") from None

    def done(self) -> bool:
        return self.future.done()


class ThreadPeer:
    """A peer whose calls run concurrently on threads, as a Ray actor's do (max_concurrency)."""

    def __init__(self, target: Any, workers: int = 8) -> None:
        self.target = target
        self.pool = concurrent.futures.ThreadPoolExecutor(workers)

    def call(self, method: str, *args: Any) -> ThreadCall:
        return ThreadCall(self.pool.submit(getattr(self.target, method), *args))

    def resolve(self, refs: list[Any], timeout: float | None = None) -> list[Any]:
        return list(refs)

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


class FlakyReplay:
    """A replay peer that drops calls: `fail` inserts raise PeerDown before reaching the store, and
    `lose_ack` are applied but their answer is lost (the sender must re-send; duplicates are ignored)."""

    def __init__(self, server: Any, pattern: str) -> None:
        self.server, self.pattern, self.calls = server, pattern, 0

    def call(self, method: str, *args: Any) -> Done:
        if method != "insert":
            return Done(getattr(self.server, method)(*args))
        kind = self.pattern[self.calls % len(self.pattern)]
        self.calls += 1
        if kind == "f":
            return Done(error=PeerDown("replay restarting"))
        ack = self.server.insert(*args)
        return Done(error=PeerDown("answer lost")) if kind == "l" else Done(ack)

    def resolve(self, refs: list[Any], timeout: float | None = None) -> list[Any]:
        return list(refs)


class FakeLearner:
    """Answers `sync` as a learner that runs `speed` updates per call (never past `cap`), has done every
    step asked of it, and whose actor is `weights`; `down` calls raise PeerDown first."""

    def __init__(self, weights: dict, speed: int = 1_000_000, cap: int | None = None, down: int = 0) -> None:
        self.weights, self.speed, self.cap, self.down = weights, speed, cap, down
        self.updates = self.steps_done = 0
        self.calls: list[tuple[int, int, bool, float]] = []

    def sync(self, min_steps: int, min_updates: int, weights: bool, wait_s: float) -> dict:
        self.calls.append((min_steps, min_updates, weights, wait_s))
        if self.down > 0:
            self.down -= 1
            raise PeerDown("learner restarting")
        target = max(self.updates, min(min_updates, self.updates + self.speed))
        self.updates = target if self.cap is None else min(target, self.cap)
        self.steps_done = max(self.steps_done, min_steps)
        info = {"updates": self.updates, "steps_done": self.steps_done}
        if weights:
            info["weights"] = self.weights
        return info
