"""AVTD from Python: build an experiment, `learn()` it (serial or Ray, the same call), use its agents.

    from avtd_dist import AVTD

    model = AVTD("demo", steps=2_000, agents=("ln", "wd0.01"))
    result = model.learn(callback=lambda record: print(record["env_steps"], record["eval_return"]))
    action = model.predict(obs)                    # the selected agent, deterministic
    model.save("policy.pt")                        # the agents' networks: torch.load(weights_only=True)
    AVTD.load("policy.pt").predict(obs, agent="ln")

A run writes what `avtd-dist train` writes (run directory, metrics.jsonl, TensorBoard events,
checkpoints, the Prometheus endpoint when `service.metrics_port` is set), because the CLI runs
experiments through `run` below.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist import checkpoint, rundir
from avtd_dist.config import ConfigError, ExperimentConfig, check_environment, preset
from avtd_dist.runtime import headless_rendering

Callback = Callable[[dict[str, Any]], None]
POLICY_FORMAT = "avtd-dist/policy-v1"


def configure(base: str | ExperimentConfig = "demo", **fields: Any) -> ExperimentConfig:
    """A config from a preset name (or a config) with fields replaced: `steps=2000`, `agents=("ln",)`,
    nested ones as mappings (`sac={"batch_size": 128}`, `service={"tolerance": 10}`); `env` may be an
    env factory (a module-level callable) and `env_kwargs` a mapping. ConfigError names a field that
    does not exist or a value that is not allowed."""
    config = preset(base) if isinstance(base, str) else base
    names = {f.name for f in dataclasses.fields(ExperimentConfig)}
    changes: dict[str, Any] = {}
    if callable(fields.get("env")):  # An env factory: carried by name, so Ray workers and resume build it.
        from avtd_dist.envs import UnknownEnvError, factory_path

        try:
            fields["env"] = factory_path(fields["env"])
        except UnknownEnvError as e:
            raise ConfigError("env", str(e)) from None
    if isinstance(fields.get("env_kwargs"), Mapping):
        import json

        fields["env_kwargs"] = json.dumps(dict(fields["env_kwargs"]))
    for key, value in fields.items():
        if key not in names:
            raise ConfigError(key, f"no such field; fields: {', '.join(sorted(names))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            sub = {f.name for f in dataclasses.fields(current)}
            for k in value:
                if k not in sub:
                    raise ConfigError(f"{key}.{k}", f"no such field; fields: {', '.join(sorted(sub))}")
            value = dataclasses.replace(current, **dict(value))  # type: ignore[type-var]
        changes[key] = value
    try:
        return dataclasses.replace(config, **changes)
    except TypeError as e:  # A value of the wrong kind (the dataclasses' own checks raise ConfigError).
        raise ConfigError("config", str(e)) from None


def run(config: ExperimentConfig, run_dir: Path, resume: bool = False,
        callbacks: Iterable[Callback] = ()) -> dict[str, Any]:
    """Runs (or resumes) an experiment in an existing run directory on its backend; the last record.

    Every metrics record goes to metrics.jsonl, TensorBoard, the Prometheus endpoint (when
    `service.metrics_port` is set) and each callback, in that order.
    """
    callbacks = list(callbacks)
    if config.backend == "ray":
        from avtd_dist.service.driver import run_service

        return run_service(config, run_dir, resume=resume, sinks=callbacks)
    from avtd_dist.plots import record_sinks
    from avtd_dist.runners.serial import SerialRunner

    runner = SerialRunner(config, run_dir)
    if resume:
        runner.load_checkpoint()
    # TensorBoard (and W&B) in the run directory; a resume hides the events it redoes.
    boards = record_sinks(config, run_dir, purge_step=runner.env_steps + 1 if resume else None)
    runner.log.sinks.extend(boards)
    exporter = None
    try:
        if config.service.metrics_port is not None:  # Prometheus (the [observability] extra).
            from avtd_dist import telemetry

            exporter = telemetry.attach(runner.log, config)
        if exporter is not None:
            print(f"metrics: http://{config.service.metrics_host}:{exporter.port}/metrics", file=sys.stderr)
        runner.log.sinks.extend(callbacks)
        return runner.run()
    finally:
        for board in boards:
            board.close()
        if exporter is not None:
            exporter.close()


@dataclasses.dataclass
class Result:
    """What a finished `learn` gives back."""

    run_dir: Path
    records: list[dict[str, Any]]  # Every metrics.jsonl record, in order.

    @property
    def final(self) -> dict[str, Any]:
        return self.records[-1] if self.records else {}

    @property
    def greedy_agent(self) -> str | None:
        """The agent selected at the last evaluation (None: none was)."""
        return self.final.get("greedy_agent")

    @property
    def eval_return(self) -> float | None:
        return self.final.get("eval_return")


class AVTD:
    """An AVTD experiment and, once trained or loaded, its agents.

    Args:
        config: a preset name ("demo", "paper-gym", "paper-dmc") or an ExperimentConfig.
        run_dir: where the run is written (default: runs/<env>-s<seed>-<time>).
        **fields: config fields to replace (see `configure`).

    Raises ConfigError (naming the field) for a bad config or an environment that cannot be built,
    before anything runs.
    """

    def __init__(self, config: str | ExperimentConfig = "demo", run_dir: str | Path | None = None,
                 **fields: Any) -> None:
        headless_rendering()  # Environments are built (and checked) from here on.
        cfg = configure(config, **fields)
        if run_dir is not None:
            cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
            rundir.check_new(cfg)
        check_environment(cfg)
        self.config = cfg
        self.run_dir: Path | None = None
        self.result: Result | None = None
        self._policy: _Agents | None = None

    # ----------------------------------------------------------------- training
    def learn(self, callback: Callback | Iterable[Callback] | None = None, progress: bool = False) -> Result:
        """Trains to the step budget on the config's backend (`backend="ray"` runs the Ray service).

        callback: called with each metrics record as it is logged (one or several).
        """
        if self.run_dir is not None:
            raise RuntimeError(f"this experiment ran already ({self.run_dir}); AVTD.resume continues a run")
        callbacks = [] if callback is None else [callback] if callable(callback) else list(callback)
        path = rundir.create(self.config)
        self.config = dataclasses.replace(self.config, run_dir=str(path), progress=progress)
        self.run_dir = path
        run(self.config, path, resume=False, callbacks=callbacks)
        return self._finished()

    @classmethod
    def resume(cls, run_dir: str | Path, callback: Callback | Iterable[Callback] | None = None,
               progress: bool = False) -> AVTD:
        """Continues a stopped run to its step budget (as `avtd-dist resume`); the trained model."""
        config = dataclasses.replace(rundir.open_existing(run_dir), progress=progress)
        model = cls(config)
        model.run_dir = Path(run_dir)
        callbacks = [] if callback is None else [callback] if callable(callback) else list(callback)
        run(config, model.run_dir, resume=True, callbacks=callbacks)
        model._finished()
        return model

    def _finished(self) -> Result:
        assert self.run_dir is not None
        self.result = Result(self.run_dir, rundir.MetricsLog(self.run_dir).read())
        self._policy = _Agents.from_run(self.config, self.run_dir, self.result.greedy_agent)
        return self.result

    # ----------------------------------------------------------------- using the agents
    @property
    def agents(self) -> list[str]:
        return list(self.config.agents)

    @property
    def greedy_agent(self) -> str | None:
        """The agent selection picked last (None before training, or when none was selected)."""
        return None if self._policy is None else self._policy.greedy

    def predict(self, obs: np.ndarray, agent: str | None = None, deterministic: bool = True) -> np.ndarray:
        """The action of `agent` (default: the selected one, else the first) for one observation or a
        batch [B, obs_dim]; actions are in [-1, 1] (the environment's range, rescaled)."""
        if self._policy is None:
            raise RuntimeError("no trained agents yet: call learn() or AVTD.load()")
        return self._policy.act(obs, agent, deterministic)

    def save(self, path: str | Path) -> Path:
        """Writes the agents' networks and the config: a file `torch.load(path, weights_only=True)` reads."""
        if self._policy is None:
            raise RuntimeError("no trained agents yet: call learn() or AVTD.load()")
        return self._policy.save(Path(path), self.config)

    def export(self, path: str | Path, agent: str | None = None, format: str = "torchscript") -> list[Path]:
        """Writes `agent`'s actor (default: the selected one) as a standalone TorchScript or ONNX file,
        with `<path>.json` (its observation and action specs) beside it; avtd_dist.export says what
        the file holds. Returns both paths."""
        if self._policy is None:
            raise RuntimeError("no trained agents yet: call learn() or AVTD.load()")
        return self._policy.export(Path(path), agent, format)

    @classmethod
    def load(cls, path: str | Path) -> AVTD:
        """A model saved by `save` (or the last checkpoint of a run directory), ready to `predict`."""
        path = Path(path)
        if path.is_dir():
            config = rundir.open_existing(path)
            model = cls.__new__(cls)
            model.config, model.run_dir = config, path
            model.result = Result(path, rundir.MetricsLog(path).read())
            model._policy = _Agents.from_run(config, path, model.result.greedy_agent)
            return model

        data = checkpoint.load(path, map_location="cpu")
        if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
            raise ValueError(f"{path} is not an avtd-dist policy file (format {POLICY_FORMAT})")
        model = cls.__new__(cls)
        model.config = dataclasses.replace(ExperimentConfig.from_dict(data["config"]), device="cpu")
        model.run_dir, model.result = None, None
        model._policy = _Agents.from_file(model.config, data)
        return model


class _Agents:
    """The trained groups of a run, for acting."""

    def __init__(self, config: ExperimentConfig, learners: list[Any], greedy: str | None,
                 dims: tuple[int, int]) -> None:
        self.config, self.learners, self.greedy, self.dims = config, learners, greedy, dims
        slots = {i: (lr, m) for lr in learners for m, i in enumerate(lr.indices)}
        self.slots = [slots[i] for i in range(len(config.agents))]

    @staticmethod
    def _build(config: ExperimentConfig, obs_dim: int, act_dim: int) -> list[Any]:
        from avtd_dist.config import learner_groups
        from avtd_dist.learner import Learner

        return [Learner(config, g, obs_dim, act_dim) for g in learner_groups(config)]

    @classmethod
    def from_run(cls, config: ExperimentConfig, run_dir: Path, greedy: str | None) -> _Agents:
        """The agents of a run directory's last checkpoint (serial, serve or Ray)."""

        from avtd_dist.envs import env_dims, make_env

        config = dataclasses.replace(config, device="cpu")
        env = make_env(config.env, config.seed, config.env_options)
        obs_dim, act_dim = env_dims(env)
        env.close()
        learners = cls._build(config, obs_dim, act_dim)
        ckpt = run_dir / rundir.CHECKPOINTS
        serial = ckpt / rundir.CHECKPOINT_FILE
        if serial.exists():
            from avtd_dist.runners.serial import restore_learners

            retired, _, learners = restore_learners(config, checkpoint.load(serial, map_location="cpu"), obs_dim,
                                                    act_dim)
            learners += [lr for lr, _ in retired.values()]  # Pruned agents, as they were when retired.
        else:
            from avtd_dist.learner import restore_learner

            paths = [rundir.learner_checkpoint(ckpt, j) for j in range(len(learners))]
            missing = [str(p) for p in paths if not p.exists()]
            if missing:
                raise ConfigError("run_dir", f"{run_dir} has no checkpoint of its agents ({missing[0]} is missing)")
            for lr, p in zip(learners, paths):
                restore_learner(lr, p)
        return cls(config, learners, greedy, (obs_dim, act_dim))

    @classmethod
    def from_file(cls, config: ExperimentConfig, data: dict[str, Any]) -> _Agents:
        obs_dim, act_dim = int(data["obs_dim"]), int(data["act_dim"])
        from avtd_dist.learner import Learner

        learners = cls._build(config, obs_dim, act_dim) if "indices" not in data["learners"][0] else \
            [Learner(config, nets["indices"], obs_dim, act_dim) for nets in data["learners"]]
        for lr, nets in zip(learners, data["learners"], strict=True):
            lr.group.actor.load_state_dict(nets["actor"])
            lr.group.critic.load_state_dict(nets["critic"])
        return cls(config, learners, data["greedy"], (obs_dim, act_dim))

    def slot(self, agent: str | None) -> tuple[str, Any, int]:
        """(name, learner, member) of `agent`; None: the selected one, else the first."""
        names = list(self.config.agents)
        name = agent if agent is not None else (self.greedy or names[0])
        if name not in names:
            raise ValueError(f"unknown agent {name!r}; agents: {', '.join(names)}")
        learner, m = self.slots[names.index(name)]
        return name, learner, m

    def export(self, path: Path, agent: str | None, fmt: str) -> list[Path]:
        from avtd_dist.envs import make_env
        from avtd_dist.export import export_actor

        name, learner, m = self.slot(agent)
        env = make_env(self.config.env, None, self.config.env_options)
        box: Any = env.unwrapped.action_space  # The environment's own bounds (the agents act in [-1, 1]).
        env.close()
        spec = {"agent": name, "selected": name == self.greedy, "env": self.config.env,
                "env_kwargs": self.config.env_options,
                "env_action_low": np.asarray(box.low, float).reshape(-1).tolist(),
                "env_action_high": np.asarray(box.high, float).reshape(-1).tolist()}
        return export_actor(learner.group.actor, m, path, fmt, spec)

    def act(self, obs: np.ndarray, agent: str | None, deterministic: bool) -> np.ndarray:
        _, learner, m = self.slot(agent)
        obs = np.asarray(obs, np.float32)
        if obs.shape[-1] != self.dims[0] or obs.ndim not in (1, 2):
            raise ValueError(f"obs must have shape [{self.dims[0]}] or [B, {self.dims[0]}]; got {list(obs.shape)}")
        return learner.group.act(m, obs, deterministic)

    def save(self, path: Path, config: ExperimentConfig) -> Path:
        import torch

        path.parent.mkdir(parents=True, exist_ok=True)
        data = {"format": POLICY_FORMAT, "config": config.to_dict(), "greedy": self.greedy,
                "obs_dim": self.dims[0], "act_dim": self.dims[1],
                "learners": [{"actor": lr.group.actor.state_dict(), "critic": lr.group.critic.state_dict(),
                              "indices": list(lr.indices)} for lr in self.learners]}
        torch.save(data, path)
        return path
