"""This process's memory, from /proc/self/smaps (Linux): what the learners' replica measurements report."""

from __future__ import annotations


def smaps(keys: tuple[str, ...]) -> int:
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
    return smaps(("Private_Clean", "Private_Dirty"))


def shared_memory() -> int:
    return smaps(("Shared_Clean", "Shared_Dirty"))
