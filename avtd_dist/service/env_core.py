"""The env worker's work without Ray: the ε-rule, env stepping with the schedule, local actor copies.

It uses the serial runner's random streams (selector [seed, 5], collector [seed, 3], the action
generator seed·7 + 4), so in lockstep it takes the serial runner's actions. A restarted worker
continues from the replay's counts and the episode it was in (the environment replays the episode's
recorded actions from its reset seed), and with the random streams the replay kept beside the last
step it holds (`streams`), so it takes the actions an uninterrupted worker would have taken (a
replay written before streams were kept gives fresh streams keyed by the step).
"""

from __future__ import annotations

import base64
import time
from typing import Any

import numpy as np
import torch

from avtd_dist.algorithm import Schedule
from avtd_dist.collector import Collector
from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.envs import env_dims, make_env
from avtd_dist.networks import TanhGaussianActor
from avtd_dist.schedule import EpisodeSchedule
from avtd_dist.selection import Selector
from avtd_dist.service.resend import ResendBuffer
from avtd_dist.service.timeline import HELDOUT, TRAIN, columns


class PolicyBank:
    """Local copies of every learner's actor; acts exactly as SACGroup.act does."""

    def __init__(self, config: ExperimentConfig, obs_dim: int, act_dim: int) -> None:
        groups = learner_groups(config)
        self.dims, self.hidden, self.log_std = (obs_dim, act_dim), config.sac.hidden_dims, config.sac.log_std
        self.actors = [TanhGaussianActor(len(g), obs_dim, act_dim, self.hidden, self.log_std) for g in groups]
        for actor in self.actors:  # Until the first sync: a zero policy (uniform-ish noise), never garbage.
            for p in actor.parameters():
                p.data.zero_()
        self.slots = [(j, m) for j, g in enumerate(groups) for m in range(len(g))]
        self.versions = [-1] * len(groups)  # Learner update count each copy was taken at.

    def load(self, j: int, weights: dict[str, torch.Tensor], updates: int, indices: list[int] | None = None) -> None:
        """Learner j's actor weights at `updates`, of agents `indices` (None: its whole group; fewer
        once pruning retired some of them)."""
        if indices is not None and len(indices) != self.actors[j].members:
            self.actors[j] = TanhGaussianActor(len(indices), *self.dims, self.hidden, self.log_std)
            for m, i in enumerate(indices):
                self.slots[i] = (j, m)
        self.actors[j].load_state_dict(weights)
        self.versions[j] = updates

    @torch.no_grad()
    def act(self, agent: int, obs: np.ndarray, generator: torch.Generator) -> np.ndarray:
        j, m = self.slots[agent]
        x = torch.as_tensor(obs, dtype=torch.float32).view(1, -1)
        mean, log_std = self.actors[j].forward_member(m, x)
        noise = torch.randn(mean.shape, generator=generator)
        return torch.tanh(mean + log_std.exp() * noise).numpy()[0]


