"""SelectorActor: the Ray actor over SelectorLoop (poll the learners' scores, tell the env worker).

When `service.metrics_port` is set the selector also serves the Prometheus endpoint: the records the
driver sends it, and the live operator numbers SelectorLoop refreshes (with each actor's restart count
as Ray's control store keeps it).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import traceback
from typing import Any

import ray

from avtd_dist import rundir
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
                 actor_names: dict[str, str] | None = None, run_dir: str | None = None) -> None:
        """`actor_names`: component ("replay", "learner0", …, "env_worker", "selector", "evaluator") → the
        Ray actor name whose restarts `avtd_actor_restarts_total` counts; `run_dir`: the run directory
        (absolute), where the pruning decisions are logged."""
        self.config = cfg = ExperimentConfig.from_dict(config)
        names = dict(actor_names or {})
        self.telemetry = self._telemetry(cfg)
        if self.telemetry is not None:
            self._announce(cfg)
        self.loop = SelectorLoop(cfg, [RayPeer(h) for h in learners], RayPeer(env_worker), self.telemetry,
                                 lambda: restart_counts(names), run_dir)
        self.thread = threading.Thread(target=self._run, name="selector", daemon=True)
        self.thread.start()

    @staticmethod
    def _telemetry(cfg: ExperimentConfig) -> Any:
        """The endpoint (as the serial backend's, telemetry.attach). With port 0 the OS picks one the first
        time, and a restarted selector binds the same one again (RUN_DIR/metrics-endpoint has it), so
        scrapers keep their target; only if another process took it meanwhile does it pick anew."""
        if cfg.service.metrics_port is None:
            return None
        from avtd_dist.config import ConfigError
        from avtd_dist.telemetry import serve

        known = rundir.metrics_endpoint(cfg)
        if cfg.service.metrics_port == 0 and known is not None:
            again = dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, metrics_port=known))
            try:
                return serve(again)
            except ConfigError:
                print(f"selector: port {known} of the run's metrics endpoint is taken; the OS picks another")
        return serve(cfg)

    def _announce(self, cfg: ExperimentConfig) -> None:
        """Logs the endpoint on every bind, and writes it to RUN_DIR/metrics-endpoint."""
        url = self.metrics_url()
        print(f"selector: metrics at {url}", flush=True)
        if cfg.run_dir:
            rundir.write_metrics_endpoint(cfg, self.telemetry.port, str(url))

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
