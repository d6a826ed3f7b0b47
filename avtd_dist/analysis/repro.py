"""The reproduction suite: AVTD against its single regularizers and the other selection rules.

A scale fixes tasks, seeds, steps and UTD. `plan` makes one run directory (config.json) per
task × seed × method; `run_grid` runs them with the SerialRunner (in subprocesses, or as Ray tasks on
a cluster) and skips those already finished, so an interrupted grid resumes; `tandem` replays one
AVTD run's data at several UTDs (Table 2).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from avtd_dist import rundir
from avtd_dist.analysis.aggregate import Normalization
from avtd_dist.analysis.stream import Mode
from avtd_dist.config import ConfigError, ExperimentConfig, preset
from avtd_dist.specs import PAPER_AGENTS

GYM_TASKS = ("Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5")
# The paper names eight of its nine DMC tasks; cheetah-run is our choice for the ninth.
DMC_TASKS = tuple(f"dm_control/{t}-v0" for t in (
    "acrobot-swingup", "finger-turn_hard", "fish-swim", "hopper-hop", "hopper-stand", "humanoid-run",
    "humanoid-stand", "quadruped-run", "cheetah-run"))
# Table 2's "7 DMC tasks" (paper, Section 3.3): the paper does not list them; these are the seven DMC
# tasks its offline-analysis figures (Appendix, DMC analysis) name. acrobot-swingup is not among them.
TABLE2_TASKS = tuple(f"dm_control/{t}-v0" for t in (
    "finger-turn_hard", "fish-swim", "hopper-hop", "hopper-stand", "humanoid-run", "humanoid-stand", "quadruped-run"))
# The night scale's tasks: SAC learns both within its 25k steps, and their physics is cheap.
NIGHT_TASKS = ("dm_control/cheetah-run-v0", "dm_control/walker-walk-v0")
SELECTIONS = ("valid_td", "random", "train_td", "q_gap")  # AVTD, uniform ensemble, train-TD, Q-gap.
NO_HELDOUT = 10**9  # heldout_every for the single-regularizer baselines: they collect no held-out set.


@dataclasses.dataclass(frozen=True, kw_only=True)
class Scale:
    name: str
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int | None = None  # None: the paper preset's.
    warmup: int | None = None
    utd: int | None = None
    hidden_dims: tuple[int, ...] | None = None
    batch_size: int | None = None
    eval_every: int | None = None
    eval_episodes: int | None = None
    mc_trajectories: int | None = None
    validate_every: int | None = None
    heldout_every: int | None = None
    """Fewer training episodes per held-out one than the paper's 10, so short runs hold some out."""
    tandem_utds: tuple[int, ...] = (1, 3, 9, 20)
    tandem_seeds: tuple[int, ...] = (0, 1, 2)
    tandem_modes: tuple[Mode, ...] = ("shuffled", "streaming")
    tandem_envs: tuple[str, ...] | None = None
    """The tasks whose data the tandem experiments replay (None: every task of the scale)."""
    table2_modes: tuple[Mode, ...] | None = None
    """The replay modes Table 2 ranks over (None: all the scale runs); the paper's is shuffled only."""
    tandem_limit: int | None = None
    tandem_eval_every: int | None = None
    """Replayed steps between tandem evaluations (None: eval_every); the paper's Table 2 uses 5000."""
    tandem_source: str = "avtd"
    """Whose data the tandem experiments replay: the first seed's AVTD run ("avtd"); as in the paper,
    one run of a resetting SAC agent at the suite's UTD that holds out episodes ("reset"); or one run
    of a plain SAC agent (`none`) at the suite's UTD that holds out episodes ("sac")."""
    checkpoint_every: int | None = None
    """Env steps between checkpoints of each run (None: at the end only for reduced scales, the preset's
    otherwise), so a long run resumes where it was stopped."""
    normalize: Normalization = "max"
    """max (the paper) or minmax (tasks with negative returns)."""
    rank_steps: int | None = None
    """Table 1 and the aggregate score use the steps up to this (paper: the first 300k)."""


