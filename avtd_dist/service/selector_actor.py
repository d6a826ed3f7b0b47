"""SelectorActor: polls the learners' selection scores, decides the greedy agent, tells the env worker.

Each learner is long-polled (`report(after=…)` answers when it has measured again), so a new
report reaches the env worker within milliseconds without busy polling. A learner that does not
answer is marked down and its agents are not selectable until it reports again (DESIGN.md §4).
When `service.metrics_port` is set the selector also serves the Prometheus endpoint: the records
the driver sends it, and every few seconds the live operator numbers (learner updates, rate-limiter
waits, env steps, weight-sync lag, and each actor's restart count as Ray's control store keeps it).
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Any

import ray
from ray.exceptions import RayActorError

from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import learner_groups
from avtd_dist.service.scoreboard import ScoreBoard
from avtd_dist.service.timeline import resolve

POLL_WAIT_S = 1.0
DOWN_AFTER_S = 10.0  # A poll unanswered this long: the learner is taken as down.
REPUSH_S = 1.0  # The scores go to the env worker at least this often (a restarted worker gets them).
OPS_EVERY_S = 2.0  # Operator metrics (updates, waits, env steps, lag, restarts) are refreshed this often.


def restart_counts(names: dict[str, str]) -> dict[str, int] | None:
    """Ray's restart count of each named actor (component → actor name), from the cluster's control store.

    The count lives in the GCS, so it survives the restart of the selector that reports it.
    None when the control store cannot be read (the metric then keeps its last value).
    """
    try:
        from ray._private import state  # The GCS actor table; the public state API needs the dashboard.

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
        self.learners, self.env_worker = [resolve(h) for h in learners], resolve(env_worker)
        self.actor_names = dict(actor_names or {})
        # Pushes are ordered by (start time, count): a restarted selector's come after the old one's.
        self.incarnation, self.pushes = time.time_ns(), 0
        self.board = ScoreBoard(learner_groups(cfg), stale_steps=2 * cfg.avtd.validate_every)
        self.lock = threading.Lock()
        self.telemetry = self._telemetry(cfg)
        self.stopping = False
        self.thread = threading.Thread(target=self._run, name="selector", daemon=True)
        self.thread.start()

    @staticmethod
    def _telemetry(cfg: ExperimentConfig) -> Any:
        try:
            from avtd_dist.telemetry import serve
        except ImportError:  # pragma: no cover - the exporter ships with the package
            return None
        return serve(cfg)  # As the serial backend's exporter (telemetry.attach).

    def _run(self) -> None:
        try:
            outstanding: dict[Any, tuple[int, float]] = {}
            polling = [False] * len(self.learners)
            last_push = last_ops = 0.0
            while not self.stopping:
                for j, learner in enumerate(self.learners):
                    if not polling[j]:
                        r = self.board.reports[j]
                        ref = learner.report.remote(-1 if r is None else r.env_steps, POLL_WAIT_S)
                        outstanding[ref] = (j, time.monotonic())
                        polling[j] = True
                ready, _ = ray.wait(list(outstanding), num_returns=1, timeout=POLL_WAIT_S)
                changed = False
                for ref in ready:
                    j, _ = outstanding.pop(ref)
                    polling[j] = False
                    try:
                        report = ray.get(ref)
                    except RayActorError:
                        with self.lock:
                            changed |= self.board.mark_down(j)
                        time.sleep(0.2)
                        continue
                    with self.lock:
                        changed |= self.board.offer(j, report)
                now = time.monotonic()
                for _, (j, since) in outstanding.items():
                    if now - since > POLL_WAIT_S + DOWN_AFTER_S:
                        with self.lock:
                            changed |= self.board.mark_down(j)
                if changed or now - last_push > REPUSH_S:
                    self._push()
                    last_push = now
                if self.telemetry is not None and now - last_ops > OPS_EVERY_S:
                    self._observe_ops()
                    last_ops = now
        except Exception:  # noqa: BLE001 - die so Ray restarts the selector (it holds no state of its own).
            traceback.print_exc()
            os._exit(1)

    def _push(self) -> None:
        with self.lock:
            tag, vector, greedy = self.board.tag(), self.board.vector(), self.board.greedy()
        self.pushes += 1  # Fire and forget (the next push repeats it); numbered, as calls may overtake.
        self.env_worker.set_scores.remote(tag, vector, (self.incarnation, self.pushes))
        if self.telemetry is not None:
            self.telemetry.set_greedy(None if greedy is None else self.config.agents[greedy])

    def _observe_ops(self) -> None:
        """Live operator numbers between evaluations; a learner that does not answer is skipped."""
        t, agents = self.telemetry, self.config.agents
        self._observe_restarts()  # This job's rows of the GCS actor table.
        try:  # The env worker first: a copy's version read before its learner's count never overstates the lag.
            status = ray.get(self.env_worker.status.remote(), timeout=1.0)
        except Exception:  # noqa: BLE001 - a restarting env worker: its numbers come next round.
            status = None
        updates: dict[int, int] = {}
        for j, learner in enumerate(self.learners):
            try:
                stats = ray.get(learner.stats.remote(), timeout=1.0)
            except Exception:  # noqa: BLE001 - down or busy: its numbers stay as they were.
                continue
            updates[j] = int(stats["updates"])
            for i in self.board.groups[j]:
                t.set_learner_updates(agents[i], updates[j])
                t.set_rate_limiter_wait("learner", float(stats["wait_s"]), agent=agents[i])
        if status is None:
            return
        t.set_env_steps(int(status["env_steps"]))
        t.set_rate_limiter_wait("env_worker", float(status["wait_s"]))
        for j, version in enumerate(status.get("weight_versions", ())):
            if j in updates and version >= 0:  # -1: the env worker has no copy of this learner's weights yet.
                for i in self.board.groups[j]:
                    t.set_weight_sync_lag(agents[i], max(0, updates[j] - int(version)))

    def _observe_restarts(self) -> None:
        counts = restart_counts(self.actor_names)
        if counts is None:
            return
        for component, n in counts.items():
            if component.startswith("learner"):  # learner<j>: one series per agent it hosts.
                j = int(component.removeprefix("learner"))
                for i in self.board.groups[j]:
                    self.telemetry.set_restarts("learner", n, agent=self.config.agents[i])
            else:
                self.telemetry.set_restarts(component, n)

    def status(self) -> dict[str, Any]:
        with self.lock:
            greedy = self.board.greedy()
            return {"tag": self.board.tag(), "scores": self.board.vector(), "down": list(self.board.down),
                    "greedy": None if greedy is None else self.config.agents[greedy]}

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
        self.stopping = True
        self.thread.join(timeout=10)
        if self.telemetry is not None:
            self.telemetry.close()

    def pid(self) -> int:
        return os.getpid()
