"""Rank tables: which configuration a metric picks (paper, Table 2) and how methods rank (Table 1).

Ranks follow the paper: 1 is the best return; ties share the average rank.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from scipy.stats import rankdata

# How each metric picks a configuration (lowest score wins). ΔQ: the least action-distribution
# overestimation, as the q_gap selection of AVTD; MC bias: the Q-function closest to the true Q^π,
# so the smallest |bias| (the paper does not say; an under-estimate is as wrong as an over-estimate).
SELECTION_SCORES: dict[str, Callable[[float], float]] = {
    "q_gap": lambda v: v,
    "mc_bias": abs,
    "train_td": lambda v: v,
    "valid_td": lambda v: v,
}
METRIC_TITLES = {"q_gap": "ΔQ", "mc_bias": "MC bias", "train_td": "Train. TD", "valid_td": "Valid. TD"}


def return_ranks(returns: Sequence[float]) -> np.ndarray:
    """Rank of each return among `returns`: 1 = highest; ties get the average rank."""
    return rankdata(-np.asarray(returns, np.float64), method="average")


def mean_se(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, standard error (sample std / √n; NaN for n = 1) and n."""
    v = np.asarray(list(values), np.float64)
    if len(v) == 0:
        return math.nan, math.nan, 0
    se = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else math.nan
    return float(np.mean(v)), se, len(v)


def _finite(x: Any) -> bool:
    return x is not None and math.isfinite(float(x))


def selection_ranks(records: Sequence[dict[str, Any]], metrics: Sequence[str] = tuple(SELECTION_SCORES),
                    config_key: str = "utd", unit_keys: Sequence[str] = ("env", "seed", "agent", "mode"),
                    step_key: str = "step") -> dict[str, dict[tuple, float]]:
    """Table 2's raw numbers: per metric and unit, the average rank of the configuration the metric picks.

    At every evaluation step of a unit (a task × seed × agent × mode), each metric picks the
    configuration (a UTD) with the lowest score; that configuration's rank in return among all
    configurations is averaged over the unit's evaluation steps. A step counts only where every
    configuration the unit ran has exactly one record with a return (and, for a metric, a finite
    value of it), and not before any update; a unit of fewer than two configurations ranks nothing.

    Returns:
        {metric: {unit: average rank}}.
    """
    by_step: dict[tuple, dict[tuple, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        unit = tuple(r.get(k) for k in unit_keys)
        by_step[unit][r[step_key]].append(r)
    out: dict[str, dict[tuple, float]] = {m: {} for m in metrics}
    for unit, steps in by_step.items():
        per_metric: dict[str, list[float]] = {m: [] for m in metrics}
        unit_configs = sorted({r[config_key] for rows in steps.values() for r in rows})  # Every UTD it ran.
        if len(unit_configs) < 2:
            continue
        for rows in steps.values():
            if sorted(r[config_key] for r in rows) != unit_configs:
                continue  # A step where some configuration has no record (or two) ranks nothing.
            if not all(_finite(r["eval_return"]) for r in rows):
                continue
            if all(r.get("updates", 1) == 0 for r in rows):
                continue  # Before the first update every UTD is the same network: nothing to select.
            ranks = return_ranks([r["eval_return"] for r in rows])
            for m in metrics:
                if not all(_finite(r.get(m)) for r in rows):
                    continue
                scores = [SELECTION_SCORES[m](float(r[m])) for r in rows]
                per_metric[m].append(float(ranks[int(np.argmin(scores))]))
        for m, values in per_metric.items():
            if values:
                out[m][unit] = float(np.mean(values))
    return out


def selection_table(records: Sequence[dict[str, Any]], metrics: Sequence[str] = tuple(SELECTION_SCORES),
                    **kwargs: Any) -> list[dict[str, Any]]:
    """Table 2: one row per task and one over all tasks; mean ± SE over the units (seeds × tasks)."""
    raw = selection_ranks(records, metrics, **kwargs)
    envs = sorted({unit[0] for per in raw.values() for unit in per})
    rows = []
    for label, keep in [*((e, (lambda u, e=e: u[0] == e)) for e in envs), ("all tasks", lambda u: True)]:
        row: dict[str, Any] = {"tasks": label}
        for m in metrics:
            mean, se, n = mean_se(v for u, v in raw[m].items() if keep(u))
            row[m], row[f"{m}_se"], row["n"] = mean, se, max(n, row.get("n", 0))
        rows.append(row)
    return rows


def method_ranks(records: Sequence[dict[str, Any]], max_step: int | None = None, method_key: str = "method",
                 step_key: str = "step") -> dict[str, dict[Any, float]]:
    """Table 1's raw numbers: per method and seed, its rank in return averaged over tasks and steps.

    At each (task, seed, step ≤ max_step) where every method of the task (every method with a record
    on that task) has a return, those methods are ranked by return; a seed's value is the mean over
    its tasks and steps. A method that never ran on a task is left out of that task's ranks; a task
    with a single method ranks nothing.

    Returns:
        {method: {seed: average rank}}.
    """
    methods = sorted({r[method_key] for r in records})
    task_methods: dict[Any, set[str]] = defaultdict(set)
    cells: dict[tuple, dict[str, float]] = defaultdict(dict)
    for r in records:
        if max_step is not None and r[step_key] > max_step:
            continue
        task_methods[r["env"]].add(r[method_key])
        if _finite(r["eval_return"]):
            cells[(r["env"], r["seed"], r[step_key])][r[method_key]] = float(r["eval_return"])
    per_seed: dict[str, dict[Any, list[float]]] = {m: defaultdict(list) for m in methods}
    for (env, seed, _), returns in cells.items():
        present = sorted(task_methods[env])
        if len(present) < 2 or set(returns) != set(present):
            continue  # One method alone has nothing to rank against.
        ranks = return_ranks([returns[m] for m in present])
        for m, rank in zip(present, ranks, strict=True):
            per_seed[m][seed].append(float(rank))
    return {m: {s: float(np.mean(v)) for s, v in seeds.items()} for m, seeds in per_seed.items()}


def method_table(records: Sequence[dict[str, Any]], max_step: int | None = None,
                 **kwargs: Any) -> list[dict[str, Any]]:
    """Table 1: per method, the mean ± SE over seeds of its average rank (best first)."""
    raw = method_ranks(records, max_step, **kwargs)
    rows = []
    for m, seeds in raw.items():
        mean, se, n = mean_se(seeds.values())
        rows.append({"method": m, "avg_rank": mean, "avg_rank_se": se, "seeds": n})
    return sorted(rows, key=lambda r: (math.isnan(r["avg_rank"]), r["avg_rank"]))
