"""`avtd-dist bench e2e`: AVTD with the paper-gym settings vs five sequential SB3 SAC runs, end to end.

AVTD: the serial runner on the paper-gym preset (K = 5 paper agents, UTD 20, actor every 20
critic updates, held-out episodes, validation every 1,000 steps), all agents in one fused learner.
SB3: `--sb3-runs` SAC runs at UTD 20 (train_freq 1, gradient_steps 20, actor every step as SB3
does), one after another: together they do as many critic updates as AVTD's five agents. Both sides
are timed over the `--steps` env steps after the `--warmup` random ones; no evaluation runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

from avtd_dist.bench.common import add_precision_option, check_positive, machine, set_threads, table
from avtd_dist.runtime import MatmulPrecision


def time_avtd(env: str, warmup: int, steps: int, agents_per_learner: int, utd: int,
              seed: int = 0, matmul_precision: MatmulPrecision = "highest") -> tuple[float, int, float]:
    """Seconds for `steps` env steps of a paper-gym AVTD run at UTD `utd`, the critic updates done, and
    the seconds of the first step after warm-up, which is not timed: its first update compiles the
    critic loss (seconds to tens of seconds, once per run; a 300k-step run amortizes it)."""
    from avtd_dist import rundir
    from avtd_dist.config import preset
    from avtd_dist.runners.serial import SerialRunner

    base = preset("paper-gym")
    with tempfile.TemporaryDirectory(prefix="avtd-e2e-") as tmp:
        # A budget past the timed steps, so the runner's end-of-run evaluation is never reached.
        config = dataclasses.replace(
            base, env=env, utd=utd, steps=2 * (warmup + steps) + 1, warmup=warmup, seed=seed, eval_every=10**9,
            checkpoint_every=0, progress=False, torch_threads=None, matmul_precision=matmul_precision,
            run_dir=str(Path(tmp) / "run"),
            service=dataclasses.replace(base.service, agents_per_learner=agents_per_learner))
        runner = SerialRunner(config, rundir.create(config))
        # Warm-up counts training transitions (held-out episodes do not fill D).
        while runner.train.inserted < warmup:
            runner.step()
        first = time.perf_counter()
        runner.step()  # The first updates (and the compile).
        first = time.perf_counter() - first
        t0, start = time.perf_counter(), runner.env_steps
        done = sum(lr.updates * len(lr.indices) for lr in runner.learners)
        while runner.env_steps < start + steps:
            runner.step()
        return time.perf_counter() - t0, sum(lr.updates * len(lr.indices) for lr in runner.learners) - done, first


def time_sb3(env: str, warmup: int, steps: int, utd: int, seed: int) -> float:
    """Seconds for the `steps` env steps after warm-up of one SB3 SAC run at UTD `utd`."""
    from stable_baselines3.common.callbacks import BaseCallback

    from avtd_dist.bench.common import sb3_sac
    from avtd_dist.envs import make_env

    model = sb3_sac(make_env(env, seed), seed, (256, 256), 256, learning_starts=warmup, gradient_steps=utd,
                    buffer_size=warmup + steps)
    marks: dict[str, float] = {}

    class Clock(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == warmup:
                marks["start"] = time.perf_counter()
            return True

    model.learn(total_timesteps=warmup + steps, callback=Clock())
    return time.perf_counter() - marks["start"]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="avtd-dist bench e2e", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--warmup", type=int, default=5_000, help="random steps before updates (paper: 5,000)")
    p.add_argument("--steps", type=int, default=200, help="timed env steps after the warm-up")
    p.add_argument("--utd", type=int, default=20)
    p.add_argument("--sb3-runs", type=int, default=5, help="SB3 runs actually timed; the total is scaled to 5")
    p.add_argument("--agents-per-learner", type=int, default=5, help="5: one fused learner; 1: five learners")
    p.add_argument("--threads", type=int, default=None)
    add_precision_option(p)
    args = p.parse_args(argv)
    check_positive(args, "warmup", "steps", "utd", "sb3_runs", "agents_per_learner")
    from avtd_dist.config import ConfigError, preset
    from avtd_dist.envs import UnknownEnvError, check_env_id

    try:
        check_env_id(args.env)
    except UnknownEnvError as e:
        raise ConfigError("env", str(e)) from None
    set_threads(args.threads, args.matmul_precision)
    k = 5
    ours, ours_updates, first = time_avtd(args.env, args.warmup, args.steps, args.agents_per_learner, args.utd,
                                   matmul_precision=args.matmul_precision)
    runs = [time_sb3(args.env, args.warmup, args.steps, args.utd, seed) for seed in range(args.sb3_runs)]
    sb3 = sum(runs) * k / len(runs)
    updates = args.steps * args.utd * k
    print(f"end to end on {args.env}: {args.steps} env steps after {args.warmup} warm-up, UTD {args.utd} on both "
          f"sides, {k} agents; {machine()}")
    scaled = "" if len(runs) == k else f" ({len(runs)} timed, scaled to {k})"
    print(table(["side", "wall s", "env steps/s", "critic updates/s"], [
        [f"avtd paper-gym (agents_per_learner {args.agents_per_learner})", f"{ours:.1f}",
         f"{args.steps / ours:.2f}", f"{ours_updates / ours:.0f}"],
        [f"sb3 x{k} sequential{scaled}", f"{sb3:.1f}", f"{args.steps / sb3:.2f}",
         f"{updates / sb3:.0f}"],
    ]))
    print(f"critic updates in the timed steps: avtd {ours_updates} (held-out steps do none), sb3 {updates}; "
          f"sb3 also updates its actor at every one, avtd once per {preset('paper-gym').actor_update_period}")
    print(f"avtd's first step after warm-up (its first updates and the compile), not timed: {first:.1f} s")
    print(f"wall-time ratio avtd / sb3: {ours / sb3:.2f}")
    print(f"per critic update (avtd s/update / sb3 s/update): {ours / max(1, ours_updates) / (sb3 / updates):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
