"""`avtd-dist analyze export|tandem|tables|repro|sanity|prune|parity`: the analysis from the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from avtd_dist.config import ConfigError

USAGE = """usage: avtd-dist analyze SUBCOMMAND [options]

subcommands:
  export   RUN_DIR --out FILE.npz                 a run's training + held-out data as a dataset file
  tandem   --dataset FILE --mode streaming|shuffled --utd 1,3,9,20 --agents none --out DIR
  tables   --runs DIR... --tandem DIR... --out DIR  Table 1, Table 2, aggregate IQM score, plots
  repro    --scale smoke|hour|night|paper --out DIR --docs DIR   the reproduction suite end to end
  sanity   --out DIR [--seeds 0,1,2] [--steps 4000]  the selection sanity study (broken agents on purpose)
  prune    RUNS_DIR [--prune-at 0.1,0.2,0.4] [--out FILE.json]   what pruning would have done to recorded runs
  parity   --out DIR [--forms clip,tanh] [--seeds 0,1,2] [--steps 100000]  SAC against rl_with_resets' curves"""


def _ints(text: str, field: str) -> tuple[int, ...]:
    return _numbers(text, field, int, "integers")


def _fractions(text: str, field: str) -> tuple[float, ...]:
    return _numbers(text, field, float, "fractions")


