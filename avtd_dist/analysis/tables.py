"""Builds every table and plot of a study from run directories and tandem logs into one folder."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avtd_dist.analysis import aggregate, ranks, report
from avtd_dist.analysis.tandem import LOG, read_log
from avtd_dist.config import ConfigError
from avtd_dist.specs import PAPER_AGENTS

PAPER_TABLE1 = (*PAPER_AGENTS, "Q-gap", "AVTD")


def tandem_files(paths: Sequence[str | Path]) -> list[Path]:
    """Every tandem.jsonl `paths` name (files, or folders searched recursively)."""
    return [f for p in map(Path, paths) for f in ([p] if p.is_file() else sorted(p.rglob(LOG)))]


def tandem_records(paths: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Records of every tandem.jsonl under `paths` (files or folders, searched recursively)."""
    return [r for f in tandem_files(paths) for r in read_log(f)]


def check_inputs(run_paths: Sequence[str | Path], tandem_paths: Sequence[str | Path]) -> None:
    """ConfigError naming the flag (runs, tandem) for a path that is missing or holds nothing to read."""
    for flag, paths, find, what in (("runs", run_paths, report.run_dirs, "run directory"),
                                    ("tandem", tandem_paths, tandem_files, LOG)):
        for p in map(Path, paths):
            if not p.exists():
                raise ConfigError(flag, f"{p}: no such file or directory")
            if not find([p]):
                raise ConfigError(flag, f"{p}: holds no {what}")


def build(run_paths: Sequence[str | Path], tandem_paths: Sequence[str | Path], out: str | Path,
          normalize: aggregate.Normalization = "max", max_step: int | None = None, plots: bool = True,
          reps: int = 2000, table2_modes: Sequence[str] | None = None) -> dict[str, str]:
    """Writes Table 1, the aggregate score, Table 2 (Markdown + CSV) and the plots; returns the Markdown.

    Every input is read and checked (paths, the normalization) before anything is written.
    table2_modes: the replay modes Table 2 ranks over (None: all; the paper's is shuffled only);
    the tandem plot shows every mode.
    """
    check_inputs(run_paths, tandem_paths)
    runs = report.load_runs(run_paths) if run_paths else []
    tandem = tandem_records(tandem_paths) if tandem_paths else []
    if runs:
        aggregate.normalizers(runs, normalize, max_step)  # Raises for `max` on non-positive returns.
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    texts: dict[str, str] = {}
    if runs:
        t1 = ranks.method_table(runs, max_step)
        texts["table1"] = report.write_table(
            t1, out / "table1_method_rank", ["method", "avg_rank", "seeds"], pm={"avg_rank": "avg_rank_se"},
            titles={"avg_rank": "avg. rank ± SE (over seeds)"})
        # The paper's Table 1 ranks seven methods: the five regularizers, Q-gap and AVTD.
        paper = [r for r in runs if r["method"] in PAPER_TABLE1]
        if {r["method"] for r in paper} == set(PAPER_TABLE1):
            texts["table1_paper"] = report.write_table(
                ranks.method_table(paper, max_step), out / "table1_paper_methods", ["method", "avg_rank", "seeds"],
                pm={"avg_rank": "avg_rank_se"}, titles={"avg_rank": "avg. rank ± SE (over seeds)"})
        agg = aggregate.aggregate_table(runs, normalize, max_step, reps=reps)
        texts["aggregate"] = report.write_table(
            agg, out / "aggregate_score", ["method", "iqm", "ci_low", "ci_high", "mean", "runs", "tasks"],
            titles={"iqm": "IQM", "ci_low": "95% CI low", "ci_high": "95% CI high", "mean": "mean"})
        curve = aggregate.score_curve(runs, normalize, max_step, reps=min(reps, 1000))
        report.write_table(curve, out / "aggregate_curve")
        per_task = _final_returns(runs, max_step)
        texts["returns"] = report.write_table(per_task, out / "returns_per_task", pm={"return": "return_se"},
                                              titles={"return": "mean return over steps ± SE (seeds)"})
        if plots:
            report.plot_learning_curves(runs, out / "learning_curves.png")
            report.plot_score_curve(curve, out / "aggregate_curve.png")
    if tandem:
        t2 = ranks.selection_table([r for r in tandem if table2_modes is None or r["mode"] in table2_modes])
        metrics = list(ranks.SELECTION_SCORES)
        texts["table2"] = report.write_table(
            t2, out / "table2_selection_rank", ["tasks", *metrics, "n"], pm={m: f"{m}_se" for m in metrics},
            titles={**ranks.METRIC_TITLES, "n": "units (seeds × tasks × modes)"})
        scale = critic_scale(tandem)
        if scale:
            texts["critic_scale"] = report.write_table(
                scale, out / "critic_scale", ["task", "mode", "utd", "agent", "step", "valid_td", "zero_td",
                                               "target_var", "valid_over_var", "q_abs", "target_abs", "n"],
                pm={"valid_td": "valid_td_se", "valid_over_var": "valid_over_var_se"},
                titles={"valid_td": "validation TD", "zero_td": "E[r²] (Q ≡ 0)", "target_var": "Var[y]",
                        "valid_over_var": "validation TD / Var[y]", "q_abs": "mean |Q|",
                        "target_abs": "mean |y|", "n": "seeds"})
        if plots:
            report.plot_tandem(tandem, out / "tandem.png")
    return texts


def critic_scale(tandem: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Is each tandem critic scale-starved? Per task × mode × UTD × agent at its last evaluation, over
    seeds: the validation TD beside the held-out split's E[r²] (the TD error of Q ≡ 0) and its targets'
    variance (that of the best constant Q), and the critics' mean |Q| beside the targets' mean |y|.
    Empty for logs made before these figures were recorded."""
    last: dict[tuple, dict[Any, dict[str, Any]]] = {}
    for r in tandem:
        if r.get("target_var") is None:
            continue
        key = (r["env"], r["mode"], r["utd"], r["agent"])
        seen = last.setdefault(key, {})
        if r["seed"] not in seen or r["step"] > seen[r["seed"]]["step"]:
            seen[r["seed"]] = r
    rows = []
    for (env, mode, utd, agent), by_seed in sorted(last.items()):
        rs = list(by_seed.values())
        valid, valid_se, n = ranks.mean_se(r["valid_td"] for r in rs)
        ratio, ratio_se, _ = ranks.mean_se(r["valid_td"] / r["target_var"] for r in rs)
        row = {"task": env, "mode": mode, "utd": utd, "agent": agent, "step": max(r["step"] for r in rs),
               "valid_td": valid, "valid_td_se": valid_se, "valid_over_var": ratio, "valid_over_var_se": ratio_se,
               "n": n}
        for k in ("zero_td", "target_var", "q_abs", "target_abs"):
            row[k] = ranks.mean_se(r[k] for r in rs)[0]
        rows.append(row)
    return rows


def _final_returns(runs: Sequence[dict[str, Any]], max_step: int | None) -> list[dict[str, Any]]:
    """Per task and method: the return averaged over the evaluation steps, mean ± SE over seeds."""
    cell: dict[tuple, dict[Any, list[float]]] = {}
    for r in runs:
        if max_step is None or r["step"] <= max_step:
            cell.setdefault((r["env"], r["method"]), {}).setdefault(r["seed"], []).append(r["eval_return"])
    rows = []
    for (env, method), seeds in sorted(cell.items()):
        mean, se, n = ranks.mean_se(sum(v) / len(v) for v in seeds.values())
        rows.append({"task": env, "method": method, "return": mean, "return_se": se, "seeds": n})
    return rows
