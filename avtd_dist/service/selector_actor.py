"""SelectorActor: polls the learners' selection scores, decides the greedy agent, tells the env worker.

Each learner is long-polled (`report(after=…)` answers when it has measured again), so a new
report reaches the env worker within milliseconds without busy polling. A learner that does not
answer is marked down and its agents are not selectable until it reports again (DESIGN.md §4).
When `service.metrics_port` is set the selector also serves the Prometheus endpoint.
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
from avtd_dist.service.env_core import learner_groups
from avtd_dist.service.scoreboard import ScoreBoard
from avtd_dist.service.timeline import resolve

POLL_WAIT_S = 1.0
DOWN_AFTER_S = 10.0  # A poll unanswered this long: the learner is taken as down.
REPUSH_S = 1.0  # The scores go to the env worker at least this often (a restarted worker gets them).
OPS_EVERY_S = 2.0  # Operator metrics (updates, rate-limiter waits, env steps) are refreshed this often.


class SelectorActor:
    def __init__(self, config: dict[str, Any], learners: list[Any], env_worker: Any) -> None:
        self.config = cfg = ExperimentConfig.from_dict(config)
        self.learners, self.env_worker = [resolve(h) for h in learners], resolve(env_worker)
        self.board = ScoreBoard(learner_groups(cfg), stale_steps=2 * cfg.avtd.validate_every)
        self.lock = threading.Lock()
        self.telemetry = self._telemetry(cfg)
        self.stopping = False
        self.thread = threading.Thread(target=self._run, name="selector", daemon=True)
        self.thread.start()

    @staticmethod
    def _telemetry(cfg: ExperimentConfig) -> Any:
        if cfg.service.metrics_port is None:
            return None
        try:
            from avtd_dist.telemetry import Telemetry
        except ImportError:  # pragma: no cover - the exporter ships with the package
            return None
        telemetry = Telemetry(cfg.agents)
        telemetry.start_http(getattr(cfg.service, "metrics_host", "127.0.0.1"), cfg.service.metrics_port)
        return telemetry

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
        self.env_worker.set_scores.remote(tag, vector)  # Fire and forget: the next push repeats it.
        if self.telemetry is not None:
            self.telemetry.set_greedy(None if greedy is None else self.config.agents[greedy])

    def _observe_ops(self) -> None:
        """Live operator numbers between evaluations; a learner that does not answer is skipped."""
        t = self.telemetry
        for j, learner in enumerate(self.learners):
            try:
                stats = ray.get(learner.stats.remote(), timeout=1.0)
            except Exception:  # noqa: BLE001 - down or busy: its numbers stay as they were.
                continue
            for i in self.board.groups[j]:
                agent = self.config.agents[i]
                t.set_learner_updates(agent, int(stats["updates"]))
                t.set_rate_limiter_wait("learner", float(stats["wait_s"]), agent=agent)
        try:
            status = ray.get(self.env_worker.status.remote(), timeout=1.0)
        except Exception:  # noqa: BLE001 - a restarting env worker: try again next round.
            return
        t.set_env_steps(int(status["env_steps"]))
        t.set_rate_limiter_wait("env_worker", float(status["wait_s"]))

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

    def stop(self) -> None:
        self.stopping = True
        self.thread.join(timeout=10)
        if self.telemetry is not None:
            self.telemetry.close()

    def pid(self) -> int:
        return os.getpid()
