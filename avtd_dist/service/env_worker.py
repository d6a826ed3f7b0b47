"""EnvWorker: env steps, the ε-rule, the episode schedule, local actor copies (a thin adapter over EnvCore).

Its thread steps the environment, sends numbered records to the replay (re-sending whatever is
not acknowledged), syncs the actors' weights every `weight_sync_every` steps and waits while the
rate limiter says so. In lockstep (tolerance 0, sync every step) it also waits, after every step,
for every learner to finish that step and, when scores are due, for the selector's scores of it:
the serial runner's order of events.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Any

import ray
from ray.exceptions import GetTimeoutError, RayActorError

from avtd_dist.algorithm import Schedule
from avtd_dist.config import ExperimentConfig
from avtd_dist.runtime import configure_torch, torch_settings
from avtd_dist.service.env_core import EnvCore
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.scoreboard import PushOrder
from avtd_dist.service.timeline import resolve

RPC_ERRORS = (RayActorError, GetTimeoutError)
DOWN_RETRY_S = 2.0  # A learner that did not answer is asked again after this long.
LEARNER_TIMEOUT_S = 30.0  # A learner this long silent is taken as down (restarting) for now.
SCORES_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 120.0  # How long `stop` waits for the stepping thread to end.


class EnvWorker:
    def __init__(self, config: dict[str, Any], replay: Any, learners: list[Any]) -> None:
        self.config = cfg = ExperimentConfig.from_dict(config)
        configure_torch(1, cfg.matmul_precision)
        self.replay, self.learners = resolve(replay), [resolve(h) for h in learners]
        self.core = EnvCore(cfg, ray.get(self.replay.worker_state.remote()))
        self.limiter = RateLimiter.from_config(cfg)
        self.schedule = Schedule(cfg)
        self.lockstep = cfg.service.tolerance == 0 and cfg.service.weight_sync_every == 1
        n = len(learners)
        self.updates, self.steps_done, self.retry_at = [0] * n, [0] * n, [0.0] * n
        self.cond = threading.Condition()
        self.pending_scores: tuple[int, list[float]] | None = None
        self.score_order = PushOrder()  # The newest push taken (set_scores).
        self.stopping, self.finished = False, False
        self.error: str | None = None
        self.wait_time = 0.0  # Seconds blocked on learners (the rate limiter).
        self.thread = threading.Thread(target=self._run, name="env-worker", daemon=True)
        self.thread.start()

    # ----------------------------------------------------------------- talking to the others
    def _flush(self) -> None:
        """Sends every unacknowledged record until the replay has acknowledged them all."""
        while True:
            seq, chunk, events = self.core.chunk()
            if not len(chunk["split"]) and not events:
                return
            try:
                ack = ray.get(self.replay.insert.remote(seq, chunk, events), timeout=120)
            except RPC_ERRORS:
                time.sleep(0.5)  # The replay is restarting; the same records go again.
                continue
            self.core.resend.ack(ack)
            if ack >= self.core.resend.next_seq and not self.core.resend.events:
                return

    def _live(self) -> list[int]:
        now = time.monotonic()
        return [j for j in range(len(self.learners)) if self.retry_at[j] <= now]

    def _sync(self, js: list[int], min_steps: int = 0, min_updates: list[int] | None = None,
              weights: bool = False, wait_s: float = 0.0) -> None:
        refs = {j: self.learners[j].sync.remote(min_steps, (min_updates or [0] * len(self.learners))[j], weights,
                                                wait_s) for j in js}
        deadline = time.monotonic() + wait_s + LEARNER_TIMEOUT_S
        for j, ref in refs.items():
            try:
                info = ray.get(ref, timeout=max(0.1, deadline - time.monotonic()))
            except RPC_ERRORS:
                self.retry_at[j] = time.monotonic() + DOWN_RETRY_S  # Not live: not waited for until it answers.
                continue
            self.updates[j], self.steps_done[j] = info["updates"], info["steps_done"]
            if weights:
                self.core.bank.load(j, info["weights"], info["updates"])

    def _rate_limit(self) -> None:
        """Blocks while a live learner is more than `tolerance` updates behind (the limiter's env side)."""
        t = time.perf_counter()
        while not self.stopping:
            live = self._live()
            n = self.core.train_inserted
            if not self.limiter.env_must_wait(n, [self.updates[j] for j in live]):
                break
            self._flush()
            need = max(0, self.limiter.target(n) - self.limiter.tolerance)
            lagging = [j for j in live if self.updates[j] < need]
            self._sync(lagging, min_updates=[need] * len(self.learners), wait_s=1.0)
        self.wait_time += time.perf_counter() - t

    def set_scores(self, tag: int, scores: list[float], order: tuple[int, int] | None = None) -> None:
        """The selector's scores (NaN: not to be chosen), tagged with the step they were measured at.

        `order` is (selector incarnation, push number). This actor runs calls concurrently, so pushes
        can arrive out of order; an older one (a partial board from before the last report) must not
        replace a newer one, or the env worker would act on scores the serial runner never had.
        """
        with self.cond:
            if not self.score_order.accept(order):
                return
            self.pending_scores = (tag, scores)
            self.cond.notify_all()

    def _apply_scores(self, wait_for: int | None = None) -> None:
        with self.cond:
            if wait_for is not None:
                ok = self.cond.wait_for(lambda: self.pending_scores is not None and self.pending_scores[0] >= wait_for
                                        or self.stopping, timeout=SCORES_TIMEOUT_S)
                if not ok:
                    print(f"env worker: no scores for step {wait_for} after {SCORES_TIMEOUT_S:.0f}s; going on")
            if self.pending_scores is not None:
                self.core.set_scores(*self.pending_scores)
                self.pending_scores = None

    def _await_step(self, s: int) -> None:
        """Lockstep: every live learner done with step s, then, when due, the selector's scores of s."""
        core = self.core
        self._sync(self._live(), min_steps=s, weights=True, wait_s=LEARNER_TIMEOUT_S)
        if self.schedule.scores_due(s, core.train_inserted, core.heldout_inserted):
            self._apply_scores(wait_for=s)

    def _send_eval(self, s: int) -> None:
        """Step s's evaluation point to the replay."""
        self.core.resend.add_event(s, self.core.eval_point())
        self._flush()

    # ----------------------------------------------------------------- the loop
    def _run(self) -> None:
        cfg, sv, core = self.config, self.config.service, self.core
        try:
            self._sync(self._live(), weights=True, wait_s=0.0)
            if core.eval_missing:
                # Step s's point as the loop below makes it: in lockstep once every learner is done with s
                # and has its scores (the selector pushes them again to this incarnation).
                if self.lockstep:
                    self._await_step(core.env_steps)
                else:
                    self._apply_scores()
                self._send_eval(core.env_steps)
            while core.env_steps < cfg.steps and not self.stopping:
                # Lockstep takes scores only at the steps the serial runner measures them (waiting for
                # them below); after a restart, whatever the selector last pushed until then.
                if not self.lockstep or core.score_tag == 0:
                    self._apply_scores()
                core.step()
                s = core.env_steps
                if self.lockstep:
                    # Lockstep's limiter is this wait (counted as the env worker's rate-limiter wait, with
                    # the replay flush and the weight copy it includes): every learner done with step s,
                    # then its scores.
                    t = time.perf_counter()
                    self._flush()
                    self._await_step(s)
                    self.wait_time += time.perf_counter() - t
                else:
                    if s % sv.weight_sync_every == 0:
                        self._sync(self._live(), weights=True)
                    if core.resend.unsent >= sv.chunk_size:
                        self._flush()
                    self._rate_limit()
                if self.schedule.eval_due(s):
                    self._send_eval(s)
            self._flush()
            self.finished = core.env_steps >= cfg.steps
        except Exception as e:  # noqa: BLE001 - die loudly so Ray restarts the worker from the replay's state.
            traceback.print_exc()
            self.error = repr(e)
            os._exit(1)

    def status(self) -> dict[str, Any]:
        return {"env_steps": self.core.env_steps, "acked": self.core.resend.acked, "finished": self.finished,
                "wait_s": self.wait_time, "lockstep": self.lockstep, "error": self.error,
                "weight_versions": list(self.core.bank.versions)}

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> dict[str, Any]:
        """Stops stepping; everything taken so far is in the replay when this returns.

        Raises RuntimeError if the stepping thread is still running after `timeout_s` (an env step
        or a replay insert that does not return): flushing beside it could send its records twice or
        out of order, so nothing is flushed, and a later `stop` can try again.
        """
        self.stopping = True
        with self.cond:
            self.cond.notify_all()
        self.thread.join(timeout=timeout_s)
        if self.thread.is_alive():
            raise RuntimeError(
                f"env worker: the stepping thread did not stop within {timeout_s:g} s (an env step or a replay "
                f"insert does not return); the replay has acknowledged {self.core.resend.acked} records of "
                f"{self.core.env_steps} steps taken, and the rest stay unflushed until a later stop")
        self._flush()
        return self.status()

    def torch_settings(self) -> dict[str, Any]:
        return torch_settings()

    def pid(self) -> int:
        return os.getpid()
