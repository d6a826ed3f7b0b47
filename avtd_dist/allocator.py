"""glibc malloc tuning for the learners: freed activations stay in the heap for the next update.

An update allocates and frees the same few-MiB activation tensors hundreds of times a second.
glibc serves blocks that large from the top of the heap and, by default, gives the free top back
to the kernel once it exceeds a trim threshold (or maps such blocks with mmap); the next update
then faults every page in again. Raising the mmap and trim thresholds keeps those pages mapped:
on the 2-core development machine a fused update of the five paper agents runs about 1.4× faster
(PyTorch's CPU performance guide makes the same point with jemalloc/tcmalloc). The cost is up to
`TRIM_MB` of free heap a learner process keeps instead of returning.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h).
MMAP_MB = 32  # Blocks below this come from the heap (glibc's ceiling for the threshold on 64-bit).
TRIM_MB = 64  # Free heap above this at the top is returned to the kernel.
GLIBC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")

_state: dict[str, bool] = {}


def keep_freed_memory() -> bool:
    """Sets the thresholds once per process; True if they are set (now or before).

    Does nothing off glibc Linux, or where the user tuned malloc through glibc's own environment
    variables (theirs win).
    """
    if "done" in _state:
        return _state["done"]
    ok = False
    if sys.platform.startswith("linux") and not any(v in os.environ for v in GLIBC_ENV):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            ok = mallopt(M_MMAP_THRESHOLD, MMAP_MB << 20) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_MB << 20) == 1
    _state["done"] = ok
    return ok
