"""The serial runner: every component in one process, with the exact semantics of Algorithm 1."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avtd_dist import checkpoint, rundir
from avtd_dist.algorithm import AlgorithmStep, Counts, StepOutcome
from avtd_dist.allocator import keep_freed_memory
from avtd_dist.collector import Collector
from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.envs import env_dims, make_env
from avtd_dist.evaluation import EvalPoint, evaluate_agents, evaluated_agents, evaluation_videos, metrics_record
from avtd_dist.learner import Learner
from avtd_dist.pruning import NO_UPDATES, Decision, Pruner
from avtd_dist.replay import ReplayBuffer
from avtd_dist.runtime import configure_torch, headless_rendering
from avtd_dist.schedule import EpisodeSchedule
from avtd_dist.selection import Selector


class SerialRunner:
    """Runs one experiment in this process.

    Per environment step: choose the acting agent (ε-rule), step, insert into D or D_heldout,
    then Algorithm 1's work after the step (algorithm.AlgorithmStep): every agent's UTD critic
    updates for each new training transition past the warm-up, resets, the selection scores every
    `validate_every` steps and an evaluation every `eval_every` steps.

    Args:
        config: the experiment.
        run_dir: an existing run directory (rundir.create made it).
    """

    def __init__(self, config: ExperimentConfig, run_dir: Path) -> None:
        self.config, self.run_dir = config, Path(run_dir)
        headless_rendering()
        configure_torch(config.torch_threads or max(1, torch.get_num_threads()), config.matmul_precision)
        keep_freed_memory()  # The learners' activations stay mapped between updates (allocator.py).
        self.env = make_env(config.env, config.seed, config.env_options)
        self.eval_env = make_env(config.env, config.seed + 1, config.env_options)
        self.obs_dim, self.act_dim = env_dims(self.env)
        self.train = ReplayBuffer(self.obs_dim, self.act_dim, config.steps)
        self.heldout = ReplayBuffer(self.obs_dim, self.act_dim, config.steps)
        self.collector = Collector(self.env, EpisodeSchedule(config.avtd.heldout_every), config.seed)
        self.selector = Selector.from_config(config, np.random.default_rng([config.seed, 5]))
        self.pruner = Pruner.from_config(config)
        # Agents pruning retired → (their frozen learner, member) and their decision's record entry.
        self.retired: dict[int, tuple[Learner, int]] = {}
        self.retirements: dict[int, dict[str, Any]] = {}
        self._set_learners([Learner(config, g, self.obs_dim, self.act_dim) for g in learner_groups(config)])
        self.act_generator = torch.Generator().manual_seed(config.seed * 7 + 4)
        self.env_steps = 0
        self.episodes = {"train": 0, "heldout": 0}
        self.log = rundir.MetricsLog(self.run_dir)
        self.next_checkpoint = config.checkpoint_every or None
        self.started = time.perf_counter()  # This session's start (rates); wall time adds what came before.
        self.elapsed_before = 0.0  # Wall seconds of the sessions before a resume.
        self.last_eval: dict[str, Any] = {}
        self._stop = False
        self.stopped_by: int | None = None  # The signal that stopped the run before its budget.
        self.resumed_steps = self.resumed_updates = 0  # What a resumed run had done (for rates).

    def _set_learners(self, learners: list[Learner]) -> None:
        """The active learners; `slots[a]` is agent a's (learner, member), a retired agent's frozen one."""
        self.learners = learners
        self.slots: list[tuple[Learner, int]] = [None] * len(self.config.agents)  # type: ignore[list-item]
        for learner in learners:
            for m, i in enumerate(learner.indices):
                self.slots[i] = (learner, m)
        for a, slot in self.retired.items():
            self.slots[a] = slot
        self.algorithm = AlgorithmStep(self.config, learners)

    def _all_agents(self, scores: np.ndarray) -> np.ndarray:
        """Scores of the active agents (AlgorithmStep.agents' order) → one per agent, NaN for the retired."""
        out = np.full(len(self.config.agents), np.nan)
        out[self.algorithm.agents] = scores
        return out

    def total_updates(self) -> int:
        """Critic updates all agents have run, the retired ones' included."""
        return sum(lr.updates * len(lr.indices) for lr in self.learners) + sum(
            lr.updates for lr, _ in self.retired.values())

    # ----------------------------------------------------------------- one step of Algorithm 1
    def policy(self, agent: int, deterministic: bool):  # noqa: ANN201
        learner, m = self.slots[agent]
        return lambda obs: learner.group.act(m, obs, deterministic, self.act_generator)

    def step(self) -> None:
        """One env step with the acting agent of the ε-rule, then Algorithm 1's work after it (`process`)."""
        agent = self.selector.choose()
        warm = len(self.train) < self.config.warmup
        step = self.collector.step(agent, None if warm else self.policy(agent, deterministic=False))
        if not step.rejected:
            buffer = self.train if step.split == "train" else self.heldout
            buffer.add(step.obs, step.action, step.reward, step.next_obs, step.terminated, step.truncated,
                       step.episode)
        episodes = dict(self.episodes)
        for split, _, _ in self.collector.finished:
            episodes[split] += 1
        self.collector.finished.clear()
        self.process(Counts(self.env_steps + 1, self.train.inserted, self.heldout.inserted, episodes["train"],
                            episodes["heldout"]))

    def process(self, counts: Counts) -> StepOutcome:
        """Algorithm 1 after env step `counts.env_steps` (algorithm.AlgorithmStep): the updates due,
        resets, the selection scores and the evaluation, with the data counts of that step. The serial
        loop calls it after each step it takes; `serve` after each step a client sent."""
        self.env_steps = counts.env_steps
        self.episodes = {"train": counts.train_episodes, "heldout": counts.heldout_episodes}
        outcome = self.algorithm(counts, self.train, self.heldout)
        if outcome.scores is not None:
            self.selector.update_scores(self._all_agents(outcome.scores))
        if self.pruner is not None and self.pruner.due(counts.env_steps):
            self.prune(counts.env_steps)
        if outcome.evaluate:
            self.evaluate(counts)
        return outcome

    def update_scores(self) -> None:
        """Recomputes the selection scores on the buffers as they are (when the metric has a value)."""
        if self.algorithm.schedule.scores_measurable(self.train.inserted, self.heldout.inserted):
            metric = self.config.avtd.selection
            self.selector.update_scores(self._all_agents(np.concatenate(
                [lr.score(metric, self.train, self.heldout) for lr in self.learners])))

    # ----------------------------------------------------------------- pruning
    def prune(self, env_steps: int) -> Decision:
        """The pruning rule after env step `env_steps` (pruning.py): retires the agents it rules out."""
        assert self.pruner is not None
        blocks = {i: b for lr in self.learners for i, b in zip(lr.indices, lr.valid_td_blocks(self.heldout))}
        protected = [a for a in (self.selector.greedy, self.selector.fixed) if a is not None]
        # Untrained critics' validation TD says nothing about the regularizers: none before the first updates.
        not_ready = None if self.algorithm.schedule.updates_due(self.train.inserted) > 0 else NO_UPDATES
        decision = self.pruner.decide(env_steps, blocks, protected, not_ready)
        if decision.retired:
            self.retire(decision)
        self.write_pruning_log()
        return decision

    def retire(self, decision: Decision) -> None:
        """Takes the decision's agents out of training and acting; each one's state goes to
        RUN_DIR/checkpoints/retired-<index>.pt (and stays in the run's checkpoint)."""
        gone = set(decision.retired)
        learners = []
        for lr in self.learners:
            keep = [i for i in lr.indices if i not in gone]
            for i in lr.indices:
                if i in gone:
                    frozen = lr if len(lr.indices) == 1 else lr.subset([i])
                    self.retired[i] = (frozen, 0)
                    self.retirements[i] = decision.record(self.config.agents, i, frozen.updates,
                                                          frozen.group.resets[0])
                    self.selector.retire(i)
                    checkpoint.save({"names": frozen.names, "learner": frozen.state_dict(),
                                     "env_steps": decision.env_steps, "retired": self.retirements[i]},
                                    rundir.retired_checkpoint(self.run_dir / rundir.CHECKPOINTS, i))
            if keep == lr.indices:
                learners.append(lr)
            elif keep:
                learners.append(lr.subset(keep))
        self._set_learners(learners)

    def write_pruning_log(self) -> None:
        """RUN_DIR/pruning.jsonl: every decision the rule made so far, one per line."""
        if self.pruner is not None:
            rundir.write_pruning_log(self.run_dir, self.pruner.log_lines(self.config.agents, self.retirements))

    # ----------------------------------------------------------------- evaluation and logging
    def evaluate(self, counts: Counts | None = None) -> dict[str, Any]:
        """Evaluates the current agents and logs one metrics.jsonl record (evaluation.metrics_record).

        counts: the step's data counts to record (None: the step and the buffers as they are now).
        """
        cfg = self.config
        if counts is None:
            counts = Counts(self.env_steps, self.train.inserted, self.heldout.inserted, self.episodes["train"],
                            self.episodes["heldout"])
        greedy = self.selector.greedy
        diag: dict[str, list[Any]] = {}
        for lr in self.learners:
            for key, vals in lr.diagnostics(self.train, self.heldout).items():
                column = diag.setdefault(key, [None] * len(cfg.agents))
                for i, v in zip(lr.indices, vals.tolist()):
                    column[i] = v
        groups = [(lr.group, m) for lr, m in self.slots]
        evaluated = evaluated_agents(greedy, len(self.slots), cfg.eval_all_agents, self.retired)
        returns, biases = evaluate_agents(self.eval_env, groups, evaluated, cfg.eval_episodes, cfg.seed,
                                          cfg.mc_trajectories, cfg.sac.gamma)
        evaluation_videos(cfg, groups, greedy, counts.env_steps)
        point = EvalPoint(counts.env_steps, greedy, self.selector.selected_fractions(), counts.train_episodes,
                          counts.heldout_episodes, counts.train_transitions, counts.heldout_transitions,
                          self.collector.nan_rejections, self.wall_time())
        record = metrics_record(cfg.agents, point, diag, returns, biases, [lr.updates for lr, _ in self.slots],
                                [lr.group.resets[m] for lr, m in self.slots], self.retirements)
        self.log.write(record)
        self.last_eval = record
        return record

    # ----------------------------------------------------------------- the loop, checkpoints, resume
    def run(self) -> dict[str, Any]:
        """Runs to the step budget, or until SIGINT or SIGTERM: then it writes a checkpoint and raises
        rundir.Interrupted (the step reached; `avtd-dist resume` continues)."""
        cfg = self.config
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.env_steps, unit="step", dynamic_ncols=True)
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            while self.env_steps < cfg.steps and not self._stop:
                self.step()
                if self.collector.at_boundary and self.algorithm.schedule.checkpoint_due(self.env_steps,
                                                                                        self.next_checkpoint):
                    self.save_checkpoint()
                    self.next_checkpoint = self.algorithm.schedule.next_checkpoint(self.env_steps)
                if bar is not None and (self.env_steps % 50 == 0 or self.env_steps == cfg.steps):
                    bar.n = self.env_steps
                    bar.set_postfix(self.progress(), refresh=True)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if bar is not None:
                bar.close()
        self.save_checkpoint()
        if self.stopped_by is not None and self.env_steps < cfg.steps:
            raise rundir.Interrupted(self.stopped_by, self.env_steps, cfg.steps, self.run_dir)
        return self.last_eval

    def wall_time(self) -> float:
        """Seconds the run has run, across resumes."""
        return self.elapsed_before + time.perf_counter() - self.started

    def progress(self) -> dict[str, Any]:
        elapsed = max(1e-9, time.perf_counter() - self.started)
        greedy = self.selector.greedy
        updates = self.total_updates() - self.resumed_updates
        return {"sps": f"{(self.env_steps - self.resumed_steps) / elapsed:.0f}",
                "ups": f"{updates / elapsed:.0f}",
                "greedy": "-" if greedy is None else self.config.agents[greedy],
                "return": f"{self.last_eval.get('eval_return', float('nan')):.1f}"}

    def _on_signal(self, signum: int, frame: object) -> None:
        self._stop = True
        self.stopped_by = signum

    def state_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps, "episodes": dict(self.episodes),
            "learners": [lr.state_dict() for lr in self.learners],
            "retired": {a: {"learner": lr.state_dict(), "record": self.retirements[a]}
                        for a, (lr, _) in self.retired.items()},
            "pruning": None if self.pruner is None else self.pruner.state_dict(),
            "train": self.train.state_dict(), "heldout": self.heldout.state_dict(),
            "schedule": self.collector.schedule.episodes_started,
            "collector_rng": self.collector.rng.bit_generator.state,
            "nan_rejections": self.collector.nan_rejections,
            "selector": self.selector.state_dict(), "act_generator": self.act_generator.get_state(),
            "next_checkpoint": self.next_checkpoint, "at_boundary": self.collector.at_boundary,
            "open_episode": self.collector.open_episode(),
            "last_eval": self.last_eval, "wall_time_s": self.wall_time(),
        }

    def save_checkpoint(self) -> Path:
        return checkpoint.save(self.state_dict(), self.run_dir / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE)

    def restore(self, env_steps: int, train: ReplayBuffer, heldout: ReplayBuffer, episodes: dict[str, int],
                nan_rejections: int, counts: np.ndarray) -> None:
        """Takes another backend's state (the learners already loaded): `avtd-dist eval` of a Ray run
        (service.restore.read_run). The greedy agent is the one with the lowest selection score now."""
        self.train, self.heldout = train, heldout
        self.env_steps = env_steps
        self.episodes = dict(episodes)
        self.collector.nan_rejections = nan_rejections
        self.selector.counts = np.asarray(counts, np.int64)
        self.update_scores()

    def _resume_open_episode(self, open_episode: dict[str, Any] | None) -> None:
        """The episode a stopped run was in goes on: its transitions are the last of its buffer's rows."""
        if open_episode is None:
            return
        buffer = self.train if open_episode["split"] == "train" else self.heldout
        n = len(buffer)
        rows = np.arange(n)[buffer.episode[:n] == open_episode["episode"]]
        if not self.collector.resume_episode(int(open_episode["episode"]), open_episode["split"],
                                             buffer.action[rows], buffer.next_obs[rows], open_episode["return"]):
            print(f"avtd-dist: episode {open_episode['episode']} could not be restored (the environment did "
                  "not replay its actions exactly); the run goes on with the next episode", file=sys.stderr)

    def load_checkpoint(self, resume: bool = True) -> bool:
        """Restores the last checkpoint, if any. A run stopped mid-episode goes on with that episode: the
        environment replays its recorded actions from the episode's reset seed.

        resume: the run goes on from here, so metrics.jsonl loses the records after the checkpoint
        (the run redoes them); False (`avtd-dist eval`) leaves the log as it is.
        """
        path = self.run_dir / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE
        if not path.exists():
            return False
        state = checkpoint.load(path)
        self.env_steps = state["env_steps"]
        self.episodes = state["episodes"]
        self.retired, self.retirements, active = restore_learners(self.config, state, self.obs_dim, self.act_dim)
        self._set_learners(active)
        if self.pruner is not None and state.get("pruning"):
            self.pruner.load_state_dict(state["pruning"])
        self.train.load_state_dict(state["train"])
        self.heldout.load_state_dict(state["heldout"])
        self.collector.schedule.episodes_started = state["schedule"]
        self.collector.rng.bit_generator.state = state["collector_rng"]
        self.collector.nan_rejections = state["nan_rejections"]
        self.selector.load_state_dict(state["selector"])
        self.act_generator.set_state(state["act_generator"])
        self.next_checkpoint = state["next_checkpoint"]
        self.last_eval = state["last_eval"]
        self._resume_open_episode(state.get("open_episode"))
        if resume:
            self.log.truncate_after(self.env_steps)
            self.write_pruning_log()
        self.resumed_steps = self.env_steps
        self.elapsed_before, self.started = float(state.get("wall_time_s", 0.0)), time.perf_counter()
        self.resumed_updates = self.total_updates()
        return True


def restore_learners(config: ExperimentConfig, state: dict[str, Any], obs_dim: int, act_dim: int,
                     ) -> tuple[dict[int, tuple[Learner, int]], dict[int, dict[str, Any]], list[Learner]]:
    """The learners of a serial checkpoint: (retired agent → (its learner, 0), retired agent → its
    decision's record entry, the active learners: learner_groups without the retired agents)."""
    retired: dict[int, tuple[Learner, int]] = {}
    records: dict[int, dict[str, Any]] = {}
    for a, entry in (state.get("retired") or {}).items():
        lr = Learner(config, [int(a)], obs_dim, act_dim)
        lr.load_state_dict(entry["learner"])
        retired[int(a)], records[int(a)] = (lr, 0), entry["record"]
    groups = [[i for i in g if i not in retired] for g in learner_groups(config)]
    active = [Learner(config, g, obs_dim, act_dim) for g in groups if g]
    if len(active) != len(state["learners"]):
        raise ValueError(f"the checkpoint holds {len(state['learners'])} active learners; its agents and "
                         f"retirements make {len(active)}")
    for lr, s in zip(active, state["learners"]):
        lr.load_state_dict(s)
    return retired, records, active
