"""SelectorActor: the Ray actor over SelectorLoop (poll the learners' scores, tell the env worker).

When `service.metrics_port` is set the selector also serves the Prometheus endpoint: the records the
driver sends it, and the live operator numbers SelectorLoop refreshes (with each actor's restart count
as Ray's control store keeps it).
"""

from __future__ import annotations

import os
import threading
import traceback
from typing import Any

import ray

from avtd_dist.config import ExperimentConfig
from avtd_dist.service.peers import RayPeer
from avtd_dist.service.selector_loop import SelectorLoop


def restart_counts(names: dict[str, str]) -> dict[str, int] | None:
    """Ray's restart count of each named actor (component → actor name), from the cluster's control store.

    The count lives in the GCS, so it survives the restart of the selector that reports it.
    None when the control store cannot be read (the metric then keeps its last value).
    """
    try:
        # Ray-private: the GCS actor table. The public state API (ray.util.state) needs the dashboard
        # process, which a run started with include_dashboard=False (tests, small nodes) does not have.
        from ray._private import state

        table = state.actors(job_id=ray.JobID.from_hex(ray.get_runtime_context().get_job_id()))  # This job's.
    except Exception:  # noqa: BLE001 - best effort: operator metrics never stop the selector.
        return None
    by_name = {info.get("Name"): int(info.get("NumRestarts", 0)) for info in table.values()}
    return {component: by_name[name] for component, name in names.items() if name in by_name}


class SelectorActor:
    def __init__(self, config: dict[str, Any], learners: list[Any], env_worker: Any,
                 actor_names: dict[str, str] | None = None) -> None:
        """`actor_names`: component ("replay", "learner0", …, "env_worker", "selector", "evaluator") → the
        Ray actor name whose restarts `avtd_actor_restarts_total` counts."""
        self.config = cfg = ExperimentConfig.from_dict(config)
        names = dict(actor_names or {})
        self.telemetry = self._telemetry(cfg)
        self.loop = SelectorLoop(cfg, [RayPeer(h) for h in learners], RayPeer(env_worker), self.telemetry,
                                 lambda: restart_counts(names))
        self.thread = threading.Thread(target=self._run, name="selector", daemon=True)
        self.thread.start()

    @staticmethod
    def _telemetry(cfg: ExperimentConfig) -> Any:
        if cfg.service.metrics_port is None:
            return None
        from avtd_dist.telemetry import serve

        return serve(cfg)  # As the serial backend's exporter (telemetry.attach); None without a port.

    def _run(self) -> None:
        try:
            self.loop.run()
        except Exception:  # noqa: BLE001 - die so Ray restarts the selector (it holds no state of its own).
            traceback.print_exc()
            os._exit(1)

    def status(self) -> dict[str, Any]:
        return self.loop.status()

    def observe_record(self, record: dict[str, Any]) -> None:
        """A metrics.jsonl record for the Prometheus gauges."""
        if self.telemetry is not None:
            self.telemetry.observe_record(record)

    def metrics_port(self) -> int | None:
        return None if self.telemetry is None else self.telemetry.port

    def metrics_url(self) -> str | None:
        """The endpoint's address as a scraper reaches it (the node's address where it binds every interface)."""
        if self.telemetry is None:
            return None
        host = self.config.service.metrics_host
        if host in ("0.0.0.0", "::", ""):
            host = ray.util.get_node_ip_address()
        return f"http://{host}:{self.telemetry.port}/metrics"

    def stop(self) -> None:
        self.loop.stopping = True
        self.thread.join(timeout=10)
        if self.telemetry is not None:
            self.telemetry.close()

    def pid(self) -> int:
        return os.getpid()
