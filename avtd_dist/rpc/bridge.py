"""The external-environment bridge: Algorithm 1's replay, learners and selector, driven by a remote env.

The bridge stands where the serial runner's Collector stands. It is built over a SerialRunner
(its buffers, learners, selector, schedule, random streams, evaluation, metrics log and
checkpoints), so a client that follows BeginEpisode → Act → SendTransitions step by step, and
resets each episode with the seed it is given, produces the same data and the same updates as
`avtd-dist train` (tests/rpc/test_rpc_parity.py). One worker thread runs the learners; the rate
limiter (Reverb's SampleToInsertRatio; docs/architecture.md) holds back Act, BeginEpisode and every
transition while a learner is more than `tolerance` updates behind UTD × (train transitions −
warm-up); with tolerance 0 each env step waits until its updates, resets, scores and
evaluation are done, exactly as in the serial loop. With tolerance > 0 the worker still processes
step s as the serial loop would at step s (SerialRunner.process with the data counts at s). What it reads live may
already include later data: the buffers (updates and diagnostics sample them, and update_scores
checks their sizes), the selection fractions and the NaN count.

Checkpoints (periodic, Checkpoint, Stop) are written when the learners have processed every
transition received, whether or not episodes are open: once a periodic one is due, new data waits
until the learners catch up. A resume does not know the episodes that were open: their transitions
so far stay in the buffers (each is a whole transition; the learners need no whole episodes), a
call that names one gets FAILED_PRECONDITION, and the client begins a new episode, which continues
the schedule. An abandoned episode (a client that went away) blocks no checkpoint; it holds one of
the `max_open_episodes` slots until it has seen no call for `episode_idle_s`, and only then may a
new episode take its place (a live episode is never evicted: BeginEpisode is refused instead).
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from concurrent.futures import Future

import numpy as np

from avtd_dist.algorithm import Counts
from avtd_dist.collector import episode_seed
from avtd_dist.rpc.batcher import ActBatcher
from avtd_dist.rpc.codecs import BadMessage, echo
from avtd_dist.runners.serial import SerialRunner


class Precondition(Exception):
    """A request that is well formed but not allowed now: gRPC FAILED_PRECONDITION, field named."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class Exhausted(Exception):
    """A limit of the server is reached (gRPC RESOURCE_EXHAUSTED, the limit named)."""


class Unavailable(Exception):
    """The bridge cannot serve the request now (learners failed, stopping, or still lagging)."""


@dataclasses.dataclass
class OpenEpisode:
    split: str
    seen: float = dataclasses.field(default_factory=time.monotonic)  # The last call that named it.
    next_step: int = 0  # The step index the next transition must carry.
    # Act at `next_step`: (step, agent the ε-rule chose, warm-up random, the action's future). A retry
    # waits on the same future (a timed-out wait leaves it running); one that failed is submitted again
    # with the same agent, so the ε-rule chooses once per step.
    act: tuple[int, int, bool, Future] | None = None


@dataclasses.dataclass
class StepData:
    """One decoded, validated transition."""

    episode: int
    step: int
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool


