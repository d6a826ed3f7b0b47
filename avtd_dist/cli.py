"""The `avtd-dist` command line: train | resume | eval | bench (and the service's commands)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from avtd_dist import rundir
from avtd_dist.api import run
from avtd_dist.checkpoint import UnsafeCheckpoint
from avtd_dist.config import (
    ConfigError,
    ExperimentConfig,
    UsageError,
    check_environment,
    parse_args,
    require_extra,
)
from avtd_dist.runtime import headless_rendering
from avtd_dist.specs import SpecError

USAGE = """usage: avtd-dist COMMAND [options]

commands:
  train    run an experiment (default preset: demo); --preset demo|paper-gym|paper-dmc, then any field
  resume   continue a stopped run to its step budget: avtd-dist resume RUN_DIR [--steps N]
  eval     evaluate the agents of a run's last checkpoint: avtd-dist eval RUN_DIR [--episodes N]
  serve    learn from an external environment over gRPC (avtd.v1): avtd-dist serve --preset demo [--bind ...]
  bench    benchmarks: avtd-dist bench update|fused|flops|precision|e2e|parity|gpu|scale|act
  plot     PNGs of a run's metrics.jsonl into RUN_DIR/plots: avtd-dist plot RUN_DIR
  export   an agent's policy as TorchScript or ONNX: avtd-dist export RUN_DIR [--agent NAME] [--format onnx]
  analyze  the paper's analysis: avtd-dist analyze export|tandem|tables|repro ...

`avtd-dist train --help` lists every field; `avtd-dist --version` prints the version."""


def _fail(message: str) -> int:
    print(f"avtd-dist: error: {message}", file=sys.stderr)
    return 2


def cmd_train(argv: Sequence[str]) -> int:
    config, dry_run = parse_args(argv)
    rundir.check_new(config)
    check_environment(config)
    if dry_run:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    path = rundir.create(config)
    config = dataclasses.replace(config, run_dir=str(path))
    print(f"run directory: {path}", file=sys.stderr)
    final = run(config, path, resume=False)
    print(json.dumps({"run_dir": str(path), "env_steps": final.get("env_steps"),
                      "greedy_agent": final.get("greedy_agent"), "eval_return": final.get("eval_return")}))
    return 0


def cmd_resume(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="avtd-dist resume")
    parser.add_argument("run_dir")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--steps", type=int, default=None, metavar="N",
                        help="a new step budget (≥ the run's): extends a finished or stopped serial run")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="Ray backend: the cluster to continue on, e.g. after the run's cluster went away; "
                             "'local' starts a new local instance (default: the run's service.address, else "
                             "RAY_ADDRESS, else a new local instance)")
    args = parser.parse_args(list(argv))
    config = rundir.open_existing(args.run_dir)
    if args.no_progress:
        config = dataclasses.replace(config, progress=False)
    if args.ray_address is not None:
        address = args.ray_address
        if address == "local":  # Neither the run's address nor RAY_ADDRESS: connect() starts a new instance.
            os.environ.pop("RAY_ADDRESS", None)
            address = None
        config = dataclasses.replace(config, service=dataclasses.replace(config.service, address=address))
    if args.steps is not None:
        config = extend(config, args.steps, Path(args.run_dir))
    check_environment(config)
    final = run(config, Path(args.run_dir), resume=True)
    print(json.dumps({"run_dir": args.run_dir, "env_steps": final.get("env_steps"),
                      "greedy_agent": final.get("greedy_agent"), "eval_return": final.get("eval_return")}))
    return 0


def extend(config: ExperimentConfig, steps: int, run_dir: Path) -> ExperimentConfig:
    """The run's config with a larger step budget, written back to its config.json."""
    if steps < config.steps:
        raise ConfigError("steps", f"a resume can extend the budget, not shorten it: {steps} < {config.steps}")
    if config.backend != "serial" and steps != config.steps:
        raise ConfigError("steps", "extending the budget works for serial runs; a Ray run's replay is sized to its "
                                   "budget when it starts")
    config = dataclasses.replace(config, steps=steps)
    config.save(run_dir / rundir.CONFIG)
    return config