SCALES = {
    # Minutes on a shared 2-core machine: an end-to-end check that produces real tables.
    "smoke": Scale(name="smoke", envs=("Pendulum-v1", "InvertedPendulum-v5"), seeds=(0, 1, 2), steps=800,
                   warmup=200, utd=1, hidden_dims=(32, 32), batch_size=128, eval_every=200, eval_episodes=2,
                   mc_trajectories=2, validate_every=50, heldout_every=2, tandem_utds=(1, 3, 9),
                   tandem_seeds=(0, 1), tandem_modes=("shuffled",), normalize="minmax"),
    # About an hour on 2 cores (see docs/reproduction.md for the arithmetic).
    "hour": Scale(name="hour", envs=("Pendulum-v1", "InvertedPendulum-v5"), seeds=(0, 1, 2), steps=5000, warmup=500,
                  utd=2, hidden_dims=(64, 64), eval_every=500, eval_episodes=5, mc_trajectories=5,
                  validate_every=250, heldout_every=4, tandem_utds=(1, 3, 9), tandem_seeds=(0, 1, 2),
                  tandem_modes=("shuffled",), tandem_limit=3000, normalize="minmax"),
    # About 3 hours on 2 cores, offline only (Table 2 and the critics' scale): one SAC run per DMC task
    # makes the data (25k steps, one held-out episode after every 10, as the paper), then shuffled
    # streaming at UTD 1, 3, 9 with width-256 critics, 2 seeds. No online grid (seeds=()).
    "night": Scale(name="night", envs=NIGHT_TASKS, seeds=(), steps=25_000, warmup=2_500, utd=1,
                   hidden_dims=(256, 256), batch_size=256, eval_every=5_000, eval_episodes=5, mc_trajectories=5,
                   validate_every=1_000, heldout_every=10, tandem_utds=(1, 3, 9), tandem_seeds=(0, 1),
                   tandem_modes=("shuffled",), table2_modes=("shuffled",), tandem_eval_every=2_500,
                   tandem_source="sac", checkpoint_every=5_000),
    # The paper: 4 Gym + 9 DMC tasks, 8 seeds, the paper-gym / paper-dmc presets; ranks over 300k steps.
    # Table 2 as in the paper: shuffled streaming on 7 DMC tasks, 7 seeds, ranks every 5000 steps
    # (streaming runs too, for the plots).
    "paper": Scale(name="paper", envs=GYM_TASKS + DMC_TASKS, seeds=tuple(range(8)), rank_steps=300_000,
                   tandem_envs=TABLE2_TASKS, table2_modes=("shuffled",), tandem_seeds=tuple(range(7)),
                   tandem_eval_every=5000, tandem_source="reset"),
}


def tandem_envs(scale: Scale) -> tuple[str, ...]:
    """The scale's tasks that get tandem experiments, in the scale's order."""
    return tuple(e for e in scale.envs if scale.tandem_envs is None or e in scale.tandem_envs)


def get_scale(name: str) -> Scale:
    if name not in SCALES:
        raise ConfigError("scale", f"unknown scale {name!r}; allowed: {', '.join(SCALES)}")
    return SCALES[name]


def base_config(scale: Scale, env: str, seed: int) -> ExperimentConfig:
    """The paper preset of the task's suite, with the scale's reductions applied."""
    base = preset("paper-dmc" if env.startswith("dm_control/") else "paper-gym")
    over: dict[str, Any] = {k: getattr(scale, k) for k in ("steps", "warmup", "utd", "eval_every", "eval_episodes",
                                                           "mc_trajectories") if getattr(scale, k) is not None}
    if scale.utd is not None:
        over["actor_update_period"] = 1  # A reduced UTD keeps the actor step on every critic step.
    sac = dataclasses.replace(base.sac, **{k: getattr(scale, k) for k in ("hidden_dims", "batch_size")
                                           if getattr(scale, k) is not None})
    avtd = dataclasses.replace(base.avtd, **{k: getattr(scale, k) for k in ("validate_every", "heldout_every")
                                             if getattr(scale, k) is not None})
    # Reduced runs checkpoint only at the end (export reads that one); paper-scale runs keep the
    # preset's periodic checkpoints so a preempted cluster task resumes.
    checkpoint_every = scale.checkpoint_every if scale.checkpoint_every is not None else \
        0 if scale.steps else base.checkpoint_every
    return dataclasses.replace(base, env=env, seed=seed, sac=sac, avtd=avtd, progress=False, torch_threads=1,
                               checkpoint_every=checkpoint_every, **over)


def methods(base: ExperimentConfig) -> dict[str, ExperimentConfig]:
    """Every compared method as a config, keyed by a directory-safe name."""
    out = {}
    for agent in PAPER_AGENTS:
        # A single regularizer trains alone and, like the paper's baselines, holds nothing out.
        out[f"single-{agent}"] = dataclasses.replace(
            base, agents=(agent,), avtd=dataclasses.replace(base.avtd, selection=f"fixed:{agent}",
                                                            heldout_every=NO_HELDOUT))
    for sel in SELECTIONS:
        out[f"select-{sel}"] = dataclasses.replace(base, agents=PAPER_AGENTS,
                                                   avtd=dataclasses.replace(base.avtd, selection=sel))
    return out


def plan(scale: Scale, out: Path, device: str = "cpu") -> list[Path]:
    """Makes (or finds) one run directory per task × seed × method; writes OUT/grid.json."""
    dirs = []
    for env in scale.envs:
        for seed in scale.seeds:
            base = dataclasses.replace(base_config(scale, env, seed), device=device)
            for name, config in methods(base).items():
                d = out / "runs" / env.replace("/", "_") / name / f"seed{seed}"
                if not (d / rundir.CONFIG).exists():
                    rundir.create(dataclasses.replace(config, run_dir=str(d)))
                dirs.append(d)
        if scale.tandem_source in ("reset", "sac") and env in tandem_envs(scale):
            d = data_run(scale, out, env)
            if not (d / rundir.CONFIG).exists():
                base = dataclasses.replace(base_config(scale, env, 0), device=device)
                # Paper, Section 3: the logged data comes from one run of SAC with resets (200k DMC, 100k Gym).
                agent = "none" if scale.tandem_source == "sac" else \
                    "reset200k" if env.startswith("dm_control/") else "reset100k"
                rundir.create(dataclasses.replace(base, agents=(agent,), run_dir=str(d),
                                                  avtd=dataclasses.replace(base.avtd, selection=f"fixed:{agent}")))
            dirs.append(d)
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.json").write_text(json.dumps({"scale": dataclasses.asdict(scale), "runs": [str(d) for d in dirs]},
                                              indent=2) + "\n")
    return dirs


