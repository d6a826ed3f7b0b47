"""The serial runner: every component in one process, with the exact semantics of Algorithm 1."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avtd_dist import rundir
from avtd_dist.allocator import keep_freed_memory
from avtd_dist.collector import Collector
from avtd_dist.config import ExperimentConfig
from avtd_dist.envs import env_dims, make_env
from avtd_dist.evaluation import evaluated_agents, mc_bias, reported_return, rollout
from avtd_dist.learner import Learner, allowed_updates, learner_groups
from avtd_dist.replay import ReplayBuffer
from avtd_dist.runtime import configure_torch
from avtd_dist.schedule import EpisodeSchedule
from avtd_dist.selection import Selector

CHECKPOINT_FILE = "state.pt"


class SerialRunner:
    """Runs one experiment in this process.

    Per environment step: choose the acting agent (ε-rule), step, insert into D or D_heldout,
    then give every agent its UTD critic updates for each new training transition past the
    warm-up; recompute selection scores every `validate_every` steps and evaluate every
    `eval_every` steps.

    Args:
        config: the experiment.
        run_dir: an existing run directory (rundir.create made it).
    """

    def __init__(self, config: ExperimentConfig, run_dir: Path) -> None:
        self.config, self.run_dir = config, Path(run_dir)
        configure_torch(config.torch_threads or max(1, torch.get_num_threads()), config.matmul_precision)
        keep_freed_memory()  # The learners' activations stay mapped between updates (allocator.py).
        self.env = make_env(config.env, config.seed)
        self.eval_env = make_env(config.env, config.seed + 1)
        self.obs_dim, self.act_dim = env_dims(self.env)
        self.train = ReplayBuffer(self.obs_dim, self.act_dim, config.steps)
        self.heldout = ReplayBuffer(self.obs_dim, self.act_dim, config.steps)
        self.collector = Collector(self.env, EpisodeSchedule(config.avtd.heldout_every), config.seed)
        self.selector = Selector.from_config(config, np.random.default_rng([config.seed, 5]))
        self.learners = [Learner(config, g, self.obs_dim, self.act_dim) for g in learner_groups(config)]
        self.slots = [(learner, m) for learner in self.learners for m in range(len(learner.indices))]
        self.act_generator = torch.Generator().manual_seed(config.seed * 7 + 4)
        self.env_steps = 0
        self.episodes = {"train": 0, "heldout": 0}
        self.log = rundir.MetricsLog(self.run_dir)
        self.next_checkpoint = config.checkpoint_every or None
        self.started = time.perf_counter()
        self.last_eval: dict[str, Any] = {}
        self._stop = False
        self.resumed_steps = self.resumed_updates = 0  # What a resumed run had done (for rates).

    # ----------------------------------------------------------------- one step of Algorithm 1
    def policy(self, agent: int, deterministic: bool):  # noqa: ANN201
        learner, m = self.slots[agent]
        return lambda obs: learner.group.act(m, obs, deterministic, self.act_generator)

    def step(self) -> None:
        cfg = self.config
        agent = self.selector.choose()
        warm = len(self.train) < cfg.warmup
        step = self.collector.step(agent, None if warm else self.policy(agent, deterministic=False))
        self.env_steps += 1
        if not step.rejected:
            buffer = self.train if step.split == "train" else self.heldout
            buffer.add(step.obs, step.action, step.reward, step.next_obs, step.terminated, step.truncated,
                       step.episode)
        for split, _, _ in self.collector.finished:
            self.episodes[split] += 1
        self.collector.finished.clear()
        if step.split == "train" and not step.rejected:
            due = allowed_updates(self.train.inserted, cfg.warmup, cfg.utd)
            for learner in self.learners:
                if due > learner.updates:
                    learner.update(self.train, due - learner.updates)
        for learner in self.learners:
            learner.maybe_reset(self.env_steps)
        if self.env_steps % cfg.avtd.validate_every == 0:
            self.update_scores()
        if self.env_steps % cfg.eval_every == 0 or self.env_steps == cfg.steps:
            self.evaluate()

    def update_scores(self) -> None:
        metric = self.config.avtd.selection
        if metric == "random" or metric.startswith("fixed:"):
            return
        if metric == "valid_td" and len(self.heldout) == 0:
            return  # Before the first held-out episode: uniform choices.
        if metric != "valid_td" and self.train.inserted <= self.config.warmup:
            return
        scores = np.concatenate([lr.score(metric, self.train, self.heldout) for lr in self.learners])
        self.selector.update_scores(scores)

    # ----------------------------------------------------------------- evaluation and logging
    def evaluate(self, transitions: tuple[int, int] | None = None) -> dict[str, Any]:
        """One metrics.jsonl record of the current agents.

        transitions: the (train, held-out) counts to record; None: the buffers' (a caller processing a
        step after more data arrived, as `serve` with slack, passes those of the step).
        """
        cfg = self.config
        train_n, heldout_n = transitions if transitions is not None else (self.train.inserted, self.heldout.inserted)
        greedy = self.selector.greedy
        evaluated = evaluated_agents(greedy, len(self.slots), cfg.eval_all_agents)
        diag: dict[str, list[float]] = {}
        for lr in self.learners:
            for key, vals in lr.diagnostics(self.train, self.heldout).items():
                diag.setdefault(key, []).extend(vals.tolist())
        returns: dict[int, float] = {}
        biases: dict[int, float] = {}
        for a in evaluated:
            ro = rollout(self.eval_env, self.policy(a, deterministic=True), cfg.eval_episodes, cfg.seed,
                         keep=cfg.mc_trajectories)
            returns[a] = float(np.mean(ro.returns))
            learner, m = self.slots[a]
            if ro.obs and sum(len(o) for o in ro.obs):
                q = learner.group.q_values(torch.from_numpy(np.concatenate(ro.obs)).to(learner.group.device),
                                           torch.from_numpy(np.concatenate(ro.actions)).to(learner.group.device))
                biases[a] = mc_bias(q[m].cpu().numpy(), ro.rewards, cfg.sac.gamma)
        fracs = self.selector.selected_fractions()
        elapsed = time.perf_counter() - self.started
        record = {
            "env_steps": self.env_steps,
            "greedy_agent": None if greedy is None else cfg.agents[greedy],
            "eval_return": reported_return(greedy, returns),
            "train_episodes": self.episodes["train"],
            "heldout_episodes": self.episodes["heldout"],
            "train_transitions": train_n,
            "heldout_transitions": heldout_n,
            "nan_rejections": self.collector.nan_rejections,
            "wall_time_s": elapsed,
            "agents": {
                name: {
                    "valid_td": diag["valid_td"][a], "train_td": diag["train_td"][a], "q_gap": diag["q_gap"][a],
                    "mc_bias": biases.get(a), "eval_return": returns.get(a),
                    "updates": self.slots[a][0].updates, "selected_frac": fracs[name],
                    "resets": self.slots[a][0].group.resets[self.slots[a][1]],
                }
                for a, name in enumerate(cfg.agents)
            },
        }
        self.log.write(record)
        self.last_eval = record
        return record

    # ----------------------------------------------------------------- the loop, checkpoints, resume
    def run(self) -> dict[str, Any]:
        """Runs to the step budget (or until SIGINT, after which a checkpoint is written)."""
        cfg = self.config
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.env_steps, unit="step", dynamic_ncols=True)
        previous = signal.signal(signal.SIGINT, self._on_sigint)
        try:
            while self.env_steps < cfg.steps and not self._stop:
                self.step()
                if self.next_checkpoint and self.env_steps >= self.next_checkpoint and self.collector.at_boundary:
                    self.save_checkpoint()
                    self.next_checkpoint += cfg.checkpoint_every
                if bar is not None and (self.env_steps % 50 == 0 or self.env_steps == cfg.steps):
                    bar.n = self.env_steps
                    bar.set_postfix(self.progress(), refresh=True)
        finally:
            signal.signal(signal.SIGINT, previous)
            if bar is not None:
                bar.close()
        self.save_checkpoint()
        return self.last_eval

    def progress(self) -> dict[str, Any]:
        elapsed = max(1e-9, time.perf_counter() - self.started)
        greedy = self.selector.greedy
        updates = sum(lr.updates for lr in self.learners) - self.resumed_updates
        return {"sps": f"{(self.env_steps - self.resumed_steps) / elapsed:.0f}",
                "ups": f"{updates / elapsed:.0f}",
                "greedy": "-" if greedy is None else self.config.agents[greedy],
                "return": f"{self.last_eval.get('eval_return', float('nan')):.1f}"}

    def _on_sigint(self, signum: int, frame: object) -> None:
        self._stop = True

    def state_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps, "episodes": dict(self.episodes),
            "learners": [lr.state_dict() for lr in self.learners],
            "train": self.train.state_dict(), "heldout": self.heldout.state_dict(),
            "schedule": self.collector.schedule.episodes_started,
            "collector_rng": self.collector.rng.bit_generator.state,
            "nan_rejections": self.collector.nan_rejections,
            "selector": self.selector.state_dict(), "act_generator": self.act_generator.get_state(),
            "next_checkpoint": self.next_checkpoint, "at_boundary": self.collector.at_boundary,
            "last_eval": self.last_eval,
        }

    def save_checkpoint(self) -> Path:
        path = self.run_dir / rundir.CHECKPOINTS / CHECKPOINT_FILE
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)  # Atomic: a crash mid-write leaves the previous checkpoint.
        return path

    def load_service_checkpoint(self) -> bool:
        """A Ray run's state, for `avtd-dist eval`: every learner's checkpoint and the replay's segments.

        The agents are as their learners last checkpointed them (`env_steps`: the earliest of those
        steps); the buffers are the replay as persisted, and the greedy agent is the one with the
        lowest selection score on it now. False if a learner checkpoint or the replay is missing.
        """
        from avtd_dist.service.blocks import default_block_size
        from avtd_dist.service.driver import REPLAY_DIR
        from avtd_dist.service.learner_core import checkpoint_path, restore_learner
        from avtd_dist.service.replay_store import ReplayStore

        ckpt = self.run_dir / rundir.CHECKPOINTS
        paths = [checkpoint_path(ckpt, j) for j in range(len(self.learners))]
        if not all(p.exists() for p in paths) or not (ckpt / REPLAY_DIR).is_dir():
            return False
        steps = [int(restore_learner(lr, path)["steps_done"]) for lr, path in zip(self.learners, paths)]
        store = ReplayStore(self.obs_dim, self.act_dim, self.config.steps, ckpt / REPLAY_DIR,
                            default_block_size(self.obs_dim, self.act_dim))
        worker = store.worker_state()
        self.train, self.heldout = store.train, store.heldout  # type: ignore[assignment]
        self.env_steps = min(steps)
        self.episodes = dict(worker["episodes"])
        self.collector.nan_rejections = worker["nan_rejections"]
        counts = np.zeros(len(self.config.agents), np.int64)
        counts[: len(worker["counts"])] = worker["counts"]
        self.selector.counts = counts
        self.update_scores()
        return True

    def load_checkpoint(self, resume: bool = True) -> bool:
        """Restores the last checkpoint, if any. A run stopped mid-episode begins a fresh episode.

        resume: the run goes on from here, so metrics.jsonl loses the records after the checkpoint
        (the run redoes them); False (`avtd-dist eval`) leaves the log as it is.
        """
        path = self.run_dir / rundir.CHECKPOINTS / CHECKPOINT_FILE
        if not path.exists():
            return False
        state = torch.load(path, weights_only=False)
        self.env_steps = state["env_steps"]
        self.episodes = state["episodes"]
        for lr, s in zip(self.learners, state["learners"]):
            lr.load_state_dict(s)
        self.train.load_state_dict(state["train"])
        self.heldout.load_state_dict(state["heldout"])
        self.collector.schedule.episodes_started = state["schedule"]
        self.collector.rng.bit_generator.state = state["collector_rng"]
        self.collector.nan_rejections = state["nan_rejections"]
        self.selector.load_state_dict(state["selector"])
        self.act_generator.set_state(state["act_generator"])
        self.next_checkpoint = state["next_checkpoint"]
        self.last_eval = state["last_eval"]
        if resume:
            self.log.truncate_after(self.env_steps)
        self.resumed_steps = self.env_steps
        self.resumed_updates = sum(lr.updates for lr in self.learners)
        return True