def cmd_eval(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="avtd-dist eval")
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=int, default=None)
    args = parser.parse_args(list(argv))
    config = rundir.open_existing(args.run_dir)
    from avtd_dist.runners.serial import SerialRunner  # Heavy (torch, envs): only once the run dir is valid.

    if args.episodes is not None:
        if args.episodes < 1:
            raise ConfigError("episodes", f"must be ≥ 1; got {args.episodes}")
        config = dataclasses.replace(config, eval_episodes=args.episodes)
    config = dataclasses.replace(config, eval_all_agents=True, progress=False)
    runner = SerialRunner(config, Path(args.run_dir))
    if config.backend == "ray":
        from avtd_dist.service.restore import read_run

        state = read_run(Path(args.run_dir), config, runner.learners, runner.obs_dim, runner.act_dim)
        if state is not None:
            runner.restore(state.env_steps, state.train, state.heldout, state.episodes, state.nan_rejections,
                           state.counts)
        loaded = state is not None
    else:
        loaded = runner.load_checkpoint(resume=False)
    if not loaded:
        raise ConfigError("run_dir", f"{args.run_dir} has no checkpoint to evaluate")
    runner.log.path = Path(args.run_dir) / "eval.jsonl"
    record = runner.evaluate()
    print(json.dumps({"env_steps": record["env_steps"], "greedy_agent": record["greedy_agent"],
                      "returns": {n: a["eval_return"] for n, a in record["agents"].items()}}))
    return 0


def cmd_plot(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="avtd-dist plot")
    parser.add_argument("run_dir")
    parser.add_argument("--out", default=None, help="directory for the PNGs (default RUN_DIR/plots)")
    args = parser.parse_args(list(argv))
    require_extra("matplotlib", "analysis", "plot", "avtd-dist plot")
    from avtd_dist.plots import plot_run

    paths = plot_run(args.run_dir, args.out)
    print(json.dumps({"plots": [str(p) for p in paths]}))
    return 0


def cmd_export(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="avtd-dist export", description="One agent's actor as a standalone file "
                                     "(loadable with torch alone, or onnxruntime), its specs in <file>.json beside it.")
    parser.add_argument("run_dir")
    parser.add_argument("--agent", default="greedy", help="an agent's name, or greedy (the selected one)")
    parser.add_argument("--format", default="torchscript", choices=("torchscript", "onnx"))
    parser.add_argument("--out", default=None, help="the file (default RUN_DIR/export/<agent>.pt or .onnx)")
    args = parser.parse_args(list(argv))
    config = rundir.open_existing(args.run_dir)
    agent = None if args.agent == "greedy" else args.agent
    if agent is not None and agent not in config.agents:
        raise ConfigError("agent", f"unknown agent {agent!r}; agents: {', '.join(config.agents)}, or greedy")
    if args.format == "onnx":
        require_extra("onnxscript", "export", "format", "ONNX export")
    from avtd_dist.api import AVTD

    model = AVTD.load(args.run_dir)
    name = agent or model.greedy_agent or config.agents[0]
    out = Path(args.out) if args.out else (Path(args.run_dir) / "export" /
                                            f"{name}.{'pt' if args.format == 'torchscript' else 'onnx'}")
    paths = model.export(out, agent, args.format)
    print(json.dumps({"agent": name, "files": [str(p) for p in paths]}))
    return 0


def cmd_serve(argv: Sequence[str]) -> int:
    require_extra("grpc", "grpc", "serve", "avtd-dist serve")
    from avtd_dist.rpc.server import main as serve_main

    return serve_main(argv)


def cmd_bench(argv: Sequence[str]) -> int:
    from avtd_dist.bench import main as bench_main

    return bench_main(list(argv))


def cmd_analyze(argv: Sequence[str]) -> int:
    require_extra("scipy", "analysis", "analyze", "avtd-dist analyze")
    from avtd_dist.analysis.cli import main as analyze_main

    return analyze_main(list(argv))


COMMANDS: dict[str, Callable[[Sequence[str]], int]] = {
    "train": cmd_train, "resume": cmd_resume, "eval": cmd_eval, "bench": cmd_bench,
    "serve": cmd_serve,
    "analyze": cmd_analyze,
    "plot": cmd_plot,
    "export": cmd_export,
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    headless_rendering()
    if argv[:1] == ["--version"]:
        from avtd_dist.version import __version__

        print(f"avtd-dist {__version__}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        return _fail(f"unknown command {command!r}; allowed: {', '.join(COMMANDS)}")
    try:
        return COMMANDS[command](rest)
    except (ConfigError, SpecError, UsageError, UnsafeCheckpoint) as e:
        return _fail(str(e))
    except rundir.Interrupted as stop:
        print(f"avtd-dist: stopped at env step {stop.env_steps} of {stop.steps}, checkpoint written; "
              f"continue with: avtd-dist resume {stop.run_dir}", file=sys.stderr)
        return stop.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
