"""EnvWorker: the Ray actor over EnvLoop (the env worker's protocol) and EnvCore (its state)."""

from __future__ import annotations

import os
import threading
import traceback
from typing import Any

from avtd_dist.config import ExperimentConfig
from avtd_dist.runtime import configure_torch, headless_rendering, torch_settings
from avtd_dist.service.env_core import EnvCore
from avtd_dist.service.env_loop import INSERT_TIMEOUT_S, EnvLoop
from avtd_dist.service.peers import RayPeer

STOP_TIMEOUT_S = 120.0  # How long `stop` waits for the stepping thread to end.


class EnvWorker:
    """Steps the environment on its own thread (EnvLoop.run); answers the selector and the driver."""

    def __init__(self, config: dict[str, Any], replay: Any, learners: list[Any]) -> None:
        cfg = ExperimentConfig.from_dict(config)
        headless_rendering()
        configure_torch(1, cfg.matmul_precision)
        replay_peer = RayPeer(replay)
        core = EnvCore(cfg, replay_peer.call("worker_state").result(INSERT_TIMEOUT_S))
        self.loop = EnvLoop(cfg, core, replay_peer, [RayPeer(h) for h in learners])
        self.error: str | None = None
        self.thread = threading.Thread(target=self._run, name="env-worker", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.loop.run()
        except Exception as e:  # noqa: BLE001 - die loudly so Ray restarts the worker from the replay's state.
            traceback.print_exc()
            self.error = repr(e)
            os._exit(1)

    def set_scores(self, tag: int, scores: list[float], order: tuple[int, int] | None = None,
                   retired: dict[int, Any] | None = None) -> None:
        self.loop.set_scores(tag, scores, order, retired)

    def status(self) -> dict[str, Any]:
        return {**self.loop.status(), "error": self.error}

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> dict[str, Any]:
        """Stops stepping; everything taken so far is in the replay when this returns.

        Raises RuntimeError if the stepping thread is still running after `timeout_s` (an env step
        or a replay insert that does not return): flushing beside it could send its records twice or
        out of order, so nothing is flushed, and a later `stop` can try again.
        """
        self.loop.stop()
        self.thread.join(timeout=timeout_s)
        if self.thread.is_alive():
            core = self.loop.core
            raise RuntimeError(
                f"env worker: the stepping thread did not stop within {timeout_s:g} s (an env step or a replay "
                f"insert does not return); the replay has acknowledged {core.resend.acked} records of "
                f"{core.env_steps} steps taken, and the rest stay unflushed until a later stop")
        self.loop.flush()
        return self.status()

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
