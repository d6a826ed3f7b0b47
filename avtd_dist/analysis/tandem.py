"""Tandem experiments (paper, Section 3): agents learn from a logged dataset replayed one transition per step.

For each UTD a fused group of all agents streams the dataset into its own buffer, takes UTD critic
updates per replayed transition past the warm-up, and every `eval_every` steps logs, per agent: the
online return of its deterministic policy in the real environment, training TD error (on a sample of
what it has seen), validation TD error (on the growing held-out split), ΔQ and the Monte-Carlo bias,
and, to tell a critic that generalizes from one too small for its targets, the held-out split's
`zero_td` (E[r²]), `target_var`, `target_abs` and `q_abs` (`Learner.scale_stats`).
Offline, the critic target uses the deterministic backup without the entropy term, and every critic
except DroQ's gets feature normalization (paper, Section 3, "Experimental setup").
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avtd_dist.analysis import stream
from avtd_dist.analysis.dataset import Dataset, load
from avtd_dist.config import AVTDConfig, ConfigError, ExperimentConfig, SACConfig
from avtd_dist.envs import make_env
from avtd_dist.evaluation import mc_bias, rollout
from avtd_dist.learner import Learner, allowed_updates
from avtd_dist.replay import FIELDS as BUFFER_FIELDS
from avtd_dist.replay import ReplayBuffer
from avtd_dist.runtime import configure_torch
from avtd_dist.specs import with_feature_norm

LOG, HEADER = "tandem.jsonl", "tandem.json"


@dataclasses.dataclass(frozen=True, kw_only=True)
class TandemConfig:
    """One tandem experiment: a dataset, a replay mode, UTDs and agents."""

    dataset: str
    """Path of a dataset file (`avtd-dist analyze export`)."""
    mode: stream.Mode = "shuffled"
    """streaming (collection order) or shuffled (one fixed permutation)."""
    utds: tuple[int, ...] = (1, 3, 9, 20)
    """The UTDs compared (paper, Table 2: 1, 3, 9, 20)."""
    agents: tuple[str, ...] = ("none",)
    """Agent specs; FN is added to every critic except DroQ's unless feature_norm is off."""
    seed: int = 0
    """Training seed (networks, minibatches, evaluation episodes)."""
    shuffle_seed: int = 0
    """Seeds the one permutation of the shuffled mode, shared by all UTDs and training seeds."""
    warmup: int = 1000
    """Replayed transitions before the first update."""
    limit: int | None = None
    """Stop after this many replayed steps, a prefix of the full replay, held-out reveal included (None: all)."""
    eval_every: int = 1000
    """Replayed transitions between evaluations."""
    eval_episodes: int = 10
    mc_trajectories: int = 10
    """Trajectories (the first of the evaluation episodes) for the MC bias."""
    train_td_samples: int = 2560
    valid_samples: int | None = None
    heldout_growing: bool = True
    """The held-out buffer grows with the stream (False: all of it from the start)."""
    feature_norm: bool = True
    actor_update_period: int = 1
    sac: SACConfig = SACConfig(backup="deterministic")
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.mode not in stream.MODES:
            raise ConfigError("mode", f"must be streaming or shuffled; got {self.mode!r}")
        if not self.utds or any(u < 1 for u in self.utds) or len(set(self.utds)) != len(self.utds):
            raise ConfigError("utd", f"needs distinct positive integers; got {self.utds}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError("limit", f"must be ≥ 1; got {self.limit}")
        for name in ("eval_every", "eval_episodes", "mc_trajectories"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be ≥ 1; got {getattr(self, name)}")
        if self.warmup < 0:
            raise ConfigError("warmup", f"must be ≥ 0; got {self.warmup}")
        object.__setattr__(self, "agents", tuple(offline_name(a) if self.feature_norm else a for a in self.agents))

    def experiment(self, env: str, utd: int) -> ExperimentConfig:
        """The ExperimentConfig whose Learner trains the agents at one UTD."""
        return ExperimentConfig(
            env=env, agents=self.agents, utd=utd, actor_update_period=self.actor_update_period, warmup=self.warmup,
            seed=self.seed, eval_episodes=self.eval_episodes, mc_trajectories=self.mc_trajectories, sac=self.sac,
            # Validation TD against the target the critics train on (offline: the deterministic backup).
            avtd=AVTDConfig(train_td_samples=self.train_td_samples, valid_samples=self.valid_samples,
                            valid_backup="soft" if self.sac.backup == "entropy" else "deterministic"),
            device=self.device, progress=False,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def offline_name(spec: str) -> str:
    """The agent spec with FN added, as the offline analysis trains it (DroQ keeps its LayerNorm only)."""
    return with_feature_norm(spec)


def _transition(split: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {f: split[f][i : i + 1] for f in BUFFER_FIELDS}


def replay_plan(config: TandemConfig, data: Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(training indices in replay order, held-out indices in joining order, held-out visible per step).

    A limit cuts the full replay after `limit` steps: the first `limit` transitions of the stream (in
    shuffled mode a random subset of the whole run) and the held-out set the full replay has revealed
    by then, so a limited run is a prefix of the unlimited one.
    """
    order = stream.stream_order(len(data), config.mode, config.shuffle_seed)
    h_order = stream.heldout_order(len(data.heldout["reward"]), config.mode, config.shuffle_seed)
    visible = stream.heldout_visible(data.train["order"][order], data.heldout["order"][h_order], config.mode,
                                     config.heldout_growing)
    if config.limit is not None:
        order, visible = order[: config.limit], visible[: config.limit]
    return order, h_order, visible


def run_utd(config: TandemConfig, utd: int, dataset: Dataset | None = None,
            sink: Callable[[dict[str, Any]], None] | None = None,
            buffers: list[ReplayBuffer] | None = None) -> list[dict[str, Any]]:
    """Streams the dataset through a fused group of all agents at one UTD; returns the eval records.

    Args:
        config: the experiment.
        utd: critic updates per replayed transition past the warm-up.
        dataset: the loaded dataset (None: load config.dataset).
        sink: called with every record as it is made.
        buffers: if given, receives the final training and held-out buffers (for inspection).
    """
    torch.manual_seed(config.seed)  # Only for third-party code that reads the global RNG.
    data = dataset if dataset is not None else load(config.dataset)
    exp = config.experiment(data.env, utd)
    # Float32 products (exp's default), whatever a previous task in this process set.
    configure_torch(torch.get_num_threads(), exp.matmul_precision)
    obs_dim, act_dim = int(data.header["obs_dim"]), int(data.header["act_dim"])
    order, h_order, visible = replay_plan(config, data)
    train = ReplayBuffer(obs_dim, act_dim, len(order))
    heldout = ReplayBuffer(obs_dim, act_dim, max(1, len(h_order)))
    learner = Learner(exp, range(len(exp.agents)), obs_dim, act_dim)
    eval_env = make_env(data.env, config.seed + 1)
    records: list[dict[str, Any]] = []
    for t, i in enumerate(order):
        train.add_many(_transition(data.train, int(i)))
        while heldout.inserted < visible[t]:
            heldout.add_many(_transition(data.heldout, int(h_order[heldout.inserted])))
        due = allowed_updates(train.inserted, config.warmup, utd)
        if due > learner.updates:
            learner.update(train, due - learner.updates)
        # A `reset<N>` agent re-initializes every N replayed transitions: the stream's clock stands in
        # for the online runner's env steps (runners/serial.py calls maybe_reset after the updates).
        learner.maybe_reset(t + 1)
        if (t + 1) % config.eval_every == 0 or t + 1 == len(order):
            for record in evaluate(config, exp, learner, train, heldout, eval_env, t + 1):
                records.append(record)
                if sink is not None:
                    sink(record)
    eval_env.close()
    if buffers is not None:
        buffers += [train, heldout]
    return records


def evaluate(config: TandemConfig, exp: ExperimentConfig, learner: Learner, train: ReplayBuffer,
             heldout: ReplayBuffer, eval_env: Any, step: int) -> list[dict[str, Any]]:
    """One record per agent: online return and the four diagnostics."""
    diag = learner.diagnostics(train, heldout)
    scale = learner.scale_stats(heldout)
    out = []
    for m, name in enumerate(learner.names):
        policy = lambda obs, m=m: learner.group.act(m, obs, True)  # noqa: E731
        ro = rollout(eval_env, policy, config.eval_episodes, config.seed, keep=config.mc_trajectories)
        obs, act = np.concatenate(ro.obs), np.concatenate(ro.actions)
        dev = learner.group.device
        q = learner.group.q_values(torch.from_numpy(obs).to(dev), torch.from_numpy(act).to(dev))[m].cpu().numpy()
        out.append({
            "env": exp.env, "mode": config.mode, "seed": config.seed, "utd": exp.utd, "agent": name, "step": step,
            "updates": learner.updates, "resets": learner.group.resets[m], "heldout_visible": len(heldout),
            "eval_return": float(np.mean(ro.returns)), "mc_bias": mc_bias(q, ro.rewards, exp.sac.gamma),
            "train_td": float(diag["train_td"][m]), "valid_td": float(diag["valid_td"][m]),
            "q_gap": float(diag["q_gap"][m]), **{k: float(v[m]) for k, v in scale.items()},
        })
    return out


def _utd_task(config: TandemConfig, utd: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    return run_utd(config, utd)


def utd_done(out: Path, utd: int) -> Path:
    """The marker a finished UTD leaves in a tandem output folder (what `resume` keeps)."""
    return out / f"done-utd{utd}"


def run(config: TandemConfig, out_dir: str | Path, backend: str = "serial", ray_address: str | None = None,
        num_cpus: int | None = None, resume: bool = False) -> list[dict[str, Any]]:
    """Runs every UTD (one after another, or as Ray tasks) and writes OUT/tandem.jsonl and OUT/tandem.json.

    resume: where OUT already holds this experiment (the same config and dataset), keep the records of
    the UTDs that finished there and run only the others (a UTD left half-done starts over).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dataset = load(config.dataset)  # Validate before any work starts.
    header = json.loads(json.dumps({"config": config.to_dict(), "dataset": dataset.header}))
    log = out / LOG
    finished: set[int] = set()
    if resume and (out / HEADER).exists() and log.exists() and json.loads((out / HEADER).read_text()) == header:
        finished = {u for u in config.utds if utd_done(out, u).exists()}
    kept = [r for r in read_log(log) if r["utd"] in finished] if finished else []
    for u in config.utds:
        if u not in finished:
            utd_done(out, u).unlink(missing_ok=True)
    (out / HEADER).write_text(json.dumps(header, indent=2) + "\n")
    log.write_text("".join(json.dumps(r) + "\n" for r in kept))
    todo = [u for u in config.utds if u not in finished]

    def write(record: dict[str, Any]) -> None:
        with log.open("a") as f:
            f.write(json.dumps(record) + "\n")

    if backend == "ray":
        from avtd_dist.analysis.raytasks import map_tasks

        results = map_tasks(_utd_task, [(config, u) for u in todo], address=ray_address, num_cpus=num_cpus)
        for u, rs in zip(todo, results):
            for r in rs:
                write(r)
            utd_done(out, u).write_text("")
        return read_log(log)
    if backend != "serial":
        raise ConfigError("backend", f"must be serial or ray; got {backend!r}")
    for u in todo:
        run_utd(config, u, dataset, sink=write)
        utd_done(out, u).write_text("")
    return read_log(log)


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """Records of a tandem.jsonl file (or of OUT/tandem.jsonl when given the folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / LOG
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
