"""The selector's protocol, without Ray: poll the learners' scores, decide the greedy agent, push it.

Each learner is long-polled (`report(after=…)` answers when it has measured again), so a new
report reaches the env worker within milliseconds without busy polling. A learner that does not
answer is marked down and its agents are not selectable until it reports again (ScoreBoard). With a
telemetry exporter the loop also refreshes, every few seconds, the live operator numbers (learner
updates, rate-limiter waits, env steps, weight-sync lag, actor restarts).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from avtd_dist.config import ExperimentConfig
from avtd_dist.learner import learner_groups
from avtd_dist.service.peers import Call, Peer, PeerDown, wait_any
from avtd_dist.service.scoreboard import ScoreBoard

POLL_WAIT_S = 1.0
DOWN_AFTER_S = 10.0  # A poll unanswered this long: the learner is taken as down.
REPUSH_S = 1.0  # The scores go to the env worker at least this often (a restarted worker gets them).
OPS_EVERY_S = 2.0  # Operator metrics (updates, waits, env steps, lag, restarts) are refreshed this often.


class SelectorLoop:
    """Args:
        config: the experiment.
        learners: one peer per learner (`report`, `stats`).
        env_worker: the env worker's peer (`set_scores`, `status`).
        telemetry: the Prometheus exporter (telemetry.Exporter) or None.
        restarts: component → restart count, or None when unknown (the service's actor restarts).
    """

    def __init__(self, config: ExperimentConfig, learners: Sequence[Peer], env_worker: Peer, telemetry: Any = None,
                 restarts: Callable[[], dict[str, int] | None] | None = None) -> None:
        self.config, self.learners, self.env_worker = config, list(learners), env_worker
        self.telemetry, self.restarts = telemetry, restarts
        # Pushes are ordered by (start time, count): a restarted selector's come after the old one's.
        self.incarnation, self.pushes = time.time_ns(), 0
        self.board = ScoreBoard(learner_groups(config), stale_steps=2 * config.avtd.validate_every)
        self.lock = threading.Lock()
        self.stopping = False
        self.outstanding: dict[int, tuple[Call, float]] = {}  # Learner → (its poll, when it was sent).
        self.last_push = self.last_ops = 0.0

    def poll_once(self) -> None:
        """Polls every learner not being polled, takes the answers that came, pushes when they changed."""
        for j, learner in enumerate(self.learners):
            if j not in self.outstanding:
                r = self.board.reports[j]
                self.outstanding[j] = (learner.call("report", -1 if r is None else r.env_steps, POLL_WAIT_S),
                                       time.monotonic())
        ready = wait_any([c for c, _ in self.outstanding.values()], POLL_WAIT_S)
        changed = False
        for j in [j for j, (c, _) in self.outstanding.items() if c in ready]:
            call, _ = self.outstanding.pop(j)
            try:
                report = call.result(0)
            except PeerDown:
                with self.lock:
                    changed |= self.board.mark_down(j)
                time.sleep(0.2)
                continue
            with self.lock:
                changed |= self.board.offer(j, report)
        now = time.monotonic()
        for j, (_, since) in self.outstanding.items():
            if now - since > POLL_WAIT_S + DOWN_AFTER_S:
                with self.lock:
                    changed |= self.board.mark_down(j)
        if changed or now - self.last_push > REPUSH_S:
            self.push()
            self.last_push = now
        if self.telemetry is not None and now - self.last_ops > OPS_EVERY_S:
            self.observe_ops()
            self.last_ops = now

    def run(self) -> None:
        while not self.stopping:
            self.poll_once()

    def push(self) -> None:
        """The board's scores to the env worker (fire and forget: the next push repeats it)."""
        with self.lock:
            tag, vector, greedy = self.board.tag(), self.board.vector(), self.board.greedy()
        self.pushes += 1  # Numbered, as calls may overtake each other.
        self.env_worker.call("set_scores", tag, vector, (self.incarnation, self.pushes))
        if self.telemetry is not None:
            self.telemetry.set_greedy(None if greedy is None else self.config.agents[greedy])

    def observe_ops(self) -> None:
        """Live operator numbers between evaluations; a learner that does not answer is skipped."""
        t, agents = self.telemetry, self.config.agents
        self.observe_restarts()
        try:  # The env worker first: a copy's version read before its learner's count never overstates the lag.
            status = self.env_worker.call("status").result(1.0)
        except Exception:  # noqa: BLE001 - a restarting env worker: its numbers come next round.
            status = None
        updates: dict[int, int] = {}
        for j, learner in enumerate(self.learners):
            try:
                stats = learner.call("stats").result(1.0)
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

    def observe_restarts(self) -> None:
        counts = None if self.restarts is None else self.restarts()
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
