"""Run directories and their layout.

    RUN_DIR/config.json               the resolved config (`avtd-dist resume` reads it)
    RUN_DIR/metrics.jsonl             one record per evaluation (evaluation.metrics_record)
    RUN_DIR/checkpoints/state.pt      the serial runner's and `serve`'s checkpoint
    RUN_DIR/checkpoints/learner-J.pt  learner J of the Ray service
    RUN_DIR/checkpoints/retired-A.pt  agent A's state when pruning retired it (pruning.py)
    RUN_DIR/pruning.jsonl             every decision of the pruning rule (avtd.prune)
    RUN_DIR/checkpoints/replay/       the Ray service's persisted replay (sealed blocks and the timeline)
    RUN_DIR/metrics-endpoint          where the Ray service's Prometheus endpoint listens (JSON)
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from avtd_dist.config import ConfigError, ExperimentConfig

CONFIG, METRICS, CHECKPOINTS = "config.json", "metrics.jsonl", "checkpoints"
METRICS_ENDPOINT = "metrics-endpoint"  # The Ray service's Prometheus endpoint: {"port": …, "url": …}.
CHECKPOINT_FILE = "state.pt"  # In CHECKPOINTS: the serial runner's (and serve's) whole state.
REPLAY_DIR = "replay"  # In CHECKPOINTS: the Ray service's replay segments.
PRUNING_LOG = "pruning.jsonl"


def learner_checkpoint(checkpoint_dir: Path, index: int) -> Path:
    """Where learner `index` of a Ray run keeps its checkpoint."""
    return Path(checkpoint_dir) / f"learner-{index}.pt"


def retired_checkpoint(checkpoint_dir: Path, agent: int) -> Path:
    """Where agent `agent`'s state is kept once pruning retired it."""
    return Path(checkpoint_dir) / f"retired-{agent}.pt"


def write_pruning_log(run_dir: str | Path, decisions: list[dict[str, Any]]) -> None:
    """RUN_DIR/pruning.jsonl: the decisions, one JSON object per line (replaced whole)."""
    path = Path(run_dir) / PRUNING_LOG
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(d) + "\n" for d in decisions))
    tmp.replace(path)


def read_pruning_log(run_dir: str | Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / PRUNING_LOG
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class Interrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM before its step budget, after writing its checkpoint."""

    def __init__(self, signum: int, env_steps: int, steps: int, run_dir: Path) -> None:
        super().__init__(f"stopped at env step {env_steps} of {steps}")
        self.signum, self.env_steps, self.steps, self.run_dir = signum, env_steps, steps, Path(run_dir)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # The shell's convention: 130 for SIGINT, 143 for SIGTERM.


def check_new(config: ExperimentConfig) -> None:
    """Refuses, before anything starts, a run directory that is a file or already holds a run."""
    if not config.run_dir:
        return
    path = Path(config.run_dir)
    if path.exists() and not path.is_dir():
        raise ConfigError("run_dir", f"{path} is a file, not a directory")
    if (path / CONFIG).exists():
        raise ConfigError("run_dir", f"{path} already holds a run; use `avtd-dist resume {path}` or another --run-dir")


def default_run_dir(config: ExperimentConfig) -> Path:
    name = config.env.replace("/", "_")
    return Path("runs") / f"{name}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"


def create(config: ExperimentConfig) -> Path:
    """Makes the run directory and writes the resolved config; refuses one that holds another run."""
    check_new(config)
    path = Path(config.run_dir) if config.run_dir else default_run_dir(config)
    (path / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
    import dataclasses

    config = dataclasses.replace(config, run_dir=str(path))
    config.save(path / CONFIG)
    return path


def open_existing(path: str | Path) -> ExperimentConfig:
    """The config of an existing run directory; ConfigError if `path` is not one."""
    path = Path(path)
    if not (path / CONFIG).is_file():
        raise ConfigError("run_dir", f"{path} is not a run directory (no {CONFIG})")
    try:
        return ExperimentConfig.load(path / CONFIG)
    except (ConfigError, ValueError, TypeError, KeyError) as e:
        raise ConfigError("run_dir", f"{path / CONFIG} is not a valid config: {e}") from None


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; null means "not measured yet".
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def metrics_endpoint(config: ExperimentConfig) -> int | None:
    """The port a run's Prometheus endpoint last bound (RUN_DIR/metrics-endpoint), if it has one."""
    if not config.run_dir:
        return None
    path = Path(config.run_dir) / METRICS_ENDPOINT
    try:
        return int(json.loads(path.read_text())["port"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_metrics_endpoint(config: ExperimentConfig, port: int, url: str) -> None:
    """Records where the run's Prometheus endpoint is (written on every bind)."""
    path = Path(str(config.run_dir)) / METRICS_ENDPOINT
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"port": port, "url": url}) + "\n")
    tmp.replace(path)


class MetricsLog:
    """Appends one JSON object per evaluation to metrics.jsonl, and forwards it to extra sinks."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / METRICS
        self.sinks: list[Any] = []

    def write(self, record: dict[str, Any]) -> None:
        record = _clean(record)
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        for sink in self.sinks:
            sink(record)

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def truncate_after(self, env_steps: int) -> None:
        """Drops lines logged after `env_steps` (a resume from an earlier checkpoint redoes them)."""
        kept = [r for r in self.read() if r["env_steps"] <= env_steps]
        self.path.write_text("".join(json.dumps(r) + "\n" for r in kept))
