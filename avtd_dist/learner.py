"""A learner: one SAC group, its sampling streams, the UTD arithmetic and the selection diagnostics.

The serial runner holds its learners directly; the Ray service wraps each in a LearnerActor.
"""

from __future__ import annotations

import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avtd_dist.agent import SACGroup
from avtd_dist.config import ExperimentConfig
from avtd_dist.replay import ReplayBuffer, Sampled, stacked_sample
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

# The training figures a metrics record carries per agent: record key → SACGroup.update's info key.
TRAINING_STATS = {"critic_loss": "critic/loss", "actor_loss": "actor/loss", "alpha": "alpha/value",
                  "entropy": "actor/entropy"}
DIAG_CHUNK = 4096  # Transitions per forward pass when measuring on a whole buffer.


def agent_seed(seed: int, index: int) -> int:
    """The seed of agent `index` (its networks, noise and minibatch streams)."""
    return seed * 1_000 + 17 + index


def allowed_updates(train_transitions: int, warmup: int, utd: int, tolerance: int = 0) -> int:
    """Reverb's SampleToInsertRatio bound: updates allowed after `train_transitions` insertions."""
    return utd * max(0, train_transitions - warmup) + tolerance


class Learner:
    """Agents `indices` of the experiment, updated as one group.

    Args:
        config: the experiment.
        indices: which of config.agents this learner hosts.
        obs_dim, act_dim: environment dimensions.
    """

    def __init__(self, config: ExperimentConfig, indices: Sequence[int], obs_dim: int, act_dim: int) -> None:
        self.config, self.indices = config, list(indices)
        self.names = [config.agents[i] for i in self.indices]
        specs = [parse_agent_spec(n) for n in self.names]
        seeds = [agent_seed(config.seed, i) for i in self.indices]
        self.group = SACGroup(specs, obs_dim, act_dim, config.sac, seeds, config.device, compile=config.compiles)
        self.rngs = [np.random.default_rng([s, 1]) for s in seeds]
        self.diag_rng = np.random.default_rng([config.seed, 2, *self.indices])
        self.specs = specs
        self.controls = [self.group.member(m) for m in range(len(specs))]  # What the reset rules act on.
        self.last_info: dict[str, torch.Tensor] = {}

    @property
    def updates(self) -> int:
        return self.group.critic_updates

    def sample(self, buffer: Sampled) -> Batch:
        """One minibatch per agent, each from its own stream."""
        return stacked_sample(buffer, self.config.sac.batch_size, self.rngs, self.group.device)

    def update(self, buffer: Sampled, n: int) -> None:
        """n critic updates (actor and temperature every `actor_update_period`)."""
        period = self.config.actor_update_period
        for _ in range(n):
            update_actor = (self.group.critic_updates + 1) % period == 0
            # Kept per key: the actor's and α's figures stay those of the last actor step between them.
            self.last_info.update(self.group.update(self.sample(buffer), update_actor))

    def maybe_reset(self, env_steps: int) -> list[str]:
        """Runs every agent's regularizer rules for env step `env_steps` (resets, shrink-and-perturb);
        returns the names of the agents a rule changed."""
        done = []
        for m, spec in enumerate(self.specs):
            acted = [r.after_env_step(self.controls[m], env_steps) for r in spec.regs]
            if any(a is not None for a in acted):
                done.append(self.names[m])
        return done

    # ----------------------------------------------------------------- diagnostics
    def _chunks(self, buffer: ReplayBuffer, samples: int | None) -> list[Batch]:
        n = len(buffer)
        if n == 0:
            return []
        idx = np.arange(n) if samples is None or samples >= n else self.diag_rng.choice(n, samples, replace=False)
        return [buffer.batch(idx[i : i + DIAG_CHUNK], self.group.device) for i in range(0, len(idx), DIAG_CHUNK)]

    def td_error(self, buffer: ReplayBuffer, samples: int | None, dropout: bool = False) -> np.ndarray:
        """Mean squared TD error of each agent on `buffer` (all of it, or `samples` of it), [K], against
        the target `avtd.valid_backup` names."""
        return self.td_errors(buffer, samples, dropout, per_transition=False)[0]

    def td_errors(self, buffer: ReplayBuffer, samples: int | None, dropout: bool = False,
                  per_transition: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """`td_error` [K] and, with `per_transition`, its per-transition errors [K, N] in the order
        measured (else [K, 0]: the scores need only the mean)."""
        chunks = self._chunks(buffer, samples)
        if not chunks:
            return np.full(len(self.names), np.nan), np.zeros((len(self.names), 0))
        backup = "entropy" if self.config.avtd.valid_backup == "soft" else "deterministic"
        errors = [self.group.td_errors(c, dropout, backup) for c in chunks]
        total = sum(e.mean(dim=1) * e.shape[1] for e in errors)
        mean = (total / sum(e.shape[1] for e in errors)).cpu().numpy()  # type: ignore[union-attr]
        if not per_transition:
            return mean, np.zeros((len(self.names), 0))
        return mean, torch.cat(errors, dim=1).cpu().numpy()

    def scale_stats(self, buffer: ReplayBuffer) -> dict[str, np.ndarray]:
        """Whether a critic is scale-starved, on all of `buffer` (D_heldout), against the validation TD's
        target: `zero_td` = E[r²], the TD error of the predictor Q ≡ 0 (the same for every agent), and
        per agent `target_var` (the variance of its targets: the TD error of the best constant Q),
        `target_abs` (their mean |y|) and `q_abs` (the critics' mean |Q|). A validation TD near
        `zero_td` or `target_var` says the critic explains little of its targets; `q_abs` far below
        `target_abs`, that it has not grown to their scale. NaN while the buffer is empty."""
        chunks = self._chunks(buffer, None)
        k = len(self.names)
        if not chunks:
            nan = np.full(k, np.nan)
            return {"zero_td": nan, "target_var": nan, "target_abs": nan, "q_abs": nan}
        backup = "entropy" if self.config.avtd.valid_backup == "soft" else "deterministic"
        parts = [self.group.td_parts(c, False, backup) for c in chunks]
        q = torch.cat([p[0].mean(dim=1) for p in parts], dim=1).double()
        y = torch.cat([p[1] for p in parts], dim=1).double()
        r = torch.cat([c.reward.reshape(-1) for c in chunks]).double()
        return {"zero_td": np.full(k, float(r.pow(2).mean())),
                "target_var": y.var(dim=1, unbiased=False).cpu().numpy(),
                "target_abs": y.abs().mean(dim=1).cpu().numpy(), "q_abs": q.abs().mean(dim=1).cpu().numpy()}

    def valid_td_blocks(self, heldout: ReplayBuffer) -> np.ndarray:
        """Each agent's validation TD on all of D_heldout per block of `avtd.prune_blocks` contiguous
        blocks, [K, B]: what the pruning rule compares (the same blocks for every learner)."""
        from avtd_dist.pruning import split_blocks

        _, errors = self.td_errors(heldout, None, self.config.avtd.valid_dropout)
        return split_blocks(errors, self.config.avtd.prune_blocks)

    def q_gap(self, buffer: ReplayBuffer, samples: int) -> np.ndarray:
        chunks = self._chunks(buffer, samples)
        if not chunks:
            return np.full(len(self.names), np.nan)
        total = sum(self.group.q_gap(c) * len(c.reward) for c in chunks)
        return (total / sum(len(c.reward) for c in chunks)).cpu().numpy()  # type: ignore[union-attr]

    def diagnostics(self, train: ReplayBuffer, heldout: ReplayBuffer) -> dict[str, np.ndarray]:
        """Per-agent `valid_td`, `train_td` and `q_gap` (NaN where a buffer is still empty), the block means
        of `valid_td` (`valid_td_blocks`, [K, B], when all of D_heldout is measured) and the training
        figures of the last update (`training_stats`)."""
        from avtd_dist.pruning import split_blocks

        avtd = self.config.avtd
        valid, errors = self.td_errors(heldout, avtd.valid_samples, avtd.valid_dropout,
                                       per_transition=avtd.valid_samples is None)
        # With all of D_heldout measured, its block means are what pruning compares (analyze prune).
        blocks = {"valid_td_blocks": split_blocks(errors, avtd.prune_blocks)} if avtd.valid_samples is None else {}
        return {
            "valid_td": valid, **blocks,
            "train_td": self.td_error(train, avtd.train_td_samples, avtd.valid_dropout),
            "q_gap": self.q_gap(train, avtd.train_td_samples),
            **self.training_stats(),
        }

    def training_stats(self) -> dict[str, np.ndarray]:
        """Per agent, from its last update: the critic loss, and from its last actor step the actor loss,
        α and the policy's entropy estimate (NaN before the first)."""
        out = {}
        for name, key in TRAINING_STATS.items():
            value = self.last_info.get(key)
            out[name] = np.full(len(self.names), np.nan) if value is None else \
                value.detach().float().cpu().numpy().reshape(len(self.names)).astype(np.float64)
        return out

    def score(self, metric: str, train: ReplayBuffer, heldout: ReplayBuffer) -> np.ndarray:
        """The selection score of each agent for `metric` (lower is better)."""
        avtd = self.config.avtd
        if metric == "valid_td":
            return self.td_error(heldout, avtd.valid_samples, avtd.valid_dropout)
        if metric == "train_td":
            return self.td_error(train, avtd.train_td_samples, avtd.valid_dropout)
        if metric == "q_gap":
            return self.q_gap(train, avtd.train_td_samples)
        return np.zeros(len(self.names))  # random / fixed: the score does not matter.

    # ----------------------------------------------------------------- pruning
    def subset(self, keep: Sequence[int]) -> Learner:
        """A learner of agents `keep` (some of `indices`) in the state they are in here: the stacked
        computation without the others (what pruning leaves of a fused group)."""
        rows = [self.indices.index(i) for i in keep]
        out = Learner(self.config, keep, self.group.obs_dim, self.group.act_dim)
        state = self.state_dict()
        # A regularizer's parameters exist while some member uses it: the critic optimizer's moments,
        # one per critic parameter, are matched by the parameters' names.
        ours = [n for n, _ in self.group.critic.named_parameters()]
        theirs = [n for n, _ in out.group.critic.named_parameters()]
        opt = state["group"]["critic_opt"]  # type: ignore[index]
        for key in ("exp_avg", "exp_avg_sq"):
            opt[key] = [opt[key][ours.index(n)] for n in theirs]
        out.load_state_dict(_members(state, out.state_dict(), rows, len(self.indices)))
        return out

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, object]:
        return {"group": self.group.state_dict(), "rngs": [r.bit_generator.state for r in self.rngs],
                "diag_rng": self.diag_rng.bit_generator.state,
                "last_info": {k: v.detach().cpu().clone() for k, v in self.last_info.items()}}

    def load_state_dict(self, state: dict[str, typing.Any]) -> None:
        self.group.load_state_dict(state["group"])
        for r, s in zip(self.rngs, state["rngs"]):
            r.bit_generator.state = s
        self.diag_rng.bit_generator.state = state["diag_rng"]
        self.last_info = {k: v.to(self.group.device) for k, v in state.get("last_info", {}).items()}