class Bridge:
    """Serves one experiment to external environments.

    Args:
        runner: a SerialRunner (fresh, or after load_checkpoint) whose components the bridge drives.
        tolerance: rate-limiter slack in updates (0: lockstep, Algorithm 1 exactly).
        max_batch, max_wait_s: the Act batching queue.
        max_open_episodes: episodes begun and not ended at once; beyond it BeginEpisode is refused
            (RESOURCE_EXHAUSTED) unless an open episode has seen no call for `episode_idle_s` (abandoned:
            the oldest such one is closed to make room).
        episode_idle_s: how long an open episode may go without a call before it counts as abandoned.
    """

    def __init__(self, runner: SerialRunner, tolerance: int = 0, max_batch: int = 64, max_wait_s: float = 0.002,
                 max_open_episodes: int = 256, episode_idle_s: float = 600.0) -> None:
        self.runner, self.config, self.tolerance = runner, runner.config, tolerance
        self.max_open_episodes, self.episode_idle_s = max_open_episodes, episode_idle_s
        self.cond = threading.Condition()
        self.insert_lock = threading.Lock()  # One transition batch at a time: check and insert are atomic.
        self.model_lock = threading.Lock()  # Forward passes never interleave with an update or a reset.
        self.env_steps = self.processed = runner.env_steps
        self.finished = dict(runner.episodes)  # Episodes ended, per split, among the steps received.
        # The data counts after each step received and not yet processed: the worker processes step s
        # with the counts at s (SerialRunner.process).
        self.counts: collections.deque[Counts] = collections.deque()
        self.episodes: collections.OrderedDict[int, OpenEpisode] = collections.OrderedDict()
        self.error: str | None = None
        self.stopping = False
        self.checkpoint_path: str | None = None
        self.batcher = ActBatcher(self._forward, max_batch, max_wait_s)
        self.worker = threading.Thread(target=self._work, name="avtd-learners", daemon=True)
        self.worker.start()

    # ----------------------------------------------------------------- helpers
    @property
    def done(self) -> bool:
        return self.env_steps >= self.config.steps

    def _forward(self, agent: int, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        learner, m = self.runner.slots[agent]
        with self.model_lock:
            return learner.group.act(m, obs, deterministic, None if deterministic else self.runner.act_generator)

    def _lagging(self) -> bool:
        schedule = self.runner.algorithm.schedule
        if schedule.checkpoint_due(self.env_steps, self.runner.next_checkpoint) and self.processed < self.env_steps:
            return True  # A periodic checkpoint is due: it needs the learners caught up (any tolerance).
        if self.tolerance == 0:
            return self.processed < self.env_steps
        due = schedule.updates_due(self.runner.train.inserted)
        return due - min(lr.updates for lr in self.runner.learners) > self.tolerance

    def _serviceable(self) -> None:
        if self.error is not None:
            raise Unavailable(f"learners stopped: {self.error}")
        if self.stopping:
            raise Unavailable("the server is stopping")

    def _wait_learners(self, timeout: float | None) -> None:
        """Waits (holding self.cond) until the learners are within tolerance."""
        if not self.cond.wait_for(lambda: not self._lagging() or self.error is not None or self.stopping, timeout):
            raise Unavailable(f"learners are {self.env_steps - self.processed} env steps behind; retry")
        self._serviceable()

    def _open(self, episode_id: int) -> OpenEpisode:
        ep = self.episodes.get(episode_id)
        if ep is None:
            raise Precondition("episode_id", f"{episode_id} is not an open episode (call BeginEpisode; "
                                             f"open: {list(self.episodes)[:8]})")
        ep.seen = time.monotonic()
        return ep

    def _current(self, episode_id: int, step: int) -> OpenEpisode:
        ep = self._open(episode_id)
        if step != ep.next_step:
            raise Precondition("step", f"episode {episode_id} is at step {ep.next_step}; got {step}")
        return ep

    def _check_budget(self, n: int) -> None:
        if self.env_steps + n > self.config.steps:
            raise Precondition("steps", f"the budget of {self.config.steps} env steps is reached "
                                        f"({self.env_steps} taken)")

    # ----------------------------------------------------------------- the data stream
    def begin_episode(self, timeout: float | None = None) -> tuple[int, str, int]:
        """Starts the next episode of the schedule: (episode id, split, reset seed)."""
        with self.cond:
            self._serviceable()
            self._wait_learners(timeout)
            self._check_budget(1)
            if len(self.episodes) >= self.max_open_episodes:
                now = time.monotonic()
                idle = [e for e, ep in self.episodes.items() if now - ep.seen > self.episode_idle_s]
                if not idle:
                    raise Exhausted(f"max_open_episodes: {len(self.episodes)} episodes are open, the limit "
                                    f"(--max-open-episodes); end one, or wait for an abandoned one to go idle for "
                                    f"{self.episode_idle_s:g} s")
                del self.episodes[idle[0]]  # The oldest abandoned one (no call for episode_idle_s).
            episode, split = self.runner.collector.schedule.next_episode()
            self.episodes[episode] = OpenEpisode(split)
            return episode, split, episode_seed(self.config.seed, episode)

    def act(self, episode_id: int, step: int, obs: np.ndarray,
            timeout: float | None = None) -> tuple[np.ndarray, int, str, bool]:
        """The action for step `step` of an open episode: (action, agent, split, warm-up random)."""
        with self.cond:
            self._serviceable()
            ep = self._current(episode_id, step)
            if ep.act is None or ep.act[0] != step:  # Not a retry: wait for the learners, then choose.
                self._wait_learners(timeout)
                ep = self._current(episode_id, step)
                self._check_budget(1)
                if ep.act is None or ep.act[0] != step:
                    agent = self.runner.selector.choose()
                    if len(self.runner.train) < self.config.warmup:
                        fut: Future = Future()
                        fut.set_result(self.runner.collector.random_action())
                        ep.act = (step, agent, True, fut)
                    else:
                        ep.act = (step, agent, False, self.batcher.submit(obs, agent, False))
            _, agent, random, fut = ep.act
            if fut.done() and fut.exception() is not None:  # The forward pass failed: compute it again.
                fut = self.batcher.submit(obs, agent, False)
                ep.act = (step, agent, random, fut)
            split = ep.split
        return fut.result(timeout), agent, split, random

    def act_eval(self, obs: np.ndarray, agent_name: str, timeout: float | None = None) -> tuple[np.ndarray, int]:
        """The deterministic action of `agent_name` ('' = the selected agent); not part of the data stream."""
        self._serviceable()
        names = list(self.config.agents)
        if agent_name and agent_name not in names:
            raise BadMessage("agent", f"unknown agent {echo(agent_name)}; agents: {', '.join(names)}")
        greedy = self.runner.selector.greedy
        agent = names.index(agent_name) if agent_name else (0 if greedy is None else greedy)
        return self.batcher(obs, agent, True, timeout), agent

    def add(self, steps: list[StepData], timeout: float | None = None) -> int:
        """Inserts a batch of validated transitions, all or nothing; returns how many.

        The batch is checked whole, then waits (up to `timeout`) for the learners; that is the only
        wait that may give up, and nothing is inserted before it ends. Once the first transition is
        in, the rest follow as the learners process each one (with tolerance 0, one by one), whatever
        the deadline: a client whose deadline passed finds, on resending, either FAILED_PRECONDITION
        naming the step after the batch (it went in whole) or acceptance (none of it had gone in).
        Only a learner failure can stop a batch part way; its error says how many went in.
        """
        with self.insert_lock, self.cond:
            self._serviceable()
            self._check_budget(len(steps))
            held: dict[int, OpenEpisode] = {}  # Held: an eviction during the batch cannot split it.
            expected: dict[int, int] = {}
            ended: set[int] = set()
            for i, s in enumerate(steps):  # Check the whole batch before inserting any of it.
                if s.episode in ended:
                    raise Precondition(f"transitions[{i}].episode_id",
                                       f"episode {s.episode} ended earlier in this batch")
                if s.episode in expected:
                    nxt = expected[s.episode]
                elif s.episode in self.episodes:
                    held[s.episode] = self.episodes[s.episode]
                    nxt = held[s.episode].next_step
                else:
                    raise Precondition(f"transitions[{i}].episode_id", f"{s.episode} is not an open episode "
                                                                        "(call BeginEpisode)")
                if s.step != nxt:
                    raise Precondition(f"transitions[{i}].step",
                                       f"episode {s.episode} expects step {nxt}; got {s.step}")
                expected[s.episode] = s.step + 1
                if s.terminated or s.truncated:
                    ended.add(s.episode)
            self._wait_learners(timeout)
            for i, s in enumerate(steps):
                if i:  # Committed: wait as long as the learners take, unless they fail.
                    self.cond.wait_for(lambda: not self._lagging() or self.error is not None)
                    if self.error is not None:
                        raise Unavailable(f"learners stopped: {self.error}; {i} of the batch's {len(steps)} "
                                          "transitions were inserted")
                self._insert(s, held[s.episode])
        return len(steps)

    def _insert(self, s: StepData, ep: OpenEpisode) -> None:
        runner = self.runner
        buffer = runner.train if ep.split == "train" else runner.heldout
        buffer.add(s.obs, s.action, s.reward, s.next_obs, s.terminated, s.truncated, s.episode)
        ep.next_step += 1
        self.env_steps += 1
        if s.terminated or s.truncated:
            self.finished[ep.split] += 1
            self.episodes.pop(s.episode, None)
        self.counts.append(Counts(self.env_steps, runner.train.inserted, runner.heldout.inserted,
                                  self.finished["train"], self.finished["heldout"]))
        self.cond.notify_all()

    # ----------------------------------------------------------------- the learners' thread
    def _work(self) -> None:
        runner, schedule = self.runner, self.runner.algorithm.schedule
        try:
            while True:
                with self.cond:
                    self.cond.wait_for(lambda: self.processed < self.env_steps or self.stopping)
                    if self.processed >= self.env_steps:
                        return
                    counts = self.counts.popleft()  # Step processed + 1, with the counts at it.
                with self.model_lock:
                    runner.process(counts)  # Algorithm 1's work after the step, as the serial loop does it.
                with self.cond:
                    s = self.processed = counts.env_steps
                    # Periodic checkpoints once the learners are caught up (_lagging holds new data for them);
                    # open episodes do not block them (see the module docstring for their fate on resume).
                    due = schedule.checkpoint_due(s, runner.next_checkpoint)
                    if s == self.config.steps or (due and self.processed == self.env_steps):
                        self._save_locked()
                        if due:
                            runner.next_checkpoint = schedule.next_checkpoint(s)
                    self.cond.notify_all()
        except Exception as e:  # noqa: BLE001 - reported through Status and every later call
            with self.cond:
                self.error = f"{type(e).__name__}: {e}"
                self.cond.notify_all()

    def _save_locked(self) -> str:
        with self.model_lock:
            self.checkpoint_path = str(self.runner.save_checkpoint())
        return self.checkpoint_path

    # ----------------------------------------------------------------- control
    def checkpoint(self, timeout: float | None = None) -> tuple[str, int]:
        """Writes a checkpoint once the learners have caught up (open episodes restart on resume)."""
        with self.insert_lock, self.cond:
            if not self.cond.wait_for(lambda: self.processed >= self.env_steps or self.error is not None, timeout):
                raise Unavailable("learners did not catch up in time for a checkpoint")
            if self.error is not None:
                raise Unavailable(f"learners stopped: {self.error}")
            return self._save_locked(), self.env_steps

    def stop(self, checkpoint: bool = True, timeout: float | None = 60.0) -> tuple[str, int]:
        """Lets the learners finish the steps received, writes a checkpoint, and ends the worker."""
        with self.insert_lock, self.cond:
            self.stopping = True
            self.cond.notify_all()
        self.worker.join(timeout)
        self.batcher.close()
        path = ""
        with self.cond:
            if checkpoint and self.error is None:
                path = self._save_locked()
            return path, self.env_steps

    def status(self) -> dict:
        """Counts of the steps received; agents' `valid_td` is the selector's score under config.avtd.selection."""
        runner = self.runner
        with self.cond:
            updates = [runner.slots[a][0].updates for a in range(len(runner.slots))]
            scores = runner.selector.scores
            greedy = runner.selector.greedy
            fracs = runner.selector.selected_fractions()
            last_return = runner.last_eval.get("eval_return")  # 0.0 is a return; None: no evaluation yet.
            return {
                "env_steps": self.env_steps, "train_transitions": runner.train.inserted,
                "heldout_transitions": runner.heldout.inserted, "train_episodes": self.finished["train"],
                "heldout_episodes": self.finished["heldout"],
                "greedy_agent": "" if greedy is None else self.config.agents[greedy],
                "agents": [{"name": n, "valid_td": float("nan") if scores is None else float(scores[a]),
                            "updates": updates[a], "selected_frac": fracs[n], "greedy": a == greedy}
                           for a, n in enumerate(self.config.agents)],
                "learner": {"alive": self.worker.is_alive(), "min_updates": min(updates),
                            "updates_due": runner.algorithm.schedule.updates_due(runner.train.inserted),
                            "pending_steps": self.env_steps - self.processed, "error": self.error or ""},
                "done": self.done and self.processed >= self.env_steps, "open_episodes": len(self.episodes),
                "last_eval_return": float("nan") if last_return is None else float(last_return),
                "run_dir": str(runner.run_dir),
                "act_requests": self.batcher.requests, "act_batches": self.batcher.batches,
            }