def finished(run_dir: Path) -> bool:
    config = rundir.open_existing(run_dir)
    records = rundir.MetricsLog(run_dir).read()
    return bool(records) and records[-1]["env_steps"] >= config.steps


def _run_in_process(run_dir: str) -> str:
    """One run with the SerialRunner (a Ray task's body); resumes a checkpoint if there is one."""
    from avtd_dist.runners.serial import SerialRunner

    config = rundir.open_existing(run_dir)
    runner = SerialRunner(config, Path(run_dir))
    if not runner.load_checkpoint():
        runner.log.path.write_text("")  # A run that died before its first checkpoint starts over.
    runner.run()
    return run_dir


def run_grid(dirs: list[Path], backend: str = "serial", workers: int = 2, address: str | None = None,
             gpus_per_run: float = 0.0) -> list[Path]:
    """Runs the unfinished run directories; returns those it ran."""
    todo = [d for d in dirs if not finished(d)]
    if backend == "ray":
        from avtd_dist.analysis.raytasks import map_tasks

        map_tasks(_run_in_process, [(str(d),) for d in todo], address=address, num_cpus=workers,
                  gpus_per_task=gpus_per_run)
        return todo

    def one(d: Path) -> None:
        with (d / "stdout.log").open("w") as log:
            cmd = [sys.executable, "-c", "import sys; from avtd_dist.analysis.repro import _run_in_process as r; "
                   "r(sys.argv[1])", str(d)]
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise RuntimeError(f"run {d} failed (exit {rc}); see {d / 'stdout.log'}")

    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(one, todo))
    return todo


def data_run(scale: Scale, out: Path, env: str) -> Path:
    """The run directory whose data the task's tandem experiments replay."""
    if scale.tandem_source in ("reset", "sac"):  # Outside runs/: not a compared method.
        return out / "data" / env.replace("/", "_") / scale.tandem_source / "seed0"
    return out / "runs" / env.replace("/", "_") / "select-valid_td" / f"seed{scale.seeds[0]}"


def tandem_configs(scale: Scale, out: Path) -> list[tuple[Any, Path]]:
    """One tandem experiment per task × mode × seed, on the data of the task's `data_run`."""
    from avtd_dist.analysis import dataset
    from avtd_dist.analysis.tandem import TandemConfig

    jobs = []
    for env in tandem_envs(scale):
        source = data_run(scale, out, env)
        data_path = out / "datasets" / f"{env.replace('/', '_')}.npz"
        if not data_path.exists():
            dataset.save(dataset.export_run(source), data_path)
        base = base_config(scale, env, 0)
        for mode in scale.tandem_modes:
            for seed in scale.tandem_seeds:
                cfg = TandemConfig(dataset=str(data_path), mode=mode, utds=scale.tandem_utds, agents=("none",),
                                   seed=seed, warmup=base.warmup, limit=scale.tandem_limit,
                                   eval_every=scale.tandem_eval_every or base.eval_every,
                                   eval_episodes=base.eval_episodes,
                                   mc_trajectories=base.mc_trajectories,
                                   sac=dataclasses.replace(base.sac, backup="deterministic"))
                jobs.append((cfg, out / "tandem" / env.replace("/", "_") / mode / f"seed{seed}"))
    return jobs


def _tandem_job(config: Any, out_dir: str) -> str:
    import torch

    from avtd_dist.analysis import tandem

    torch.set_num_threads(1)
    tandem.run(config, out_dir, resume=True)  # An interrupted job keeps the UTDs it finished.
    return out_dir


def run_tandem(jobs: list[tuple[Any, Path]], backend: str = "serial", workers: int = 2,
               address: str | None = None) -> None:
    """Runs the tandem experiments whose log is missing (each in its own process, or as Ray tasks)."""
    from avtd_dist.analysis.tandem import HEADER, LOG

    todo = [(c, str(d)) for c, d in jobs if not ((d / LOG).exists() and (d / HEADER).exists()
                                                 and (d / "done").exists())]
    if backend == "ray":
        from avtd_dist.analysis.raytasks import map_tasks

        map_tasks(_tandem_job, todo, address=address, num_cpus=workers)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            list(pool.map(_tandem_job, [c for c, _ in todo], [d for _, d in todo]))
    for _, d in todo:
        (Path(d) / "done").write_text("")
