"""The selection sanity study: a task and candidate set where the right choice is known by construction.

Next to sound agents, candidates broken on purpose (a weight decay that cripples the critic, dropout
so heavy the critic is noise) train on the same buffer. Every agent's own deterministic policy is
evaluated at every evaluation (`eval_all_agents`), so each run also verifies that the broken ones do
learn worse. The study checks, per seed, that validation-TD selection (a) ranks every broken agent's
validation TD above every sound agent's at the last evaluation, (b) ends with a sound agent selected,
and (c) reports a return no worse than the median of the agents' own returns; and it runs the same
study with `train_td` selection beside it, for comparison.

    avtd-dist analyze sanity --out DIR [--seeds 0,1,2] [--steps 4000]
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig

SOUND = ("ln", "ln+wd0.01")
BROKEN = ("wd30", "do0.9")  # AdamW decay 30 shrinks the critic ×(1 − 3e-4·30) per update; dropout 0.9.


def study_config(seed: int, steps: int, selection: str, run_dir: Path) -> ExperimentConfig:
    """Pendulum-v1, the sound and the broken agents, UTD 2, held-out 1 episode in 3 (so validation TD
    exists from the third episode on), every agent evaluated."""
    return ExperimentConfig(
        env="Pendulum-v1", agents=SOUND + BROKEN, utd=2, steps=steps, warmup=500, seed=seed,
        eval_every=steps // 4, eval_episodes=3, eval_all_agents=True, mc_trajectories=1, checkpoint_every=0,
        progress=False, torch_threads=None, run_dir=str(run_dir),
        sac=SACConfig(hidden_dims=(64, 64), batch_size=128),
        avtd=AVTDConfig(selection=selection, heldout_every=2, validate_every=100))


def verdict(record: dict[str, Any]) -> dict[str, Any]:
    """The checks on one run's last record."""
    agents = record["agents"]
    valid = {a: agents[a]["valid_td"] for a in agents}
    returns = {a: agents[a]["eval_return"] for a in agents}
    worst_sound = max(valid[a] for a in SOUND)
    median = statistics.median(returns.values())
    return {
        "greedy": record["greedy_agent"], "eval_return": record["eval_return"], "valid_td": valid,
        "returns": returns, "median_return": median,
        "broken_rank_higher": all(valid[b] > worst_sound for b in BROKEN),
        "sound_selected": record["greedy_agent"] in SOUND,
        "not_below_median": record["eval_return"] >= median,
        "broken_learn_worse": all(returns[b] < min(returns[s] for s in SOUND) for b in BROKEN),
    }


def run_study(out: Path, seeds: Sequence[int], steps: int, selections: Sequence[str] = ("valid_td", "train_td"),
              ) -> dict[str, Any]:
    """Runs every (selection, seed) on the serial backend into OUT/<selection>/seed<k>; the verdicts,
    also written to OUT/sanity.json."""
    from avtd_dist import rundir
    from avtd_dist.runners.serial import SerialRunner

    out = Path(out)
    results: dict[str, Any] = {"steps": steps, "seeds": list(seeds), "sound": list(SOUND), "broken": list(BROKEN),
                               "runs": {}}
    for selection in selections:
        for seed in seeds:
            run_dir = out / selection / f"seed{seed}"
            config = study_config(seed, steps, selection, run_dir)
            if (run_dir / rundir.CONFIG).exists():  # Done in an earlier sitting: read its records.
                records = rundir.MetricsLog(run_dir).read()
            else:
                path = rundir.create(config)
                SerialRunner(dataclasses.replace(config, run_dir=str(path)), path).run()
                records = rundir.MetricsLog(path).read()
            results["runs"][f"{selection}/seed{seed}"] = verdict(records[-1])
    (out / "sanity.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
