"""The env worker's protocol, without Ray: stepping, the resend to the replay, weight syncs, rate limiting.

`EnvLoop.run` steps the environment (EnvCore: the ε-rule, the schedule, local actor copies), sends
numbered records to the replay and re-sends whatever is not acknowledged, syncs the actors'
weights every `weight_sync_every` steps and waits while the rate limiter says so. In lockstep
(tolerance 0, sync every step) it also waits, after every step, for every learner to finish that
step and, when scores are due, for the selector's scores of it: the serial runner's order of events.

Its peers (service.peers) are the replay (`insert`) and the learners (`sync`); the selector
pushes scores through `set_scores`. A peer that does not answer is retried: the replay's records
go again. A silent learner (restarting from its checkpoint) is not waited for until it answers,
except in lockstep: there the env worker waits for it to come back and catch up to the step, so the
run goes on as if it had never stopped. Every insert carries the worker's random streams after its
last record (EnvCore.streams), which the replay keeps for a restarted worker.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from avtd_dist.algorithm import Schedule
from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.service.env_core import EnvCore
from avtd_dist.service.peers import Peer, PeerDown
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.scoreboard import PushOrder

DOWN_RETRY_S = 2.0  # A learner that did not answer is asked again after this long.
LOCKSTEP_DOWN_S = 600.0  # Lockstep waits this long for a restarting learner before it goes on without it.
LEARNER_TIMEOUT_S = 30.0  # A learner this long silent is taken as down (restarting) for now.
SCORES_TIMEOUT_S = LOCKSTEP_DOWN_S  # Lockstep waits as long for scores (a restarting selector or learner).
INSERT_TIMEOUT_S = 120.0
REPLAY_RETRY_S = 0.5


class EnvLoop:
    """Args:
        config: the experiment.
        core: the env worker's state (built from the replay's worker_state()).
        replay: the replay peer (`insert(seq, chunk, events) -> ack`).
        learners: one peer per learner (`sync(min_steps, min_updates, weights, wait_s) -> info`).
        sleep: how to wait before a retry (tests pass a no-op).
    """

    def __init__(self, config: ExperimentConfig, core: EnvCore, replay: Peer, learners: Sequence[Peer],
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.config, self.core, self.replay, self.learners = config, core, replay, list(learners)
        self.sleep = sleep
        self.limiter = RateLimiter.from_config(config)
        self.schedule = Schedule(config)
        self.lockstep = config.service.lockstep
        n = len(self.learners)
        self.groups = learner_groups(config)
        self.updates, self.steps_done, self.retry_at = [0] * n, [0] * n, [0.0] * n
        self.cond = threading.Condition()
        self.pending_scores: tuple[int, list[float], dict[int, Any]] | None = None
        self.score_order = PushOrder()  # The newest push taken (set_scores).
        self.stopping, self.finished = False, False
        self.wait_time = 0.0  # Seconds blocked on learners (the rate limiter).

    # ----------------------------------------------------------------- talking to the others
    def flush(self) -> None:
        """Sends every unacknowledged record until the replay has acknowledged them all."""
        while True:
            seq, chunk, events = self.core.chunk()
            if not len(chunk["split"]) and not events:
                return
            try:
                ack = self.replay.call("insert", seq, chunk, events, self.core.streams()).result(INSERT_TIMEOUT_S)
            except PeerDown:
                self.sleep(REPLAY_RETRY_S)  # The replay is restarting; the same records go again.
                continue
            self.core.resend.ack(ack)
            if ack >= self.core.resend.next_seq and not self.core.resend.events:
                return

    def live(self) -> list[int]:
        """The learners currently waited for (those that answered, or whose retry time has come; never one
        whose agents pruning all retired)."""
        now = time.monotonic()
        retired = self.core.retired
        return [j for j in range(len(self.learners)) if self.retry_at[j] <= now
                and not all(i in retired for i in self.groups[j])]

    def sync(self, js: list[int], min_steps: int = 0, min_updates: int = 0, weights: bool = False,
             wait_s: float = 0.0) -> None:
        """Asks learners `js` for their progress (and actor weights), once they have done `min_steps`
        steps and `min_updates` updates or `wait_s` passed; a learner that does not answer is down."""
        calls = {j: self.learners[j].call("sync", min_steps, min_updates, weights, wait_s) for j in js}
        deadline = time.monotonic() + wait_s + LEARNER_TIMEOUT_S
        for j, call in calls.items():
            try:
                info = call.result(max(0.1, deadline - time.monotonic()))
            except PeerDown:
                self.retry_at[j] = time.monotonic() + DOWN_RETRY_S  # Not live: not waited for until it answers.
                continue
            self.updates[j], self.steps_done[j] = info["updates"], info["steps_done"]
            if weights:
                self.core.bank.load(j, info["weights"], info["updates"], info.get("indices"))

    def rate_limit(self) -> None:
        """Blocks while a live learner is more than `tolerance` updates behind (the limiter's env side)."""
        t = time.perf_counter()
        while not self.stopping:
            live = self.live()
            n = self.core.train_inserted
            if not self.limiter.env_must_wait(n, [self.updates[j] for j in live]):
                break
            self.flush()
            need = max(0, self.limiter.target(n) - self.limiter.tolerance)
            self.sync([j for j in live if self.updates[j] < need], min_updates=need, wait_s=1.0)
        self.wait_time += time.perf_counter() - t

    def set_scores(self, tag: int, scores: list[float], order: tuple[int, int] | None = None,
                   retired: dict[int, Any] | None = None) -> None:
        """The selector's scores (NaN: not to be chosen), tagged with the step they were measured at, and
        the agents pruning retired (agent → its record entry).

        `order` is (selector incarnation, push number). Pushes can arrive out of order; an older one
        (a partial board from before the last report) must not replace a newer one, or the env worker
        would act on scores the serial runner never had.
        """
        with self.cond:
            if not self.score_order.accept(order):
                return
            self.pending_scores = (tag, scores, dict(retired or {}))
            self.cond.notify_all()

    def apply_scores(self, wait_for: int | None = None) -> None:
        """Takes the latest pushed scores, first waiting (up to SCORES_TIMEOUT_S) for those of step `wait_for`."""
        with self.cond:
            if wait_for is not None:
                ok = self.cond.wait_for(lambda: self.pending_scores is not None and self.pending_scores[0] >= wait_for
                                        or self.stopping, timeout=SCORES_TIMEOUT_S)
                if not ok:
                    print(f"env worker: no scores for step {wait_for} after {SCORES_TIMEOUT_S:.0f}s; going on")
            if self.pending_scores is not None:
                self.core.set_scores(*self.pending_scores)
                self.pending_scores = None

    def await_step(self, s: int) -> None:
        """Lockstep: every learner done with step s (with its weights of s), then, when due, the
        selector's scores of s. A learner that is down is waited for (up to LOCKSTEP_DOWN_S): it is
        restarting from its checkpoint and will redo the steps since then exactly."""
        core = self.core
        self.sync(self.live(), min_steps=s, weights=True, wait_s=LEARNER_TIMEOUT_S)
        since = time.monotonic()
        while not self.stopping:
            with self.cond:  # Retired agents, those of scores pushed but not yet taken included.
                retired = {*core.retired, *(int(a) for a in (self.pending_scores or (0, [], {}))[2])}
            behind = [j for j in range(len(self.learners)) if self.steps_done[j] < s
                      and not all(i in retired for i in self.groups[j])]
            if not behind:
                break
            if time.monotonic() - since > LOCKSTEP_DOWN_S:
                print(f"env worker: learner(s) {behind} not back at step {s} after {LOCKSTEP_DOWN_S:.0f}s; "
                      "going on without them (the run's later course may differ)")
                break
            now = time.monotonic()
            ready = [j for j in behind if self.retry_at[j] <= now]
            if not ready:
                self.sleep(max(0.05, min(self.retry_at[j] for j in behind) - now))
                continue
            self.sync(ready, min_steps=s, weights=True, wait_s=LEARNER_TIMEOUT_S)
        if self.schedule.scores_due(s, core.train_inserted, core.heldout_inserted):
            self.apply_scores(wait_for=s)

    def send_eval(self, s: int) -> None:
        """Step s's evaluation point to the replay."""
        self.core.resend.add_event(s, self.core.eval_point())
        self.flush()

    # ----------------------------------------------------------------- the loop
    def run(self) -> None:
        """Steps to the budget (or until `stopping`), then flushes."""
        cfg, sv, core = self.config, self.config.service, self.core
        if self.lockstep and core.env_steps > 0:
            # A restarted worker, in lockstep: every learner's weights of the step reached, the scores
            # of that step when due there (the selector pushes them again to this incarnation), and
            # else those the previous incarnation acted on, before the next step.
            self.await_step(core.env_steps)
            if core.restored_score_tag > core.score_tag:
                self.apply_scores(wait_for=core.restored_score_tag)
        else:
            self.sync(self.live(), weights=True, wait_s=0.0)
        if core.eval_missing:
            # Step s's point as the loop below makes it (in lockstep once every learner is done with s
            # and has its scores, as above).
            if not self.lockstep:
                self.apply_scores()
            self.send_eval(core.env_steps)
        while core.env_steps < cfg.steps and not self.stopping:
            # Lockstep takes scores only at the steps the serial runner measures them (waiting for
            # them below); after a restart, whatever the selector last pushed until then.
            if not self.lockstep or core.score_tag == 0:
                self.apply_scores()
            core.step()
            s = core.env_steps
            if self.lockstep:
                # Lockstep's limiter is this wait (counted as the env worker's rate-limiter wait, with
                # the replay flush and the weight copy it includes): every learner done with step s,
                # then its scores.
                t = time.perf_counter()
                self.flush()
                self.await_step(s)
                self.wait_time += time.perf_counter() - t
            else:
                if s % sv.weight_sync_every == 0:
                    self.sync(self.live(), weights=True)
                if core.resend.unsent >= sv.chunk_size:
                    self.flush()
                self.rate_limit()
            if self.schedule.eval_due(s):
                self.send_eval(s)
        self.flush()
        self.finished = core.env_steps >= cfg.steps

    def stop(self) -> None:
        """Asks `run` to return after the step it is in."""
        self.stopping = True
        with self.cond:
            self.cond.notify_all()

    def status(self) -> dict[str, Any]:
        return {"env_steps": self.core.env_steps, "acked": self.core.resend.acked, "finished": self.finished,
                "wait_s": self.wait_time, "lockstep": self.lockstep,
                "weight_versions": list(self.core.bank.versions)}
