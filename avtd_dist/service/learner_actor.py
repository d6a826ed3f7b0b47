"""LearnerActor: the Ray actor over LearnerLoop (a learner's protocol) and LearnerCore (its work).

A killed learner is restarted by Ray with the same arguments: it loads its checkpoint and refills
its replica from the replay.
"""

from __future__ import annotations

import os
import threading
import traceback
from pathlib import Path
from typing import Any

from avtd_dist.allocator import keep_freed_memory
from avtd_dist.config import ExperimentConfig
from avtd_dist.runtime import configure_torch, torch_settings
from avtd_dist.service import memory as proc_memory
from avtd_dist.service.learner_core import LearnerCore
from avtd_dist.service.learner_loop import LearnerLoop
from avtd_dist.service.peers import RayPeer


class LearnerActor:
    def __init__(self, config: dict[str, Any], index: int, indices: list[int], obs_dim: int, act_dim: int,
                 block_size: int, checkpoint_dir: str | None, replay: Any, threads: int) -> None:
        cfg = ExperimentConfig.from_dict(config)
        configure_torch(threads, cfg.matmul_precision)  # Threads: the CPU share Ray gave this actor.
        keep_freed_memory()  # The learner's activations stay mapped between updates (allocator.py).
        core = LearnerCore(cfg, index, indices, obs_dim, act_dim, block_size,
                           None if checkpoint_dir is None else Path(checkpoint_dir))
        self.loop = LearnerLoop(core, RayPeer(replay))
        self.thread = threading.Thread(target=self._run, name="learner", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.loop.run()
        except Exception:  # noqa: BLE001 - a broken learner must die so Ray restarts it from its checkpoint.
            traceback.print_exc()
            os._exit(1)

    def sync(self, min_steps: int = 0, min_updates: int = 0, weights: bool = False, wait_s: float = 0.0) -> dict:
        return self.loop.sync(min_steps, min_updates, weights, wait_s)

    def report(self, after: int = -1, wait_s: float = 0.0) -> dict[str, Any] | None:
        return self.loop.report(after, wait_s)

    def eval_snapshot(self, env_steps: int, wait_s: float = 0.0) -> dict[str, Any] | None:
        return self.loop.eval_snapshot(env_steps, wait_s)

    def release(self, env_steps: int) -> None:
        self.loop.release(env_steps)

    def prune_blocks(self, env_steps: int, wait_s: float = 0.0) -> dict[str, Any] | None:
        return self.loop.prune_blocks(env_steps, wait_s)

    def retire(self, agents: list[int]) -> list[int]:
        return self.loop.retire(agents)

    def set_threads(self, threads: int) -> int | None:
        """torch's intra-op threads for the training thread (the CPUs of a learner pruning ended)."""
        import torch

        def apply() -> int:
            torch.set_num_threads(max(1, int(threads)))
            return torch.get_num_threads()

        return self.loop.in_training_thread(apply)

    def node_id(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def stop(self) -> dict[str, Any]:
        """Stops training and writes a final checkpoint."""
        self.loop.stopping = True
        self.thread.join(timeout=60)
        return self.loop.finish()

    def stats(self, memory: bool = False) -> dict[str, Any]:
        """Progress and time split; with `memory`, this process's memory too (reading
        /proc/self/smaps takes tens of ms here, so it is opt-in and outside the loop's lock)."""
        out = self.loop.stats()
        if memory:
            store_private, store_shared = proc_memory.object_store_memory()
            out.update(store_private_bytes=store_private, store_shared_bytes=store_shared,
                       private_bytes=proc_memory.private_memory(), shared_bytes=proc_memory.shared_memory(),
                       pss_bytes=proc_memory.smaps(("Pss",)))
        return out

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
