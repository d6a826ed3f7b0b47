"""`avtd-dist bench parity`: this SAC vs Stable-Baselines3's SAC, matched hyperparameters, eval returns.

Both sides: lr 3e-4, batch 256, (256, 256), τ 0.005, γ 0.99, α learned from 1.0 towards −|A|/2,
5,000 random warm-up steps (SB3's learning_starts), then one gradient step per env step, and the
same evaluation (10 deterministic episodes every `--eval-every` steps on the same episode seeds).
This SAC runs as the serial runner with the single agent `none` and no held-out episodes, so it
trains on every transition exactly as SB3 does.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from avtd_dist.bench.common import check_positive, machine, mean_se, sb3_sac, table

NO_HELDOUT = 10**9  # Training episodes between held-out ones: none within any run.


def run_avtd(env: str, seed: int, steps: int, warmup: int, eval_every: int, episodes: int) -> dict[int, float]:
    """This SAC (agent `none`, UTD 1) through the serial runner; eval return per env step count."""
    import torch

    from avtd_dist import rundir
    from avtd_dist.config import AVTDConfig, ExperimentConfig
    from avtd_dist.runners.serial import SerialRunner

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="avtd-parity-") as tmp:
        config = ExperimentConfig(
            env=env, agents=("none",), utd=1, actor_update_period=1, steps=steps, warmup=warmup, seed=seed,
            eval_every=eval_every, eval_episodes=episodes, mc_trajectories=1, checkpoint_every=0,
            torch_threads=1, progress=False, run_dir=str(Path(tmp) / "run"),
            avtd=AVTDConfig(heldout_every=NO_HELDOUT, validate_every=NO_HELDOUT, train_td_samples=256),
        )
        path = rundir.create(config)
        SerialRunner(config, path).run()
        lines = (path / rundir.METRICS).read_text().splitlines()
    return {rec["env_steps"]: rec["eval_return"] for rec in map(json.loads, lines)}


def run_sb3(env: str, seed: int, steps: int, warmup: int, eval_every: int, episodes: int) -> dict[int, float]:
    """SB3's SAC with matched hyperparameters; evaluated by the same rollout code and seeds."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from avtd_dist.envs import make_env
    from avtd_dist.evaluation import rollout

    torch.set_num_threads(1)
    train_env, eval_env = make_env(env, seed), make_env(env, seed + 1)
    model = sb3_sac(train_env, seed, (256, 256), 256, learning_starts=warmup, buffer_size=steps)
    returns: dict[int, float] = {}

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            t = self.num_timesteps
            if t % eval_every == 0 or t == steps:
                ro = rollout(eval_env, lambda o: model.predict(o, deterministic=True)[0], episodes, seed)
                returns[t] = float(np.mean(ro.returns))
            return True

    model.learn(total_timesteps=steps, callback=Evaluate())
    return returns


RUNNERS = {"avtd": run_avtd, "sb3": run_sb3}


def _job(impl: str, env: str, seed: int, steps: int, warmup: int, eval_every: int, episodes: int) -> dict:
    t0 = time.perf_counter()
    curve = RUNNERS[impl](env, seed, steps, warmup, eval_every, episodes)
    return {"impl": impl, "seed": seed, "curve": curve, "wall_s": time.perf_counter() - t0}


def summarize(results: list[dict], steps: int) -> str:
    rows = []
    for impl in RUNNERS:
        runs = sorted((r for r in results if r["impl"] == impl), key=lambda r: r["seed"])
        if not runs:
            continue
        finals = [r["curve"][max(r["curve"])] for r in runs]
        # The mean over the last two evaluations smooths one noisy evaluation per seed.
        lasts = [float(np.mean([r["curve"][t] for t in sorted(r["curve"])[-2:]])) for r in runs]
        m, se = mean_se(finals)
        m2, se2 = mean_se(lasts)
        rows.append([impl, len(runs), f"{m:.0f} ± {se:.0f}", f"{m2:.0f} ± {se2:.0f}",
                     " ".join(f"{f:.0f}" for f in finals), f"{np.mean([r['wall_s'] for r in runs]):.0f}"])
    return table(["implementation", "seeds", f"eval return at {steps} (mean ± SE)", "mean of last 2 evals",
                  "per seed", "wall s / run"], rows)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="avtd-dist bench parity", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--warmup", type=int, default=5_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed … first-seed + seeds − 1")
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (each uses one torch thread)")
    p.add_argument("--impl", choices=[*RUNNERS, "both"], default="both")
    p.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = p.parse_args(argv)
    check_positive(args, "steps", "seeds", "eval_every", "episodes", "jobs")
    from avtd_dist.envs import UnknownEnvError, check_env_id

    try:
        check_env_id(args.env)
    except UnknownEnvError as e:
        from avtd_dist.config import ConfigError

        raise ConfigError("env", str(e)) from None
    impls = list(RUNNERS) if args.impl == "both" else [args.impl]
    jobs = [(impl, args.env, seed, args.steps, args.warmup, args.eval_every, args.episodes)
            for seed in range(args.first_seed, args.first_seed + args.seeds) for impl in impls]
    print(f"parity on {args.env}: {args.steps} steps, {args.seeds} seeds, warm-up {args.warmup}; {machine()}",
          flush=True)
    results = []
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_job, *j) for j in jobs]
        for fut in as_completed(futures):
            r = fut.result()
            results.append(r)
            curve = " ".join(f"{t}:{v:.0f}" for t, v in sorted(r["curve"].items()))
            print(f"  {r['impl']} seed {r['seed']} ({r['wall_s']:.0f} s): {curve}", flush=True)
    print(summarize(results, args.steps))
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
