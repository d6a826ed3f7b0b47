"""What pruning would have done to recorded runs: `avtd-dist analyze prune RUNS_DIR`.

Every run under RUNS_DIR that trained all its agents to the end (avtd.prune none) and recorded its
validation TD per held-out block (`valid_td_blocks`, written whenever all of D_heldout is measured)
is replayed through the pruning rule (avtd_dist/pruning.py): at each point of `prune_at`, the rule
sees the last record at or before it, protects the agent selected then, and retires what it rules
out. Per run it reports which agents would have been retired and when, whether one of them is the
agent the full run ended up selecting (a wrong prune), and the share of agent-updates saved (each
retired agent's updates after its retirement point, over all agents' updates). The online rule runs
at the exact step on the whole held-out set; the replay uses the evaluation records, so its points
fall on the evaluations before them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig
from avtd_dist.pruning import halving, prune_steps


def find_runs(root: Path) -> list[Path]:
    """Run directories under `root` (itself included): those with a config and metrics records."""
    root = Path(root)
    found = [p.parent for p in sorted(root.rglob(rundir.CONFIG)) if (p.parent / rundir.METRICS).exists()]
    return found


def replay_run(run_dir: Path, prune_at: Sequence[float], confidence: float, min_agents: int) -> dict[str, Any]:
    """The rule over one run's records (module docstring); `skipped` says why a run could not be replayed."""
    config = ExperimentConfig.load(Path(run_dir) / rundir.CONFIG)
    records = rundir.MetricsLog(run_dir).read()
    out: dict[str, Any] = {"run": str(run_dir), "agents": list(config.agents)}
    if config.avtd.prune != "none":
        return {**out, "skipped": "the run was pruned online (its pruning.jsonl has the decisions)"}
    if not records:
        return {**out, "skipped": "no records"}
    if any("valid_td_blocks" not in a for r in records for a in r["agents"].values()):
        return {**out, "skipped": "its records have no valid_td_blocks (avtd.valid_samples was set, or an older "
                                  "release wrote them)"}
    names = list(config.agents)
    final = records[-1]
    final_updates = {n: int(final["agents"][n]["updates"]) for n in names}
    active = set(range(len(names)))
    retired: dict[str, dict[str, Any]] = {}
    decisions = []
    for point in prune_steps(prune_at, config.steps, config.avtd.validate_every):
        before = [r for r in records if r["env_steps"] <= point]
        if not before:
            decisions.append({"point": point, "reason": "no record yet"})
            continue
        rec = before[-1]
        if rec["train_transitions"] <= config.warmup:
            decisions.append({"point": point, "record": rec["env_steps"], "reason": "no updates yet"})
            continue
        blocks = {a: np.asarray(rec["agents"][names[a]]["valid_td_blocks"], np.float64) for a in sorted(active)}
        greedy = rec["greedy_agent"]
        protected = [names.index(greedy)] if greedy is not None else []
        if config.avtd.selection.startswith("fixed:"):
            protected.append(names.index(config.avtd.selection[len("fixed:"):]))
        d = halving(rec["env_steps"], blocks, protected, min_agents, confidence,
                    np.random.default_rng([config.seed, 11, point]))
        decisions.append({"point": point, "record": rec["env_steps"], "retired": [names[a] for a in d.retired],
                          "best": None if d.best is None else names[d.best], "reason": d.reason})
        for a in d.retired:
            active.discard(a)
            retired[names[a]] = {"env_steps": rec["env_steps"], "updates": int(rec["agents"][names[a]]["updates"])}
    total = sum(final_updates.values())
    saved = sum(final_updates[n] - r["updates"] for n, r in retired.items())
    return {**out, "final_greedy": final["greedy_agent"], "retired": retired, "decisions": decisions,
            "retired_final_greedy": final["greedy_agent"] in retired,
            "updates_total": total, "updates_saved": saved, "saved_fraction": saved / total if total else 0.0}


def analyze(root: Path, prune_at: Sequence[float], confidence: float, min_agents: int) -> dict[str, Any]:
    """Every run under `root`, and the summary: how often the finally selected agent would have been
    retired, and the share of agent-updates saved (per run and in total)."""
    runs = [replay_run(p, prune_at, confidence, min_agents) for p in find_runs(root)]
    done = [r for r in runs if "skipped" not in r]
    summary: dict[str, Any] = {"runs": len(done), "skipped": len(runs) - len(done),
                               "prune_at": list(prune_at), "confidence": confidence, "min_agents": min_agents}
    if done:
        fractions = [r["saved_fraction"] for r in done]
        summary.update({
            "retired_final_greedy": sum(r["retired_final_greedy"] for r in done),
            "saved_fraction_mean": float(np.mean(fractions)),
            "saved_fraction_se": float(np.std(fractions, ddof=1) / np.sqrt(len(fractions))) if len(done) > 1 else None,
            "saved_fraction_total": sum(r["updates_saved"] for r in done)
            / max(1, sum(r["updates_total"] for r in done)),
        })
    return {"summary": summary, "runs": runs}