class EnvCore:
    """Args:
        config: the experiment.
        state: ReplayStore.worker_state() (all zeros for a fresh run).
    """

    def __init__(self, config: ExperimentConfig, state: dict[str, Any]) -> None:
        self.config = config
        seed, s = config.seed, int(state["env_steps"])
        fresh = s == 0
        env = make_env(config.env, seed, config.env_options)
        schedule = EpisodeSchedule(config.avtd.heldout_every, episodes_started=int(state["next_episode"]))
        self.collector = Collector(env, schedule, seed)
        self.obs_dim, self.act_dim = env_dims(env)
        self.selector = Selector.from_config(config, np.random.default_rng([seed, 5] if fresh else [seed, 5, s]))
        counts = np.zeros(len(config.agents), np.int64)
        counts[: len(state["counts"])] += np.asarray(state["counts"], np.int64)[: len(config.agents)]
        self.selector.counts = counts
        self.act_generator = torch.Generator().manual_seed(seed * 7 + 4 if fresh else seed * 7 + 4 + 1_000_003 * s)
        streams = state.get("streams")
        self.restored_score_tag = 0  # The step of the scores the previous incarnation acted on.
        if not fresh and streams:  # The previous incarnation's streams after step s: they go on.
            self.selector.rng.bit_generator.state = streams["selector"]
            self.collector.rng.bit_generator.state = streams["collector"]
            self.act_generator.set_state(torch.frombuffer(bytearray(base64.b64decode(streams["act"])),
                                                          dtype=torch.uint8))
            self.restored_score_tag = int(streams["score_tag"])
        elif not fresh:  # Fresh warm-up noise after a restart (the lost stream is not replayed).
            self.collector.rng = np.random.default_rng([seed, 3, s])
        open_episode = state.get("open_episode")
        if open_episode is not None:  # The episode the previous incarnation was in goes on where it was.
            self.collector.resume_episode(int(open_episode["episode"]), open_episode["split"],
                                          np.asarray(open_episode["actions"]), np.asarray(open_episode["next_obs"]),
                                          float(open_episode["return"]))
        self.bank = PolicyBank(config, self.obs_dim, self.act_dim)
        self.env_steps = s
        self.train_inserted, self.heldout_inserted = int(state["train_inserted"]), int(state["heldout_inserted"])
        self.episodes = dict(state["episodes"])
        self.nan_base = int(state["nan_rejections"])  # The collector counts this incarnation's.
        self.resend = ResendBuffer(s)
        self.score_tag = 0  # Env step of the scores in use.
        self.retired: dict[int, Any] = {}  # Agents pruning retired → their record entries (the selector's).
        # An evaluation due at step s whose point the replay never got (the previous incarnation died
        # after step s's records were acknowledged, before its event was): this one sends it.
        self.eval_missing = s > 0 and Schedule(config).eval_due(s) and not state["event_at_n"]

    def step(self) -> None:
        """One env step with the acting agent of the ε-rule; its record joins the resend buffer."""
        cfg = self.config
        agent = self.selector.choose()
        warm = self.train_inserted < cfg.warmup
        policy = None if warm else (lambda obs: self.bank.act(agent, obs, self.act_generator))
        step = self.collector.step(agent, policy)
        self.env_steps += 1
        inserted = not step.rejected
        if inserted:
            if step.split == "train":
                self.train_inserted += 1
            else:
                self.heldout_inserted += 1
        for split, _, _ in self.collector.finished:
            self.episodes[split] += 1
        self.collector.finished.clear()
        record: dict[str, Any] = {**step.transition(), "split": TRAIN if step.split == "train" else HELDOUT,
                                  "inserted": inserted, "agent": agent,
                                  "done": step.rejected or step.terminated or step.truncated}
        self.resend.append(record)

    def streams(self) -> dict[str, Any]:
        """The random streams after the last step taken, and the step of the scores in use (JSON), for the
        replay to keep beside that step."""
        return {"selector": self.selector.rng.bit_generator.state, "collector": self.collector.rng.bit_generator.state,
                "act": base64.b64encode(self.act_generator.get_state().numpy().tobytes()).decode("ascii"),
                "score_tag": self.score_tag}

    def set_scores(self, tag: int, scores: list[float], retired: dict[int, Any] | None = None) -> None:
        for a, entry in (retired or {}).items():
            if int(a) not in self.retired:
                self.selector.retire(int(a))
                self.retired[int(a)] = entry
        self.selector.update_scores(np.asarray(scores, np.float64))
        self.score_tag = tag

    def eval_point(self) -> dict[str, Any]:
        """What the evaluation of this step needs from the env worker (SerialRunner.evaluate)."""
        greedy = self.selector.greedy
        return {"env_steps": self.env_steps, "greedy": greedy, "fractions": self.selector.selected_fractions(),
                "train_episodes": self.episodes["train"], "heldout_episodes": self.episodes["heldout"],
                "train_transitions": self.train_inserted, "heldout_transitions": self.heldout_inserted,
                "nan_rejections": self.nan_base + self.collector.nan_rejections, "time": time.time(),
                "retired": dict(self.retired)}

    def chunk(self) -> tuple[int, dict[str, np.ndarray], dict[int, dict[str, Any]]]:
        """The unacknowledged records as one columnar chunk, with the unacknowledged events."""
        seq, records, events = self.resend.pending()
        return seq, columns(records, self.obs_dim, self.act_dim), events
