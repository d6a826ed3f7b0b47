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

import numpy as np

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.pruning import NO_UPDATES, Pruner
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
        run_dir: where the pruning decisions are logged (RUN_DIR/pruning.jsonl) and, after a restart,
            read back; None: not kept.

    With `avtd.prune`, the selector also runs the pruning rule (pruning.py): once the scores of a
    prune point are complete (the board's tag reaches it), it asks each learner for its agents'
    validation TD per held-out block at that step, decides, tells the learners which agents retire
    (they save them and leave them out), and only then pushes the scores of that step, marking the
    retired agents, so a lockstep env worker takes the decision where the serial runner does.
    """

    def __init__(self, config: ExperimentConfig, learners: Sequence[Peer], env_worker: Peer, telemetry: Any = None,
                 restarts: Callable[[], dict[str, int] | None] | None = None, run_dir: str | None = None) -> None:
        self.config, self.learners, self.env_worker = config, list(learners), env_worker
        self.telemetry, self.restarts = telemetry, restarts
        # Pushes are ordered by (start time, count): a restarted selector's come after the old one's.
        self.incarnation, self.pushes = time.time_ns(), 0
        self.board = ScoreBoard(learner_groups(config), stale_steps=2 * config.avtd.validate_every,
                                lockstep=config.service.lockstep)
        self.lock = threading.Lock()
        self.stopping = False
        self.outstanding: dict[int, tuple[Call, float]] = {}  # Learner → (its poll, when it was sent).
        self.last_push = self.last_ops = 0.0
        self.run_dir = run_dir
        self.pruner = Pruner.from_config(config)
        self.retirements: dict[int, dict[str, Any]] = {}  # Retired agent → its record entry.
        if self.pruner is not None and run_dir is not None:
            self.retirements = self.pruner.load_log(rundir.read_pruning_log(run_dir), config.agents)
            self.board.retire(list(self.retirements))

    def poll_once(self) -> None:
        """Polls every learner not being polled, takes the answers that came, pushes when they changed."""
        for j, learner in enumerate(self.learners):
            if j not in self.outstanding and not self.board.ended(j):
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
        changed |= self.maybe_prune()
        if (changed or now - self.last_push > REPUSH_S) and not self.pruning_pending():
            self.push()
            self.last_push = now
        if self.telemetry is not None and now - self.last_ops > OPS_EVERY_S:
            self.observe_ops()
            self.last_ops = now

    def run(self) -> None:
        while not self.stopping:
            self.poll_once()

    def push(self) -> None:
        """The board's scores to the env worker (fire and forget: the next push repeats it), with the
        retired agents; the retirements go again to the learners that host one (a restarted learner
        would otherwise train its retired agents again)."""
        with self.lock:
            tag, vector, greedy = self.board.tag(), self.board.vector(), self.board.greedy()
            retired = dict(self.retirements)
        self.pushes += 1  # Numbered, as calls may overtake each other.
        self.env_worker.call("set_scores", tag, vector, (self.incarnation, self.pushes), retired)
        if retired:
            for j, learner in enumerate(self.learners):
                if not self.board.ended(j) and any(i in retired for i in self.board.groups[j]):
                    learner.call("retire", sorted(retired))
        if self.telemetry is not None:
            self.telemetry.set_greedy(None if greedy is None else self.config.agents[greedy])

    # ----------------------------------------------------------------- pruning
    def maybe_prune(self) -> bool:
        """Runs the rule at every prune point the scores have reached and it has not decided yet; True if
        it decided one (the board changed)."""
        if self.pruner is None:
            return False
        with self.lock:
            tag = self.board.tag()
        decided = False
        for point in self.pruner.points:
            if point <= tag and self.pruner.due(point):
                if not self.prune(point):
                    break  # A learner could not answer yet: again at the next poll.
                decided = True
        return decided

    def pruning_pending(self) -> bool:
        """A prune point the scores have reached is still undecided: its scores are not pushed yet."""
        if self.pruner is None:
            return False
        with self.lock:
            tag = self.board.tag()
        return any(point <= tag and self.pruner.due(point) for point in self.pruner.points)

    def prune(self, point: int) -> bool:
        """The rule at `point` (class docstring); False if a learner did not give its data."""
        assert self.pruner is not None
        data = {}
        for j, learner in enumerate(self.learners):
            if self.board.ended(j):
                continue
            try:
                answer = learner.call("prune_blocks", point, POLL_WAIT_S).result(POLL_WAIT_S + DOWN_AFTER_S)
            except PeerDown:
                return False
            if answer is None:
                return False
            data[j] = answer
        blocks = {int(i): np.asarray(b, np.float64) for d in data.values() for i, b in zip(d["indices"], d["blocks"])
                  if int(i) not in self.retirements}
        with self.lock:
            greedy = self.board.greedy()
        ready = all(d["ready"] for d in data.values())
        decision = self.pruner.decide(point, blocks, [] if greedy is None else [greedy], None if ready else NO_UPDATES)
        names = self.config.agents
        for a in decision.retired:
            d = next(d for d in data.values() if a in d["indices"])
            self.retirements[a] = decision.record(names, a, int(d["updates"]), int(d["resets"][d["indices"].index(a)]))
        for j, d in data.items():
            hosted = [a for a in decision.retired if a in d["indices"]]
            if hosted:
                try:
                    self.learners[j].call("retire", hosted).result(POLL_WAIT_S + DOWN_AFTER_S)
                except PeerDown:
                    pass  # Restarting: the next push sends the retirements again.
        with self.lock:
            self.board.retire(decision.retired)
        if self.run_dir is not None:
            rundir.write_pruning_log(self.run_dir, self.pruner.log_lines(names, self.retirements))
        return True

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
            if self.board.ended(j):
                continue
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
                    "greedy": None if greedy is None else self.config.agents[greedy],
                    "retired": sorted(self.retirements),
                    "ended": [j for j in range(len(self.learners)) if self.board.ended(j)]}
