"""SAC parity: this SAC, in each log-std form, against rl_with_resets' published SAC curves.

rl_with_resets (Nikishin et al. 2022), whose initialization the paper follows, publishes SAC curves
at UTD 1 over 10 seeds (`curves/sac/…updates_per_step_1/`). `plan` makes one run directory per
log-std form × task × seed: one plain SAC agent (`none`), UTD 1, the paper-dmc preset's networks,
warm-up and optimizer, nothing held out (`avtd.heldout_every` NO_HELDOUT), evaluated every 5,000
steps over 10 episodes as theirs are. `run_grid` runs the unfinished ones (resuming checkpoints), so
an interrupted study resumes; `table` gives each form's return at the last step, mean ± s.e. over
seeds, beside the published figure.

    avtd-dist analyze parity --out DIR [--forms clip,tanh] [--envs fish-swim,quadruped-run]
                             [--seeds 0,1,2] [--steps 100000] [--workers 2]
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from avtd_dist import rundir
from avtd_dist.analysis.repro import NO_HELDOUT
from avtd_dist.config import ConfigError, ExperimentConfig, preset

FORMS = ("clip", "tanh")
# rl_with_resets' SAC at UTD 1 and 100k steps: mean ± s.e. over its 10 published seeds.
REFERENCE = {"dm_control/fish-swim-v0": (81.5, 9.1), "dm_control/quadruped-run-v0": (62.9, 10.7)}
REFERENCE_STEPS = 100_000
EVAL_EVERY, EVAL_EPISODES = 5_000, 10


def env_id(name: str) -> str:
    """"fish-swim" or a full id → the Gymnasium id."""
    return name if "/" in name else f"dm_control/{name}-v0"


def run_config(env: str, form: str, seed: int, steps: int, run_dir: Path) -> ExperimentConfig:
    if form not in FORMS:
        raise ConfigError("forms", f"unknown log-std form {form!r}; allowed: {', '.join(FORMS)}")
    base = preset("paper-dmc")
    warmup = min(base.warmup, steps // 10)  # Short checks of the study keep a proportionate warm-up.
    return dataclasses.replace(
        base, env=env, agents=("none",), seed=seed, utd=1, actor_update_period=1, steps=steps, warmup=warmup,
        eval_every=min(EVAL_EVERY, steps), eval_episodes=EVAL_EPISODES, mc_trajectories=1,
        checkpoint_every=max(steps // 5, 1), progress=False, torch_threads=1, run_dir=str(run_dir),
        sac=dataclasses.replace(base.sac, log_std=form),  # type: ignore[arg-type]
        avtd=dataclasses.replace(base.avtd, selection="fixed:none", heldout_every=NO_HELDOUT))


def run_dir(out: Path, env: str, form: str, seed: int) -> Path:
    return out / "runs" / env.replace("/", "_") / form / f"seed{seed}"


def plan(out: Path, envs: Sequence[str], forms: Sequence[str], seeds: Sequence[int], steps: int) -> list[Path]:
    """Makes (or finds) every run directory; a found one must have the same config."""
    dirs = []
    for env in envs:
        for form in forms:
            for seed in seeds:
                d = run_dir(out, env, form, seed)
                config = run_config(env, form, seed, steps, d)
                if (d / rundir.CONFIG).exists():
                    if dataclasses.replace(rundir.open_existing(d), run_dir=config.run_dir) != config:
                        raise ConfigError("out", f"{d} holds a run with another config; use another --out")
                else:
                    rundir.create(config)
                dirs.append(d)
    return dirs


def returns(d: Path) -> list[tuple[int, float]]:
    """(env step, evaluation return) of every evaluation of a run."""
    return [(int(r["env_steps"]), float(r["eval_return"])) for r in rundir.MetricsLog(d).read()
            if r.get("eval_return") is not None]


def _mean_se(xs: Sequence[float]) -> tuple[float, float | None]:
    mean = statistics.fmean(xs)
    return mean, (statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else None)


def table(out: Path, envs: Sequence[str], forms: Sequence[str], seeds: Sequence[int], steps: int) -> dict[str, Any]:
    """Per task and form: the return at `steps` of every finished seed, mean ± s.e., the curve's mean
    over seeds at each evaluation, and the reference at 100k where `steps` is 100k."""
    rows: dict[str, Any] = {}
    for env in envs:
        row: dict[str, Any] = {"reference": REFERENCE.get(env) if steps == REFERENCE_STEPS else None}
        for form in forms:
            curves = {s: dict(returns(run_dir(out, env, form, s))) for s in seeds}
            final = {s: c[steps] for s, c in curves.items() if steps in c}
            points = sorted({t for c in curves.values() for t in c})
            mean, se = _mean_se(list(final.values())) if final else (None, None)
            row[form] = {"final": final, "mean": mean, "se": se, "seeds": len(final),
                         "curve": {t: statistics.fmean(c[t] for c in curves.values() if t in c) for t in points}}
        rows[env] = row
    return rows


def markdown(rows: dict[str, Any], forms: Sequence[str], steps: int) -> str:
    def cell(x: dict[str, Any]) -> str:
        if x["mean"] is None:
            return "—"
        se = f" ± {x['se']:.1f}" if x["se"] is not None else " (1 seed)"
        return f"{x['mean']:.1f}{se} (n={x['seeds']})"

    head = f"| task (return at {steps:,} steps) | " + " | ".join(f"`--sac.log-std {f}`" for f in forms) + \
        " | rl_with_resets SAC (10 seeds) |"
    lines = [head, "|" + "---|" * (len(forms) + 2)]
    for env, row in rows.items():
        ref = f"{row['reference'][0]} ± {row['reference'][1]}" if row["reference"] else "—"
        lines.append(f"| {env} | " + " | ".join(cell(row[f]) for f in forms) + f" | {ref} |")
    return "\n".join(lines) + "\n"


def write(out: Path, rows: dict[str, Any], forms: Sequence[str], steps: int) -> None:
    (out / "parity.json").write_text(json.dumps(rows, indent=2) + "\n")
    (out / "parity.md").write_text(markdown(rows, forms, steps))
