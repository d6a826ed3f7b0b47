"""`no_grad`: torch.no_grad() as a decorator that costs nothing where gradients are already off.

The SAC update runs under one `torch.no_grad()` block and calls functions that each turn
gradients off for callers outside it. torch's decorator enters and leaves its context on every
call (a few microseconds each, dozens of calls per update); this one checks the mode first.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import torch

P = ParamSpec("P")
R = TypeVar("R")


def no_grad(fn: Callable[P, R]) -> Callable[P, R]:
    """`fn` with gradients off: called as it is where they are off already, else inside torch.no_grad()."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        if not torch.is_grad_enabled():
            return fn(*args, **kwargs)
        with torch.no_grad():
            return fn(*args, **kwargs)

    return wrapper
