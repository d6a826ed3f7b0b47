"""Reads run directories into records and writes tables (Markdown + CSV) and plots."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig


def method_label(config: ExperimentConfig) -> str:
    """The name a run's method goes by in the tables, from its selection rule."""
    sel = config.avtd.selection
    if sel.startswith("fixed:"):
        return sel[len("fixed:"):]
    return {"valid_td": "AVTD", "train_td": "AVTD (train TD)", "q_gap": "Q-gap",
            "random": "uniform ensemble"}.get(sel, sel)


def run_dirs(paths: Sequence[str | Path]) -> list[Path]:
    """The run directories `paths` name: each path itself if it is one, else those found under it."""
    dirs: list[Path] = []
    for p in map(Path, paths):
        dirs += [p] if (p / rundir.CONFIG).is_file() else sorted(c.parent for c in p.rglob(rundir.CONFIG))
    return dirs


def load_runs(paths: Sequence[str | Path]) -> list[dict[str, Any]]:
    """One record per evaluation of each run directory under `paths`: env, method, seed, step, eval_return.

    A path is a run directory or a folder searched recursively for them.
    """
    records = []
    for d in run_dirs(paths):
        config = rundir.open_existing(d)
        for line in rundir.MetricsLog(d).read():
            if line.get("eval_return") is not None:
                records.append({"env": config.env, "method": method_label(config), "seed": config.seed,
                                "step": int(line["env_steps"]), "eval_return": float(line["eval_return"]),
                                "greedy_agent": line.get("greedy_agent"), "run_dir": str(d)})
    return records


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def write_table(rows: Sequence[dict[str, Any]], path: Path, columns: Sequence[str] | None = None,
                pm: dict[str, str] | None = None, titles: dict[str, str] | None = None) -> str:
    """Writes PATH.csv (all columns) and PATH.md (with `value ± se` cells for the pairs in `pm`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(columns or (rows[0].keys() if rows else []))
    with path.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()) if rows else columns)
        w.writeheader()
        w.writerows(rows)
    pm, titles = pm or {}, titles or {}
    shown = [c for c in columns if c not in pm.values()]
    lines = ["| " + " | ".join(titles.get(c, c) for c in shown) + " |", "|" + "---|" * len(shown)]
    for r in rows:
        cells = [f"{_fmt(r[c])} ± {_fmt(r[pm[c]])}" if c in pm else _fmt(r[c]) for c in shown]
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    path.with_suffix(".md").write_text(text)
    return text


def _plt():  # noqa: ANN202
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """One panel per task: each method's return, mean ± SE over seeds, against env steps."""
    plt = _plt()
    envs = sorted({r["env"] for r in records})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        cell: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in records:
            if r["env"] == env:
                cell[r["method"]][r["step"]].append(r["eval_return"])
        for method, steps in sorted(cell.items()):
            x = np.array(sorted(steps))
            v = [np.array(steps[s]) for s in x]
            mean = np.array([a.mean() for a in v])
            se = np.array([a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else 0.0 for a in v])
            ax.plot(x, mean, label=method, lw=1.5, ls="-" if method.startswith(("AVTD", "Q-gap", "uniform")) else "--")
            ax.fill_between(x, mean - se, mean + se, alpha=0.15)
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("return")
    axes[0][-1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_score_curve(curve: Sequence[dict[str, Any]], path: Path) -> Path:
    """The aggregated normalized score (IQM and 95 % stratified-bootstrap CI) against env steps."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for method in sorted({r["method"] for r in curve}):
        rows = [r for r in curve if r["method"] == method]
        x = [r["step"] for r in rows]
        ax.plot(x, [r["iqm"] for r in rows], label=method)
        ax.fill_between(x, [r["ci_low"] for r in rows], [r["ci_high"] for r in rows], alpha=0.15)
    ax.set_xlabel("env steps")
    ax.set_ylabel("IQM normalized score")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_tandem(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """Per task × agent × mode: return and the four diagnostics against replayed steps, one line per UTD."""
    plt = _plt()
    keys = ("eval_return", "train_td", "valid_td", "q_gap", "mc_bias")
    units = sorted({(r["env"], r["agent"], r["mode"]) for r in records})
    fig, axes = plt.subplots(len(units), len(keys), figsize=(3.2 * len(keys), 2.6 * len(units)), squeeze=False)
    for row, (env, agent, mode) in zip(axes, units, strict=True):
        sel = [r for r in records if (r["env"], r["agent"], r["mode"]) == (env, agent, mode)]
        for utd in sorted({r["utd"] for r in sel}):
            by_step: dict[int, list[dict[str, Any]]] = defaultdict(list)
            for r in sel:
                if r["utd"] == utd:
                    by_step[r["step"]].append(r)
            x = sorted(by_step)
            for ax, k in zip(row, keys, strict=True):
                ax.plot(x, [np.nanmean([np.nan if r[k] is None else r[k] for r in by_step[s]]) for s in x],
                        label=f"UTD {utd}")
        for ax, k in zip(row, keys, strict=True):
            ax.set_title(f"{env} {mode}\n{agent}: {k}", fontsize=8)
            if k.endswith("_td"):
                ax.set_yscale("log")
        row[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
