"""`avtd-dist bench e2e`: AVTD with the paper-gym settings vs five sequential SB3 SAC runs, end to end.

AVTD: the serial runner on the paper-gym preset (K = 5 paper agents, UTD 20, actor every 20
critic updates, held-out episodes, validation every 1,000 steps), all agents in one fused learner.
SB3: `--sb3-runs` SAC runs at UTD 20 (train_freq 1, gradient_steps 20, actor every step as SB3
does): together they do as many critic updates as AVTD's five agents. Both sides are timed over the
`--steps` env steps after the `--warmup` random ones; no evaluation runs. The timed steps are
interleaved in `--rounds` rounds (AVTD's next steps, then each SB3 run's), so that a host whose speed
drifts during the bench slows both sides alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

from avtd_dist.bench.common import add_precision_option, check_positive, machine, set_threads, table
from avtd_dist.runtime import MatmulPrecision


class AVTDSide:
    """A paper-gym AVTD run at UTD `utd`, warmed up and past its first training step, which is timed on
    its own (`first`): its first update compiles the losses (seconds to tens of seconds, once
    per run; a 300k-step run amortizes it). `advance(n)` times the next n env steps."""

    def __init__(self, env: str, warmup: int, steps: int, agents_per_learner: int, utd: int, tmp: Path,
                 seed: int = 0, matmul_precision: MatmulPrecision = "highest") -> None:
        from avtd_dist import rundir
        from avtd_dist.config import preset
        from avtd_dist.runners.serial import SerialRunner

        base = preset("paper-gym")
        # A budget past the timed steps, so the runner's end-of-run evaluation is never reached.
        config = dataclasses.replace(
            base, env=env, utd=utd, steps=2 * (warmup + steps) + 1, warmup=warmup, seed=seed, eval_every=10**9,
            checkpoint_every=0, progress=False, torch_threads=None, matmul_precision=matmul_precision,
            run_dir=str(tmp / "run"), service=dataclasses.replace(base.service, agents_per_learner=agents_per_learner))
        self.runner = runner = SerialRunner(config, rundir.create(config))
        while runner.train.inserted < warmup:  # Warm-up counts training transitions (held-out ones do not fill D).
            runner.step()
        start = time.perf_counter()
        runner.step()
        self.first = time.perf_counter() - start
        self._updates_at_start = self._updates()

    def _updates(self) -> int:
        return sum(lr.updates * len(lr.indices) for lr in self.runner.learners)

    @property
    def updates(self) -> int:
        """Critic updates (per agent, summed) in the timed steps so far."""
        return self._updates() - self._updates_at_start

    def advance(self, n: int) -> float:
        start, stop = time.perf_counter(), self.runner.env_steps + n
        while self.runner.env_steps < stop:
            self.runner.step()
        return time.perf_counter() - start


class SB3Side:
    """One SB3 SAC run at UTD `utd` past its `warmup` random steps (untimed); `advance(n)` times its next
    n env steps, each with `utd` gradient steps."""

    def __init__(self, env: str, warmup: int, steps: int, utd: int, seed: int) -> None:
        from avtd_dist.bench.common import sb3_sac
        from avtd_dist.envs import make_env

        self.model = sb3_sac(make_env(env, seed), seed, (256, 256), 256, learning_starts=warmup, gradient_steps=utd,
                             buffer_size=warmup + steps)
        self.model.learn(total_timesteps=warmup)  # Random actions, no updates (learning_starts).

    def advance(self, n: int) -> float:
        start = time.perf_counter()
        self.model.learn(total_timesteps=n, reset_num_timesteps=False)  # Goes on from the last step.
        return time.perf_counter() - start


def chunks(total: int, rounds: int) -> list[int]:
    """`total` split into `rounds` near-equal positive parts."""
    rounds = min(rounds, total)
    return [total // rounds + (i < total % rounds) for i in range(rounds)]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="avtd-dist bench e2e", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--warmup", type=int, default=5_000, help="random steps before updates (paper: 5,000)")
    p.add_argument("--steps", type=int, default=200, help="timed env steps after the warm-up")
    p.add_argument("--utd", type=int, default=20)
    p.add_argument("--sb3-runs", type=int, default=5, help="SB3 runs actually timed; the total is scaled to 5")
    p.add_argument("--agents-per-learner", type=int, default=5, help="5: one fused learner; 1: five learners")
    p.add_argument("--rounds", type=int, default=5, help="rounds the timed steps are interleaved in")
    p.add_argument("--threads", type=int, default=None)
    add_precision_option(p)
    args = p.parse_args(argv)
    check_positive(args, "warmup", "steps", "utd", "sb3_runs", "agents_per_learner", "rounds")
    from avtd_dist.config import ConfigError, preset
    from avtd_dist.envs import UnknownEnvError, check_env_id

    try:
        check_env_id(args.env)
    except UnknownEnvError as e:
        raise ConfigError("env", str(e)) from None
    set_threads(args.threads, args.matmul_precision)
    k = 5
    scale = k / args.sb3_runs
    with tempfile.TemporaryDirectory(prefix="avtd-e2e-") as tmp:
        ours_side = AVTDSide(args.env, args.warmup, args.steps, args.agents_per_learner, args.utd, Path(tmp),
                             matmul_precision=args.matmul_precision)
        sb3_sides = [SB3Side(args.env, args.warmup, args.steps, args.utd, seed) for seed in range(args.sb3_runs)]
        rounds: list[tuple[float, float]] = []
        for n in chunks(args.steps, args.rounds):
            ours_t = ours_side.advance(n)
            rounds.append((ours_t, sum(s.advance(n) for s in sb3_sides) * scale))
        ours_updates, first = ours_side.updates, ours_side.first
    ours, sb3 = sum(r[0] for r in rounds), sum(r[1] for r in rounds)
    updates = args.steps * args.utd * k
    print(f"end to end on {args.env}: {args.steps} env steps after {args.warmup} warm-up, UTD {args.utd} on both "
          f"sides, {k} agents, interleaved in {len(rounds)} rounds; {machine()}")
    scaled = "" if args.sb3_runs == k else f" ({args.sb3_runs} timed, scaled to {k})"
    print(table(["side", "wall s", "env steps/s", "critic updates/s"], [
        [f"avtd paper-gym (agents_per_learner {args.agents_per_learner})", f"{ours:.1f}",
         f"{args.steps / ours:.2f}", f"{ours_updates / ours:.0f}"],
        [f"sb3 x{k} sequential{scaled}", f"{sb3:.1f}", f"{args.steps / sb3:.2f}",
         f"{updates / sb3:.0f}"],
    ]))
    print(f"critic updates in the timed steps: avtd {ours_updates} (held-out steps do none), sb3 {updates}; "
          f"sb3 also updates its actor at every one, avtd once per {preset('paper-gym').actor_update_period}")
    print(f"avtd's first step after warm-up (its first updates and the compile), not timed: {first:.1f} s")
    ratios = [a / b for a, b in rounds]
    print(f"wall-time ratio avtd / sb3: {ours / sb3:.2f} (per round: median {statistics.median(ratios):.2f}, "
          f"{min(ratios):.2f}-{max(ratios):.2f})")
    print(f"per critic update (avtd s/update / sb3 s/update): {ours / max(1, ours_updates) / (sb3 / updates):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
