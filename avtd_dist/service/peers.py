"""Connections between the service's components, so their protocols are plain classes.

A component talks to another through a `Peer`: `peer.call("method", *args)` starts a call and
returns a `Call`, whose `result(timeout)` gives the answer or raises `PeerDown` (the other side is
restarting, or did not answer in time). `RayPeer` is the one over a Ray actor handle; `LocalPeer`
calls an object in this process (tests use it over the real cores, or over fakes, as Acme's
`testing/fakes.py`). Only this module and the actor adapters import Ray.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Protocol


class PeerDown(Exception):
    """The peer did not answer: it is restarting, or the call timed out. The caller retries later."""


class Call(Protocol):
    def result(self, timeout: float | None = None) -> Any: ...

    def done(self) -> bool: ...


class Peer(Protocol):
    def call(self, method: str, *args: Any) -> Call: ...

    def resolve(self, refs: Sequence[Any], timeout: float | None = None) -> list[Any]:
        """Values of the references a call returned (Ray: object references of shared blocks)."""
        ...


def wait_any(calls: Sequence[Call], timeout: float) -> list[Call]:
    """The calls of `calls` that are done, waiting up to `timeout` for at least one."""
    if calls and all(isinstance(c, RayCall) for c in calls):
        import ray

        refs: dict[Any, Call] = {c.ref: c for c in calls}  # type: ignore[attr-defined]
        got, _ = ray.wait(list(refs), num_returns=1, timeout=timeout)
        return [refs[r] for r in got]
    deadline = time.monotonic() + timeout
    while True:
        ready = [c for c in calls if c.done()]
        if ready or time.monotonic() >= deadline:
            return ready
        time.sleep(min(0.01, timeout))


class Done:
    """A call that has finished in this process: its value, or the exception it raised."""

    def __init__(self, value: Any = None, error: BaseException | None = None) -> None:
        self.value, self.error = value, error

    def result(self, timeout: float | None = None) -> Any:
        if self.error is not None:
            raise self.error
        return self.value

    def done(self) -> bool:
        return True


class LocalPeer:
    """A peer in this process: each call runs at once, on the caller's thread."""

    def __init__(self, target: Any) -> None:
        self.target = target

    def call(self, method: str, *args: Any) -> Done:
        try:
            return Done(getattr(self.target, method)(*args))
        except PeerDown as e:
            return Done(error=e)

    def resolve(self, refs: Sequence[Any], timeout: float | None = None) -> list[Any]:
        return list(refs)


class RayCall:
    def __init__(self, ref: Any) -> None:
        self.ref = ref

    def result(self, timeout: float | None = None) -> Any:
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        try:
            return ray.get(self.ref, timeout=timeout)
        except (RayActorError, GetTimeoutError) as e:
            raise PeerDown(f"{type(e).__name__}: {e}") from None

    def done(self) -> bool:
        import ray

        ready, _ = ray.wait([self.ref], timeout=0)
        return bool(ready)


class RayPeer:
    """A Ray actor (by handle, or by name: a restarted actor finds its peers again by name)."""

    def __init__(self, actor: Any) -> None:
        if isinstance(actor, str):
            import ray

            actor = ray.get_actor(actor)
        self.handle = actor

    def call(self, method: str, *args: Any) -> RayCall:
        return RayCall(getattr(self.handle, method).remote(*args))

    def resolve(self, refs: Sequence[Any], timeout: float | None = None) -> list[Any]:
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        if not refs:
            return []
        try:
            return list(ray.get(list(refs), timeout=timeout))
        except (RayActorError, GetTimeoutError) as e:
            raise PeerDown(f"{type(e).__name__}: {e}") from None