def _members(state: Any, like: Any, rows: Sequence[int], k: int) -> Any:
    """Members `rows` of a learner state of k members, shaped as `like` (a state of len(rows) members).

    A tensor or list whose leading size changes between the two holds the members along it (r rows
    each: one per agent, two per agent's critic pair); what keeps its shape is shared and kept whole."""
    if isinstance(state, dict):  # Keys of a regularizer no member in `rows` uses are dropped.
        return {key: _members(state[key], v, rows, k) for key, v in like.items()}
    if isinstance(state, list | tuple):
        if len(state) == len(like):
            return type(state)(_members(v, w, rows, k) for v, w in zip(state, like))
        return type(state)(state[m] for m in rows)  # One entry per member (generators, names, resets).
    if isinstance(state, torch.Tensor) and state.dim() and state.shape != like.shape:
        r = state.shape[0] // k
        index = torch.tensor([m * r + j for m in rows for j in range(r)], device=state.device)
        return state.index_select(0, index).clone()
    return state


def restore_learner(learner: Learner, path: Path) -> dict[str, Any]:
    """Loads a Ray learner's checkpoint at `path` into `learner` (refusing one of other agents); the
    checkpoint's whole state (the learner's, its step count and replica cursors)."""
    from avtd_dist import checkpoint

    state = checkpoint.load(path)
    if state["names"] != learner.names:
        raise ValueError(f"{path} holds agents {state['names']}, this learner hosts {learner.names}")
    learner.load_state_dict(state["learner"])
    return state