def _numbers(text: str, field: str, kind: type, what: str) -> tuple:
    try:
        return tuple(kind(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ConfigError(field, f"needs comma-separated {what}; got {text!r}") from None


def cmd_export(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import dataset

    p = argparse.ArgumentParser(prog="avtd-dist analyze export")
    p.add_argument("run_dir")
    p.add_argument("--out", required=True, help="dataset file (.npz); FILE.json repeats its header")
    args = p.parse_args(list(argv))
    path = dataset.save(dataset.export_run(args.run_dir), args.out)
    print(json.dumps({"dataset": str(path), **dataset.load(path).header["counts"]}))
    return 0


def cmd_tandem(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import dataset, tandem
    from avtd_dist.config import SACConfig

    p = argparse.ArgumentParser(prog="avtd-dist analyze tandem")
    p.add_argument("--dataset", required=True)
    p.add_argument("--mode", required=True, choices=("streaming", "shuffled"))
    p.add_argument("--utd", default="1,3,9,20", help="comma-separated UTDs")
    p.add_argument("--agents", default="none", help="comma-separated agent specs (FN is added, except to DroQ)")
    p.add_argument("--out", required=True, help="folder for tandem.jsonl and tandem.json")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shuffle-seed", type=int, default=0)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--limit", type=int, default=None, help="stop after N replayed steps (a prefix of the full replay)")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--mc-trajectories", type=int, default=10)
    p.add_argument("--hidden-dims", default="256,256")
    p.add_argument("--no-feature-norm", action="store_true", help="train the critics as given (no FN)")
    p.add_argument("--entropy-backup", action="store_true", help="keep SAC's entropy backup (online setting)")
    p.add_argument("--full-heldout", action="store_true", help="validate on all held-out data from step 1")
    p.add_argument("--backend", choices=("serial", "ray"), default="serial")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(list(argv))
    try:
        dataset.load(args.dataset)
    except dataset.DatasetError as e:
        raise ConfigError("dataset", str(e)) from None
    sac = SACConfig(backup="entropy" if args.entropy_backup else "deterministic",
                    hidden_dims=_ints(args.hidden_dims, "hidden_dims"))
    config = tandem.TandemConfig(
        dataset=args.dataset, mode=args.mode, utds=_ints(args.utd, "utd"),
        agents=tuple(a.strip() for a in args.agents.split(",") if a.strip()), seed=args.seed,
        shuffle_seed=args.shuffle_seed, warmup=args.warmup, limit=args.limit, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, mc_trajectories=args.mc_trajectories, sac=sac,
        feature_norm=not args.no_feature_norm, heldout_growing=not args.full_heldout, device=args.device)
    records = tandem.run(config, args.out, backend=args.backend, ray_address=args.ray_address)
    print(json.dumps({"out": args.out, "records": len(records), "agents": list(config.agents)}))
    return 0


def cmd_tables(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import tables

    p = argparse.ArgumentParser(prog="avtd-dist analyze tables")
    p.add_argument("--runs", nargs="*", default=[], help="run directories or folders holding them")
    p.add_argument("--tandem", nargs="*", default=[], help="tandem output folders or tandem.jsonl files")
    p.add_argument("--out", required=True)
    p.add_argument("--normalize", choices=("max", "minmax"), default="max")
    p.add_argument("--max-step", type=int, default=None, help="Table 1 / aggregate over steps ≤ this")
    p.add_argument("--table2-mode", choices=("streaming", "shuffled"), default=None,
                   help="rank only this replay mode in Table 2 (default: both; the paper's: shuffled)")
    p.add_argument("--no-plots", action="store_true")
    args = p.parse_args(list(argv))
    if not args.runs and not args.tandem:
        raise ConfigError("runs", "give --runs and/or --tandem")
    texts = tables.build(args.runs, args.tandem, args.out, args.normalize, args.max_step, not args.no_plots,
                         table2_modes=None if args.table2_mode is None else (args.table2_mode,))
    for name, text in texts.items():
        print(f"## {name}\n{text}")
    return 0


def cmd_repro(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import repro, tables

    p = argparse.ArgumentParser(prog="avtd-dist analyze repro")
    p.add_argument("--scale", default="smoke", help="smoke | hour | night | paper")
    p.add_argument("--out", required=True, help="folder for run directories, datasets and tandem logs")
    p.add_argument("--docs", default=None, help="folder for the tables and plots (default OUT/report)")
    p.add_argument("--workers", type=int, default=2, help="runs at a time (serial backend: processes)")
    p.add_argument("--backend", choices=("serial", "ray"), default="serial")
    p.add_argument("--ray-address", default=None, help="Ray cluster (default: RAY_ADDRESS, else local)")
    p.add_argument("--device", default="cpu", help="torch device of every run (cuda on a GPU cluster)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="Ray backend: GPUs each run asks for")
    p.add_argument("--dry-run", action="store_true", help="make the run directories and list them; run nothing")
    p.add_argument("--skip-tandem", action="store_true")
    args = p.parse_args(list(argv))
    scale = repro.get_scale(args.scale)
    if args.workers < 1:
        raise ConfigError("workers", f"must be ≥ 1; got {args.workers}")
    out = Path(args.out)
    dirs = repro.plan(scale, out, args.device)
    if args.dry_run:
        print(json.dumps({"scale": dataclasses.asdict(scale), "runs": len(dirs)}, indent=2))
        return 0
    ran = repro.run_grid(dirs, args.backend, args.workers, args.ray_address, args.gpus_per_run)
    print(f"ran {len(ran)} of {len(dirs)} runs", file=sys.stderr)
    tandem_dirs: list[Path] = []
    if not args.skip_tandem:
        jobs = repro.tandem_configs(scale, out)
        repro.run_tandem(jobs, args.backend, args.workers, args.ray_address)
        tandem_dirs = [d for _, d in jobs]
    docs = Path(args.docs) if args.docs else out / "report"
    tables.build([out / "runs"] if scale.seeds else [], tandem_dirs, docs, scale.normalize, scale.rank_steps,
                 table2_modes=scale.table2_modes)
    print(json.dumps({"runs": len(dirs), "tandem": len(tandem_dirs), "report": str(docs)}))
    return 0


def cmd_sanity(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import sanity

    p = argparse.ArgumentParser(prog="avtd-dist analyze sanity", description="The selection sanity study: sound "
                                "and broken-on-purpose agents; does validation TD tell them apart?")
    p.add_argument("--out", required=True, help="folder for the runs and sanity.json (re-running reuses finished runs)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--selections", default="valid_td,train_td",
                   help=f"comma-separated: valid_td, train_td, q_gap, {sanity.PRUNED} (valid_td with pruning), "
                   f"{sanity.DETERMINISTIC} (valid_td against the deterministic backup)")
    p.add_argument("--candidates", choices=sanity.CANDIDATES, default="broken",
                   help=f"broken: {', '.join(sanity.BROKEN)} beside the sound agents at UTD 2; overfit: "
                   f"{', '.join(sanity.OVERFIT)} beside them at UTD {sanity.OVERFIT_UTD}")
    args = p.parse_args(list(argv))
    if args.steps < 1000:
        raise ConfigError("steps", f"must be ≥ 1000 (warm-up 500, four evaluations); got {args.steps}")
    results = sanity.run_study(Path(args.out), _ints(args.seeds, "seeds"), args.steps,
                               tuple(s.strip() for s in args.selections.split(",") if s.strip()), args.candidates)
    keys = ("greedy", "broken_rank_higher", "sound_selected", "not_below_median") if args.candidates == "broken" \
        else ("greedy", "overfit_lowest_train_td", "overfit_largest_gap", "overfit_highest_valid_td",
              "overfit_selected")
    print(json.dumps({k: {c: v[c] for c in keys} for k, v in results["runs"].items()}))
    if "pruning" in results:
        print(json.dumps({"pruning": results["pruning"]}))
    return 0


def cmd_prune(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import prune
    from avtd_dist.config import AVTDConfig

    p = argparse.ArgumentParser(prog="avtd-dist analyze prune", description="Replays recorded runs' validation TD "
                                "through the pruning rule: would it have retired the agent each run selected, "
                                "and how many agent-updates would it have saved?")
    p.add_argument("runs_dir", help="a run directory or a folder holding run directories")
    p.add_argument("--prune-at", default="0.1,0.2,0.4", help="fractions of each run's step budget")
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--min-agents", type=int, default=2)
    p.add_argument("--out", default=None, help="also write the whole result to this JSON file")
    args = p.parse_args(list(argv))
    if not Path(args.runs_dir).is_dir():
        raise ConfigError("runs_dir", f"{args.runs_dir} is not a directory")
    rule = AVTDConfig(prune="halving", prune_at=_fractions(args.prune_at, "prune_at"),
                      prune_confidence=args.confidence, min_agents=args.min_agents)  # Validates the settings.
    result = prune.analyze(Path(args.runs_dir), rule.prune_at, rule.prune_confidence, rule.min_agents)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["summary"]))
    for r in result["runs"]:
        print(json.dumps({k: r[k] for k in ("run", "skipped", "final_greedy", "retired", "retired_final_greedy",
                                            "saved_fraction") if k in r}))
    return 0


def cmd_parity(argv: Sequence[str]) -> int:
    from avtd_dist.analysis import parity, repro

    p = argparse.ArgumentParser(prog="avtd-dist analyze parity", description="SAC (one `none` agent, UTD 1, nothing "
                                "held out) in each log-std form against rl_with_resets' published SAC returns")
    p.add_argument("--out", required=True, help="folder for the runs, parity.json and parity.md (re-running "
                   "resumes unfinished runs)")
    p.add_argument("--forms", default=",".join(parity.FORMS), help="comma-separated sac.log_std forms")
    p.add_argument("--envs", default="fish-swim,quadruped-run", help="comma-separated DMC tasks")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=parity.REFERENCE_STEPS)
    p.add_argument("--workers", type=int, default=2, help="runs at a time (one torch thread each)")
    p.add_argument("--table-only", action="store_true", help="write the table from the runs as they are")
    args = p.parse_args(list(argv))
    if args.steps < 1000:
        raise ConfigError("steps", f"must be ≥ 1000; got {args.steps}")
    forms = tuple(f.strip() for f in args.forms.split(",") if f.strip())
    envs = tuple(parity.env_id(e.strip()) for e in args.envs.split(",") if e.strip())
    seeds, out = _ints(args.seeds, "seeds"), Path(args.out)
    dirs = parity.plan(out, envs, forms, seeds, args.steps)
    if not args.table_only:
        repro.run_grid(dirs, workers=args.workers)
    rows = parity.table(out, envs, forms, seeds, args.steps)
    parity.write(out, rows, forms, args.steps)
    print(parity.markdown(rows, forms, args.steps), end="")
    return 0


SUBCOMMANDS = {"export": cmd_export, "tandem": cmd_tandem, "tables": cmd_tables, "repro": cmd_repro,
               "sanity": cmd_sanity, "prune": cmd_prune, "parity": cmd_parity}


def main(argv: Sequence[str]) -> int:
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    if argv[0] not in SUBCOMMANDS:
        raise ConfigError("analyze", f"unknown subcommand {argv[0]!r}; allowed: {', '.join(SUBCOMMANDS)}")
    from avtd_dist.analysis.dataset import DatasetError

    try:
        return SUBCOMMANDS[argv[0]](argv[1:])
    except DatasetError as e:
        raise ConfigError("dataset", str(e)) from None
    except ValueError as e:
        if "normalize minmax" in str(e):
            raise ConfigError("normalize", str(e)) from None
        raise
