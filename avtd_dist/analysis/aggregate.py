"""The aggregated normalized score (paper, Appendix "Aggregated performance computation").

Returns are normalized per task by the best seed-averaged return of any method at any step; the
interquartile mean (IQM) over all runs × tasks and its stratified bootstrap confidence interval
follow Agarwal et al. (2021). rliable 1.2.0, the reference implementation, does not import with
pandas 3 (through arch), so the same estimators are written here with numpy and SciPy: IQM is
`scipy.stats.trim_mean(·, 0.25)` over the flattened scores, as rliable computes it, and the interval
is the percentile interval of a bootstrap that resamples runs with replacement within each task.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from scipy.stats import trim_mean

Normalization = Literal["max", "minmax"]


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all the scores: the mean of the middle 50 % (25 % cut at each end)."""
    return float(trim_mean(np.asarray(scores, np.float64).ravel(), 0.25))


def stratified_bootstrap_ci(columns: Sequence[np.ndarray], reps: int = 2000, alpha: float = 0.05,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile CI of the IQM when each task's runs are resampled with replacement within the task.

    Args:
        columns: one array of run scores per task (tasks may have different run counts).
        reps: bootstrap replicates.
        alpha: 1 − confidence level.
        seed: the bootstrap's generator seed.
    """
    rng = np.random.default_rng(seed)
    draws = [np.asarray(c, np.float64)[rng.integers(0, len(c), size=(reps, len(c)))] for c in columns if len(c)]
    if not draws:
        return math.nan, math.nan
    stats = trim_mean(np.concatenate(draws, axis=1), 0.25, axis=1)
    lo, hi = np.percentile(stats, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return float(lo), float(hi)


def normalizers(records: Sequence[dict[str, Any]], how: Normalization = "max",
                max_step: int | None = None) -> dict[str, tuple[float, float]]:
    """Per task, (low, high) with normalized = (return − low) / (high − low).

    high is the best seed-averaged return of any method at any step (paper); low is 0 for `max`
    (the paper's rule, for tasks with positive returns) or the worst seed-averaged return for
    `minmax` (for tasks with negative returns, e.g. Pendulum).
    """
    cell: dict[tuple, list[float]] = defaultdict(list)
    for r in records:
        if max_step is None or r["step"] <= max_step:
            cell[(r["env"], r["method"], r["step"])].append(float(r["eval_return"]))
    means: dict[str, list[float]] = defaultdict(list)
    for (env, _, _), values in cell.items():
        means[env].append(float(np.mean(values)))
    out = {}
    for env, m in means.items():
        high, low = max(m), (0.0 if how == "max" else min(m))
        if how == "max" and high <= 0:
            raise ValueError(f"{env}: best mean return {high:.4g} ≤ 0, so dividing by it is meaningless; "
                             "use --normalize minmax")
        out[env] = (low, high if high > low else low + 1.0)
    return out


def normalized_scores(records: Sequence[dict[str, Any]], how: Normalization = "max",
                      max_step: int | None = None) -> dict[str, dict[str, dict[Any, float]]]:
    """{method: {task: {seed: mean normalized return over the steps ≤ max_step}}}."""
    norm = normalizers(records, how, max_step)
    acc: dict[str, dict[str, dict[Any, list[float]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for r in records:
        if max_step is None or r["step"] <= max_step:
            low, high = norm[r["env"]]
            acc[r["method"]][r["env"]][r["seed"]].append((float(r["eval_return"]) - low) / (high - low))
    return {m: {e: {s: float(np.mean(v)) for s, v in seeds.items()} for e, seeds in envs.items()}
            for m, envs in acc.items()}


def aggregate_table(records: Sequence[dict[str, Any]], how: Normalization = "max", max_step: int | None = None,
                    reps: int = 2000, seed: int = 0) -> list[dict[str, Any]]:
    """Per method: IQM of its per-run normalized score (mean over the first max_step steps), 95 % CI, mean."""
    rows = []
    for method, envs in normalized_scores(records, how, max_step).items():
        columns = [np.array(list(seeds.values())) for _, seeds in sorted(envs.items())]
        flat = np.concatenate(columns)
        lo, hi = stratified_bootstrap_ci(columns, reps, seed=seed)
        rows.append({"method": method, "iqm": iqm(flat), "ci_low": lo, "ci_high": hi, "mean": float(np.mean(flat)),
                     "runs": len(flat), "tasks": len(columns)})
    return sorted(rows, key=lambda r: -r["iqm"])


def score_curve(records: Sequence[dict[str, Any]], how: Normalization = "max", max_step: int | None = None,
                reps: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    """The sample-efficiency curve: per method and step ≤ max_step, the IQM of normalized returns and its CI.

    It normalizes as aggregate_table does with the same max_step, so the curve and the table agree.
    """
    norm = normalizers(records, how, max_step)
    cells: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if max_step is not None and r["step"] > max_step:
            continue
        low, high = norm[r["env"]]
        cells[(r["method"], r["step"])][r["env"]].append((float(r["eval_return"]) - low) / (high - low))
    rows = []
    for (method, step), envs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        columns = [np.array(v) for _, v in sorted(envs.items())]
        lo, hi = stratified_bootstrap_ci(columns, reps, seed=seed)
        rows.append({"method": method, "step": step, "iqm": iqm(np.concatenate(columns)), "ci_low": lo, "ci_high": hi})
    return rows
