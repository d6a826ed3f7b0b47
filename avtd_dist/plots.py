"""Pictures of a run: PNGs from metrics.jsonl (`avtd-dist plot`) and a TensorBoard sink."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from avtd_dist import rundir
from avtd_dist.config import ConfigError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PLOTS = "plots"


def load_records(run_dir: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The resolved config (as a dict) and the metrics.jsonl records of a run directory."""
    run_dir = Path(run_dir)
    if not (run_dir / rundir.CONFIG).is_file():
        raise ConfigError("run_dir", f"{run_dir} is not a run directory (no {rundir.CONFIG})")
    config = json.loads((run_dir / rundir.CONFIG).read_text())
    records = rundir.MetricsLog(run_dir).read()
    if not records:
        raise ConfigError("run_dir", f"{run_dir / rundir.METRICS} holds no evaluation yet; nothing to plot")
    return config, records


def _series(records: Sequence[Mapping[str, Any]], agent: str, field: str) -> np.ndarray:
    """One agent's field over the records; null (not measured) becomes NaN, which breaks the line."""
    out = []
    for r in records:
        value = r.get("agents", {}).get(agent, {}).get(field)
        out.append(math.nan if value is None else float(value))
    return np.asarray(out, np.float64)


def _figure(width: float = 8.0, height: float = 4.5) -> Figure:
    # Figure without pyplot: the Agg canvas, no global state, no display needed.
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _colors(agents: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {a: cmap(i % 10) for i, a in enumerate(agents)}


def figure_eval_return(config: Mapping[str, Any], records: Sequence[Mapping[str, Any]]) -> Figure:
    """Eval return of AVTD (the selected agent's deterministic policy) and of every evaluated agent."""
    agents, colors = list(config["agents"]), _colors(config["agents"])
    steps = np.asarray([r["env_steps"] for r in records])
    fig = _figure()
    ax = fig.add_subplot()
    for agent in agents:
        ys = _series(records, agent, "eval_return")
        if np.isfinite(ys).any():
            ax.plot(steps, ys, "o-", ms=3, lw=1, alpha=0.8, color=colors[agent], label=agent)
    avtd = np.asarray([math.nan if r.get("eval_return") is None else r["eval_return"] for r in records])
    ax.plot(steps, avtd, "-", lw=2.5, color="black", label="AVTD (selected agent)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"eval return ({config.get('eval_episodes', '?')} episodes, deterministic)")
    ax.set_title(f"{config['env']}: evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="best")
    return fig


def figure_valid_td(config: Mapping[str, Any], records: Sequence[Mapping[str, Any]]) -> Figure:
    """Validation TD error per agent on a log scale (the overfitting signal AVTD selects on)."""
    agents, colors = list(config["agents"]), _colors(config["agents"])
    steps = np.asarray([r["env_steps"] for r in records])
    fig = _figure()
    ax = fig.add_subplot()
    plotted = False
    for agent in agents:
        ys = _series(records, agent, "valid_td")
        ys[ys <= 0] = math.nan  # A log axis cannot show 0; an exact 0 TD error is not a real measurement.
        if np.isfinite(ys).any():
            ax.plot(steps, ys, "o-", ms=3, lw=1.5, color=colors[agent], label=agent)
            plotted = True
    if plotted:
        ax.set_yscale("log")
        ax.legend(fontsize=9, loc="best")
    else:
        ax.text(0.5, 0.5, "no held-out episode yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("validation TD error (MSE on D_heldout)")
    ax.set_title(f"{config['env']}: validation TD error per agent")
    ax.grid(alpha=0.3, which="both")
    return fig


def figure_selection(config: Mapping[str, Any], records: Sequence[Mapping[str, Any]]) -> Figure:
    """Top: fraction of env steps each agent acted so far, as logged. Bottom: the greedy agent at each evaluation."""
    agents, colors = list(config["agents"]), _colors(config["agents"])
    steps = np.asarray([r["env_steps"] for r in records])
    fig = _figure(8.0, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    fracs = np.nan_to_num(np.stack([_series(records, a, "selected_frac") for a in agents]))
    # Each record covers the steps since the previous one: draw it over (previous, this], from step 0.
    top.stackplot(np.concatenate([[0], steps]), np.concatenate([fracs[:, :1], fracs], axis=1), labels=agents,
                  colors=[colors[a] for a in agents], alpha=0.85, step="pre")
    top.set_ylim(0, 1)
    top.set_ylabel("fraction of env steps acted\n(cumulative, as logged)")
    top.set_title(f"{config['env']}: agent selection")
    top.legend(fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    index = {a: i for i, a in enumerate(agents)}
    greedy = np.asarray([math.nan if r.get("greedy_agent") is None else index[r["greedy_agent"]] for r in records])
    bottom.step(steps, greedy, where="post", color="0.4", lw=1)
    for agent in agents:
        mask = greedy == index[agent]
        bottom.scatter(steps[mask], greedy[mask], color=colors[agent], s=20, zorder=3)
    bottom.set_yticks(range(len(agents)), agents, fontsize=9)
    bottom.set_ylim(-0.5, len(agents) - 0.5)
    bottom.set_ylabel("greedy agent")
    bottom.set_xlabel("environment steps")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    return fig


def plot_run(run_dir: str | Path, out: str | Path | None = None) -> list[Path]:
    """Writes eval_return.png, valid_td.png and selection.png into `out` (default RUN_DIR/plots/)."""
    config, records = load_records(run_dir)
    out = Path(run_dir) / PLOTS if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, make in (("eval_return", figure_eval_return), ("valid_td", figure_valid_td),
                       ("selection", figure_selection)):
        paths.append(out / f"{name}.png")
        make(config, records).savefig(paths[-1], dpi=120)
    return paths


# Per-agent metrics charted with the agents overlaid (TensorBoard's custom scalars: one chart per metric).
AGENT_CHARTS = ("valid_td", "train_td", "q_gap", "eval_return", "mc_bias", "critic_loss", "actor_loss", "alpha",
                "entropy", "selected_frac", "updates", "resets")


class TensorBoardSink:
    """A MetricsLog sink writing every record to TensorBoard event files in the run directory (step = env
    steps): per agent `<metric>/<agent>` (charted with the agents overlaid under "AVTD"), the selected
    agent's return `avtd/eval_return`, the selected agent (`avtd/greedy_agent`: its index, and as text),
    `run/env_steps_per_s` and `run/updates_per_s` between records, the counts of `run/*`, and, once, the
    config as text and as hyperparameters (TensorBoard's HPARAMS tab, with `avtd/eval_return`).

    Args:
        run_dir: where the event files go (`tensorboard --logdir runs/` then shows one run per directory).
        purge_step: on resume, the first env step redone; TensorBoard hides events logged at or after
            it by the interrupted run, as metrics.jsonl drops its lines past the checkpoint.
        config: the run's config (its text and hyperparameters; the agents' order for the greedy index).
    """

    def __init__(self, run_dir: str | Path, purge_step: int | None = None, config: Any = None) -> None:
        import importlib.util

        self.writer: Any = None
        self.previous: tuple[int, float, int] | None = None  # (env steps, wall time, updates) of the last record.
        self.agents: list[str] = list(config.agents) if config is not None else []
        if importlib.util.find_spec("tensorboard") is None:  # Not installed: a run goes on without events.
            print("avtd-dist: TensorBoard events are not written: they need the [observability] extra "
                  "(pip install 'avtd-dist[observability]')", file=sys.stderr)
            return
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(run_dir), purge_step=purge_step)
        self.writer.add_custom_scalars({"AVTD": {m: ["Multiline", [f"^{m}/"]] for m in AGENT_CHARTS}})
        if config is not None and purge_step is None:
            self._write_config(config)

    def _write_config(self, config: Any) -> None:
        from torch.utils.tensorboard.summary import hparams

        data = config.to_dict()
        self.writer.add_text("config", "```json\n" + json.dumps(data, indent=2) + "\n```", 0)
        flat: dict[str, Any] = {}

        def walk(prefix: str, value: Any) -> None:
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f"{prefix}{k}." if isinstance(v, dict) else f"{prefix}{k}", v)
            elif isinstance(value, (bool, int, float, str)):
                flat[prefix.rstrip(".")] = value
            elif value is not None:
                flat[prefix.rstrip(".")] = json.dumps(value)

        walk("", data)
        # Into this run's own event file (SummaryWriter.add_hparams would open a run of its own).
        for summary in hparams(flat, {"avtd/eval_return": float("nan")}):
            self.writer.file_writer.add_summary(summary)

    def __call__(self, record: Mapping[str, Any]) -> None:
        if self.writer is None:
            return
        step = int(record["env_steps"])
        scalars: dict[str, Any] = scalars_of(record, self.agents)
        agents = record.get("agents", {})
        greedy = record.get("greedy_agent")
        self.writer.add_text("avtd/greedy_agent", str(greedy), step)
        updates = sum(int(a.get("updates") or 0) for a in agents.values())
        wall = record.get("wall_time_s")
        if isinstance(wall, (int, float)):
            if self.previous is not None and wall > self.previous[1] and step > self.previous[0]:
                dt = wall - self.previous[1]
                scalars["run/env_steps_per_s"] = (step - self.previous[0]) / dt
                scalars["run/updates_per_s"] = (updates - self.previous[2]) / dt
            self.previous = (step, float(wall), updates)
        for tag, value in scalars.items():
            if math.isfinite(value):
                self.writer.add_scalar(tag, float(value), step)
        self.writer.flush()  # One record per evaluation: cheap, and a crash loses nothing.

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def scalars_of(record: Mapping[str, Any], agents: Sequence[str]) -> dict[str, float]:
    """A metrics record as flat named numbers: `avtd/eval_return`, `run/<count>`, `<metric>/<agent>`, and
    the selected agent's index `avtd/greedy_agent` (finite values only)."""
    out: dict[str, Any] = {"avtd/eval_return": record.get("eval_return")}
    for key in ("train_transitions", "heldout_transitions", "train_episodes", "heldout_episodes",
                "nan_rejections"):
        out[f"run/{key}"] = record.get(key)
    for agent, fields in record.get("agents", {}).items():
        for field, value in fields.items():
            out[f"{field}/{agent}"] = value
    greedy = record.get("greedy_agent")
    order = list(agents) or list(record.get("agents", {}))
    if greedy is not None and greedy in order:
        out["avtd/greedy_agent"] = order.index(greedy)
    return {k: float(v) for k, v in out.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


class WandbSink:
    """A MetricsLog sink logging every record to Weights & Biases (step = env steps): the same names as
    TensorBoard's, the config as the run's config. One W&B run per run directory (a resume continues it).

    Args:
        config: the run's config (`wandb_project` names the project).
        run_dir: the run directory; W&B's files go to RUN_DIR/wandb.
    """

    def __init__(self, config: Any, run_dir: str | Path) -> None:
        import hashlib

        import wandb

        run_dir = Path(run_dir)
        run_id = hashlib.sha1(str(run_dir.resolve()).encode()).hexdigest()[:16]  # Stable: resume continues it.
        self.agents = list(config.agents)
        self.run = wandb.init(project=config.wandb_project, name=run_dir.name, id=run_id, resume="allow",
                              dir=str(run_dir), config=config.to_dict(), reinit="create_new")

    def __call__(self, record: Mapping[str, Any]) -> None:
        data: dict[str, Any] = dict(scalars_of(record, self.agents))
        data["avtd/greedy_agent_name"] = str(record.get("greedy_agent"))
        self.run.log(data, step=int(record["env_steps"]))

    def close(self) -> None:
        self.run.finish()


def record_sinks(config: Any, run_dir: str | Path, purge_step: int | None) -> list[Any]:
    """The sinks every backend gives its metrics log beside metrics.jsonl: TensorBoard, and W&B when
    `config.wandb_project` is set. Each has close()."""
    sinks: list[Any] = [TensorBoardSink(run_dir, purge_step=purge_step, config=config)]
    if getattr(config, "wandb_project", None):
        sinks.append(WandbSink(config, run_dir))
    return sinks
