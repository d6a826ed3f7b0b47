"""`avtd-dist bench gpu`: ms per fused K = 5 update on CUDA, and a paper-gym run's projected wall time.

The fused group runs eagerly on the GPU, and optionally with its losses compiled by torch.compile
with CUDA graphs (`--compile`, what a learner on CUDA does by default; a compile failure falls back
to eager and says so). The projection of a full paper-gym run (300k env steps, 5k warm-up, UTD 20,
actor every 20 critic updates) adds the measured cost of one env step with the acting policy.
Without CUDA it says so and exits 0.
"""

from __future__ import annotations

import sys
import time

import torch

from avtd_dist.bench.common import base_parser, check_positive, table
from avtd_dist.specs import PAPER_AGENTS

PAPER_STEPS, PAPER_WARMUP, PAPER_UTD, PAPER_PERIOD = 300_000, 5_000, 20, 20


def cuda_time(fn, reps: int, iters: int) -> float:  # noqa: ANN001
    """Median seconds per call, synchronizing the device around each repetition."""
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) / iters)
    return sorted(times)[len(times) // 2]


def env_step_time(env_id: str, group, n: int = 500) -> float:  # noqa: ANN001
    """Seconds per env step with agent 0 acting (observation to GPU, action back)."""
    import numpy as np

    from avtd_dist.envs import make_env

    env = make_env(env_id, 0)
    obs, _ = env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(np.asarray(group.act(0, obs, False, gen)))
        if term or trunc:
            obs, _ = env.reset()
    return (time.perf_counter() - t0) / n


def main(argv: list[str]) -> int:
    p = base_parser("gpu", __doc__.splitlines()[0])
    p.add_argument("--agents", nargs="+", default=list(PAPER_AGENTS))
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--compile", action="store_true", help="also time the group with torch.compile")
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim")
    if not torch.cuda.is_available():
        print(f"avtd-dist bench gpu: no CUDA device here (torch {torch.__version__}); nothing to measure")
        return 0
    from avtd_dist.bench.workloads import AVTDWorkload

    torch.set_float32_matmul_precision(args.matmul_precision)  # high: TF32 on GPUs that have it.
    work = AVTDWorkload(args.agents, args.obs_dim, args.act_dim, args.hidden, args.batch, device="cuda")
    modes = {"eager": work}
    if args.compile:
        compiled = AVTDWorkload(args.agents, args.obs_dim, args.act_dim, args.hidden, args.batch, device="cuda",
                                compile=True)  # As a learner on CUDA runs (ExperimentConfig.compile auto).
        try:
            t0 = time.perf_counter()
            compiled.step(True)()
            torch.cuda.synchronize()
            if compiled.group.runs_compiled():
                print(f"torch.compile: first update (compilation) took {time.perf_counter() - t0:.1f} s")
                modes["compiled"] = compiled
            else:  # The group logged why and runs eagerly: timing it would time eager code.
                print("torch.compile failed (see the warning above); eager only")
        except Exception as e:  # noqa: BLE001 - any compiler failure means: report and stay eager
            print(f"torch.compile failed ({type(e).__name__}: {e}); eager only")
    step_s = env_step_time(args.env, work.group)
    rows = []
    for name, w in modes.items():
        critic = cuda_time(w.step(False), args.reps, args.iters)
        full = cuda_time(w.step(True), args.reps, args.iters)
        updates = (PAPER_STEPS - PAPER_WARMUP) * PAPER_UTD
        run_s = updates * ((PAPER_PERIOD - 1) * critic + full) / PAPER_PERIOD + PAPER_STEPS * step_s
        rows.append([name, f"{critic * 1e3:.2f}", f"{full * 1e3:.2f}", f"{step_s * 1e3:.2f}", f"{run_s / 3600:.2f}"])
    print(f"fused K = {len(args.agents)} on {torch.cuda.get_device_name()}, batch {args.batch}, hidden {args.hidden}, "
          f"dims {args.obs_dim}/{args.act_dim}, matmul precision {args.matmul_precision}, "
          f"median of {args.reps}x{args.iters}")
    print(table(["mode", "ms / critic update", "ms / full update", "ms / env step", "paper-gym run (300k) h"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
