"""Runs independent analysis jobs (one UTD, one experiment) as Ray tasks, on a laptop or a cluster."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from typing import Any


def map_tasks(fn: Callable[..., Any], args: Sequence[tuple[Any, ...]], address: str | None = None,
              num_cpus: int | None = None, cpus_per_task: float = 1.0, gpus_per_task: float = 0.0) -> list[Any]:
    """fn(*a) for every a in `args` as Ray tasks; results in the order of `args`.

    Joins `address` (or RAY_ADDRESS, as `ray job submit` sets it); otherwise starts a local Ray
    instance with its own temp dir and no dashboard, and shuts it down afterwards. Ray's
    `local_mode` is deprecated, so a local run is a real (small) Ray instance.

    Args:
        fn: a module-level function (Ray pickles it by reference).
        args: one argument tuple per task.
        address: a Ray cluster address; None: RAY_ADDRESS, else a local instance.
        num_cpus: CPUs of the local instance (None: all).
        cpus_per_task: CPUs each task asks for; a task the cluster can never place would wait
            forever, so this is checked against the cluster's CPUs first.
        gpus_per_task: GPUs each task asks for (fractions share one GPU).
    """
    import ray

    started, temp_dir = False, None
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            temp_dir = tempfile.mkdtemp(prefix="avtd-analysis-ray-")
            # Ray-private `_temp_dir`: no public argument gives a local instance its own session directory.
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, _temp_dir=temp_dir)
        started = True
    try:
        have = ray.cluster_resources()
        for kind, want in (("CPU", cpus_per_task), ("GPU", gpus_per_task)):
            if want > have.get(kind, 0.0):
                raise RuntimeError(f"each task asks for {want} {kind}s but the Ray cluster has {have.get(kind, 0.0)}")
        remote = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_task)(fn)
        return ray.get([remote.remote(*a) for a in args])
    finally:
        if started:
            ray.shutdown()
            if temp_dir is not None:
                shutil.rmtree(temp_dir, ignore_errors=True)  # Session logs of a local instance we made.
