"""The selection sanity study: a task and candidate set where the right choice is known by construction.

Next to sound agents, candidates broken on purpose (a weight decay that cripples the critic, dropout
so heavy the critic is noise) train on the same buffer. Every agent's own deterministic policy is
evaluated at every evaluation (`eval_all_agents`), so each run also verifies that the broken ones do
learn worse. The study checks, per seed, that validation-TD selection (a) ranks every broken agent's
validation TD above every sound agent's at the last evaluation, (b) ends with a sound agent selected,
and (c) reports a return no worse than the median of the agents' own returns; and it runs the same
study with `train_td` selection beside it, for comparison. `valid_td+halving` is validation-TD
selection with pruning (`avtd.prune halving` at PRUNE_AT of the budget): `pruning_comparison` sets it
against the full run of the same seed (the greedy agent, agent-updates, wall time, return).

    avtd-dist analyze sanity --out DIR [--seeds 0,1,2] [--steps 4000] [--selections valid_td,valid_td+halving]
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avtd_dist.config import AVTDConfig, ConfigError, ExperimentConfig, SACConfig

SOUND = ("ln", "ln+wd0.01")
BROKEN = ("wd30", "do0.9")  # AdamW decay 30 shrinks the critic ×(1 − 3e-4·30) per update; dropout 0.9.
PRUNED = "valid_td+halving"  # The study's name for validation-TD selection with pruning.
DETERMINISTIC = "valid_td+deterministic"  # Validation TD against the deterministic backup (avtd.valid_backup).
OVERFIT = ("none",)  # With the `overfit` candidates: an unregularized critic at a UTD where it overfits.
OVERFIT_UTD = 20  # The paper's Gym UTD, at which its Figure has `none` overfit most.
CANDIDATES = ("broken", "overfit")
PRUNE_AT = (0.3, 0.5)  # The first point is past the warm-up (500 of the study's ≥ 1000 steps) and a held-out episode.


def study_config(seed: int, steps: int, selection: str, run_dir: Path, candidates: str = "broken",
                 ) -> ExperimentConfig:
    """Pendulum-v1, held-out 1 episode in 3 (so validation TD exists from the third episode on), every
    agent evaluated. `candidates`: "broken", the sound and the broken agents at UTD 2; "overfit", the
    sound agents and OVERFIT at UTD 20. `selection`: an avtd.selection metric, or PRUNED (valid_td with
    pruning) or DETERMINISTIC (valid_td against the deterministic backup)."""
    if candidates not in CANDIDATES:
        raise ConfigError("candidates", f"must be one of {', '.join(CANDIDATES)}; got {candidates!r}")
    common = {"heldout_every": 2, "validate_every": 100}
    if selection == PRUNED:
        avtd = AVTDConfig(selection="valid_td", prune="halving", prune_at=PRUNE_AT, **common)  # type: ignore[arg-type]
    elif selection == DETERMINISTIC:
        avtd = AVTDConfig(selection="valid_td", valid_backup="deterministic", **common)  # type: ignore[arg-type]
    else:
        avtd = AVTDConfig(selection=selection, **common)  # type: ignore[arg-type]
    return ExperimentConfig(
        env="Pendulum-v1", agents=SOUND + (BROKEN if candidates == "broken" else OVERFIT),
        utd=2 if candidates == "broken" else OVERFIT_UTD, steps=steps, warmup=500, seed=seed,
        eval_every=steps // 4, eval_episodes=3, eval_all_agents=True, mc_trajectories=1, checkpoint_every=0,
        progress=False, torch_threads=None, run_dir=str(run_dir),
        sac=SACConfig(hidden_dims=(64, 64), batch_size=128), avtd=avtd)


def verdict(record: dict[str, Any]) -> dict[str, Any]:
    """The checks on one run's last record. A retired agent (pruning) has no figures there: its
    validation TD and return are those of its retirement (the last it had), and a broken agent
    retired while every sound one stayed counts as ranked above them."""
    agents = record["agents"]
    retired = {a: agents[a].get("retired") for a in agents if agents[a].get("retired")}
    valid = {a: agents[a]["valid_td"] if a not in retired else retired[a]["valid_td"] for a in agents}
    returns = {a: agents[a]["eval_return"] for a in agents if agents[a]["eval_return"] is not None}
    active_sound = [a for a in SOUND if a not in retired]
    worst_sound = max((valid[a] for a in active_sound), default=float("inf"))
    median = statistics.median(returns.values())
    return {
        "greedy": record["greedy_agent"], "eval_return": record["eval_return"], "valid_td": valid,
        "returns": returns, "median_return": median, "retired": sorted(retired),
        "broken_rank_higher": all(b in retired or valid[b] > worst_sound for b in BROKEN) and
        len(active_sound) == len(SOUND),
        "sound_selected": record["greedy_agent"] in SOUND,
        "not_below_median": record["eval_return"] >= median,
        "broken_learn_worse": all(returns[b] < min(returns[s] for s in SOUND if s in returns) for b in BROKEN
                                  if b in returns),
    }


def overfit_verdict(record: dict[str, Any]) -> dict[str, Any]:
    """The `overfit` candidates' last record: each agent's training and validation TD and their ratio
    (the generalization gap), whether OVERFIT has the lowest training TD and the largest ratio (the
    construction), and whether it was selected."""
    agents = record["agents"]
    train = {a: agents[a]["train_td"] for a in agents}
    valid = {a: agents[a]["valid_td"] for a in agents}
    ratio = {a: valid[a] / train[a] if train[a] else float("inf") for a in agents}
    returns = {a: agents[a]["eval_return"] for a in agents if agents[a]["eval_return"] is not None}
    over = OVERFIT[0]
    return {
        "greedy": record["greedy_agent"], "eval_return": record["eval_return"], "train_td": train, "valid_td": valid,
        "valid_over_train": ratio, "returns": returns,
        "overfit_lowest_train_td": all(train[over] < train[a] for a in SOUND),
        "overfit_largest_gap": all(ratio[over] > ratio[a] for a in SOUND),
        "overfit_highest_valid_td": all(valid[over] > valid[a] for a in SOUND),
        "overfit_learns_worse": over in returns and all(returns[over] < returns[a] for a in SOUND if a in returns),
        "overfit_selected": record["greedy_agent"] == over,
    }


def total_updates(record: dict[str, Any]) -> int:
    """Critic updates all agents ran by this record (a retired agent's stop at its retirement)."""
    return sum(int(a["updates"]) for a in record["agents"].values())


def pruning_comparison(full: dict[str, Any], pruned: dict[str, Any]) -> dict[str, Any]:
    """One seed's pruned run against its full run, from their last records."""
    updates_full, updates_pruned = total_updates(full), total_updates(pruned)
    return {"greedy_full": full["greedy_agent"], "greedy_pruned": pruned["greedy_agent"],
            "same_greedy": full["greedy_agent"] == pruned["greedy_agent"],
            "updates_full": updates_full, "updates_pruned": updates_pruned,
            "updates_saved": 1.0 - updates_pruned / max(1, updates_full),
            "wall_full_s": full["wall_time_s"], "wall_pruned_s": pruned["wall_time_s"],
            "return_full": full["eval_return"], "return_pruned": pruned["eval_return"],
            "retired": sorted(a for a, v in pruned["agents"].items() if not v.get("active", True))}


def run_study(out: Path, seeds: Sequence[int], steps: int, selections: Sequence[str] = ("valid_td", "train_td"),
              candidates: str = "broken") -> dict[str, Any]:
    """Runs every (selection, seed) on the serial backend into OUT/<selection>/seed<k>; the verdicts
    (`verdict`, or `overfit_verdict` for the overfit candidates), also written to OUT/sanity.json."""
    from avtd_dist import rundir
    from avtd_dist.runners.serial import SerialRunner

    out = Path(out)
    results: dict[str, Any] = {"steps": steps, "seeds": list(seeds), "candidates": candidates, "sound": list(SOUND),
                               "broken": list(BROKEN if candidates == "broken" else OVERFIT), "runs": {}}
    judge = verdict if candidates == "broken" else overfit_verdict
    last: dict[tuple[str, int], dict[str, Any]] = {}
    for seed in seeds:  # Each seed's selections side by side, so wall times compare under like conditions.
        for selection in selections:
            run_dir = out / selection / f"seed{seed}"
            config = study_config(seed, steps, selection, run_dir, candidates)
            records = []
            if (run_dir / rundir.CONFIG).exists():  # Done in an earlier sitting: read its records.
                if dataclasses.replace(rundir.open_existing(run_dir), run_dir=config.run_dir) != config:
                    raise ConfigError("out", f"{run_dir} holds a run of another study; use another --out")
                records = rundir.MetricsLog(run_dir).read()
                if not records or records[-1]["env_steps"] < steps:  # Stopped part-way: run it again.
                    shutil.rmtree(run_dir)
                    records = []
            if not records:
                path = rundir.create(config)
                SerialRunner(dataclasses.replace(config, run_dir=str(path)), path).run()
                records = rundir.MetricsLog(path).read()
            results["runs"][f"{selection}/seed{seed}"] = judge(records[-1])
            last[selection, seed] = records[-1]
    if "valid_td" in selections and PRUNED in selections:
        results["pruning"] = {f"seed{seed}": pruning_comparison(last["valid_td", seed], last[PRUNED, seed])
                              for seed in seeds}
    (out / "sanity.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
