"""`avtd-dist bench scale`: learner throughput with 1 and 2 learner actors, and the replicas' memory.

Part 1 runs the service on one local Ray instance with one learner actor and with two, alternately,
`--repeats` times each (the same agent spec per learner, UTD high, a loose tolerance so the env
worker never holds the learners back) and measures, over the steady part of each run, the
aggregate learner updates/s and the fraction of each learner's wall time spent in update math
rather than waiting or RPC; the medians over the repetitions are the figures.
Part 2 fills a replay with synthetic Hopper-sized transitions and lets K learner actors build
their replicas: each learner's private memory growth against the size of one buffer copy.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist.bench.common import check_positive

STEADY_SKIP_S = 2.0  # Seconds after the first update that the window leaves out (start-up).


def _config(learners: int, args: argparse.Namespace, run_dir: Path):  # noqa: ANN202
    from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig, ServiceConfig

    agents = ("ln", "ln+wd0.01", "wd0.01", "droq0.01", "do0.03")[:learners]
    return ExperimentConfig(
        env=args.env, agents=agents, utd=args.utd, steps=args.steps, warmup=args.warmup, eval_every=args.steps,
        eval_episodes=1, mc_trajectories=1, checkpoint_every=0, progress=False, seed=0, backend="ray",
        run_dir=str(run_dir), sac=SACConfig(hidden_dims=tuple(args.hidden), batch_size=args.batch),
        avtd=AVTDConfig(validate_every=args.steps), service=ServiceConfig(
            tolerance=args.utd * args.steps, weight_sync_every=50, chunk_size=64, learner_checkpoint_every=10**9))


Sample = tuple[float, list[dict[str, Any]]]  # (time, every learner's stats)


def steady_window(samples: list[Sample], skip_s: float = STEADY_SKIP_S) -> tuple[Sample, Sample]:
    """The first and last sample of the window in which every learner is updating.

    It starts `skip_s` after the first sample with updates on every learner (start-up: the first
    replay fetch, the first allocations) and ends at the last sample before any learner reached
    its final count (the last sample's; UTD × training transitions, held-out steps add none), so
    neither a learner's idle tail after its last update nor the run's shutdown enters it.
    """
    final = [x["updates"] for x in samples[-1][1]] if samples else []
    busy = [(t, s) for t, s in samples if all(0 < x["updates"] < f for x, f in zip(s, final, strict=True))]
    if len(busy) < 2:
        raise RuntimeError("the run was too short to measure; raise --steps")
    start = next((i for i, (t, _) in enumerate(busy) if t >= busy[0][0] + skip_s), 0)
    return busy[min(start, len(busy) - 2)], busy[-1]


def measure_run(learners: int, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """One service run; learner stats sampled every 0.5 s; rates over the steady window."""
    import ray

    from avtd_dist import rundir
    from avtd_dist.service.driver import Service

    config = _config(learners, args, root / f"k{learners}")
    service: Any = Service(config, rundir.create(config))
    service.start()
    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()
    samples: list[tuple[float, list[dict[str, Any]]]] = []
    while runner.is_alive():
        stats = ray.get([h.stats.remote() for h in service.learners])
        samples.append((time.perf_counter(), stats))
        time.sleep(0.5)
    runner.join()
    try:  # The final counts, after the run (the learners answer until killed).
        samples.append((time.perf_counter(), ray.get([h.stats.remote() for h in service.learners], timeout=30)))
    except Exception:  # noqa: BLE001 - a learner already gone: the last sample taken holds the final counts.
        pass
    service.kill()
    (t0, a), (t1, b) = steady_window(samples)
    dt = t1 - t0
    updates = sum(y["updates"] - x["updates"] for x, y in zip(a, b, strict=True))
    # Each learner's fraction on its own clock (`wall_s` is read under the same lock as `update_s`),
    # so the latency of the stats calls does not enter it.
    walls = [y["wall_s"] - x["wall_s"] for x, y in zip(a, b, strict=True)]
    math_frac = [(y["update_s"] - x["update_s"]) / w for x, y, w in zip(a, b, walls, strict=True)]
    # The loop thread's CPU time against its wall time: the rest it did not run (descheduled while
    # the OS ran another process on its core, waiting for the GIL, blocked in a replay poll or at a
    # sync point of torch's intra-op threads, whose own CPU time is not counted), in an update or
    # between updates.
    off_cpu = [1.0 - (y["thread_cpu_s"] - x["thread_cpu_s"]) / w for x, y, w in zip(a, b, walls, strict=True)]
    # Time in replay polls (the RPC and the wait for its answer), part of the non-math remainder.
    replay = [(y["wait_s"] - x["wait_s"]) / w for x, y, w in zip(a, b, walls, strict=True)]
    return {"learners": learners, "updates_per_s": updates / dt, "window_s": dt,
            "math_fraction": float(np.mean(math_frac)), "off_cpu_fraction": float(np.mean(off_cpu)),
            "replay_fraction": float(np.mean(replay)), "threads": b[0]["threads"]}


def measure_memory(k: int, transitions: int) -> dict[str, Any]:
    """K learner actors replicate `transitions` synthetic Hopper-sized transitions; private memory per learner."""
    import ray

    from avtd_dist.config import ExperimentConfig
    from avtd_dist.service.blocks import default_block_size, transition_bytes
    from avtd_dist.service.learner_actor import LearnerActor
    from avtd_dist.service.replay_actor import ReplayActor
    from avtd_dist.service.timeline import columns

    obs, act = 11, 3
    agents = ("ln", "ln+wd0.01", "wd0.01", "droq0.01", "do0.03", "sn", "fn", "none")[:k]
    # warm-up = the whole budget: the learners only build replicas, they never update.
    config = ExperimentConfig(env="Hopper-v5", agents=agents, steps=transitions, warmup=transitions,
                              eval_every=transitions, progress=False)
    block = default_block_size(obs, act)
    replay: Any = ray.remote(ReplayActor).options(num_cpus=0.05, max_concurrency=16).remote(
        obs, act, transitions, None, block)
    learners: list[Any] = [ray.remote(LearnerActor).options(num_cpus=0.05, max_concurrency=4).remote(
        config.to_dict(), j, [j], obs, act, block, None, replay, 1) for j in range(k)]
    before = ray.get([h.stats.remote(memory=True) for h in learners])
    rng = np.random.default_rng(0)
    n = 0
    while n < transitions:
        m = min(4096, transitions - n)
        recs = [{"obs": o, "action": a, "reward": 0.0, "next_obs": o, "terminated": 0.0, "truncated": 0.0,
                 "episode": (n + i) // 1000, "split": 0, "inserted": True, "agent": 0, "done": False}
                for i, (o, a) in enumerate(zip(rng.normal(size=(m, obs)), rng.uniform(-1, 1, (m, act)), strict=True))]
        n = ray.get(replay.insert.remote(n, columns(recs, obs, act), {}))
    ray.get([h.sync.remote(transitions, 0, False, 600.0) for h in learners])
    after = ray.get([h.stats.remote(memory=True) for h in learners])
    for h in [replay, *learners]:
        ray.kill(h)
    copy = transitions * transition_bytes(obs, act)
    growth = [y["private_bytes"] - x["private_bytes"] for x, y in zip(before, after, strict=True)]
    return {"k": k, "transitions": transitions, "one_copy_mb": copy / 2**20,
            "private_growth_mb": [g / 2**20 for g in growth], "replica_private_mb":
            [y["replica_private_bytes"] / 2**20 for y in after],
            "shared_mb": [y["shared_bytes"] / 2**20 for y in after],
            "store_private_mb": [y["store_private_bytes"] / 2**20 for y in after],
            "store_shared_mb": [y["store_shared_bytes"] / 2**20 for y in after]}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="avtd-dist bench scale", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=400, help="env steps per run")
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--utd", type=int, default=20)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--repeats", type=int, default=3, help="runs of each learner count, interleaved; medians")
    p.add_argument("--skip-throughput", action="store_true", help="only the memory measurement")
    p.add_argument("--memory-k", type=int, default=5, help="learners in the memory measurement (0: skip it)")
    p.add_argument("--memory-transitions", type=int, default=200_000)
    args = p.parse_args(argv)
    check_positive(args, "steps", "utd", "batch", "hidden", "repeats", "memory_transitions")
    import ray

    from avtd_dist.config import ExperimentConfig
    from avtd_dist.service.driver import connect

    started = connect(ExperimentConfig(progress=False))
    try:
        load = os.getloadavg()
        with tempfile.TemporaryDirectory(prefix="avtd-scale-") as tmp:
            runs = [] if args.skip_throughput else [measure_run(k, args, Path(tmp) / f"rep{r}")
                                                    for r in range(args.repeats) for k in (1, 2)]
        print(f"bench scale: {args.env}, UTD {args.utd}, batch {args.batch}, hidden {args.hidden}, "
              f"{os.cpu_count()} CPUs, load average before {load[0]:.1f}")
        if runs:
            print_rows(runs)
        if args.memory_k:
            print_memory(measure_memory(args.memory_k, args.memory_transitions))
    finally:
        if started:
            ray.shutdown()
    return 0


def print_rows(runs: list[dict[str, Any]]) -> None:
    """Every run, then the medians over the repetitions (1 and 2 learners ran alternately)."""
    print(f"{'learner actors':>15} {'updates/s (all)':>16} {'per learner':>12} {'update math':>12} "
          f"{'replay polls':>13} {'window':>8} {'off CPU':>8}")
    for r in runs:
        print(f"{r['learners']:>15} {r['updates_per_s']:>16.1f} {r['updates_per_s'] / r['learners']:>12.1f} "
              f"{100 * r['math_fraction']:>11.1f}% {100 * r['replay_fraction']:>12.1f}% {r['window_s']:>7.1f}s "
              f"{100 * r['off_cpu_fraction']:>7.1f}%")
    med = {k: {f: float(np.median([r[f] for r in runs if r["learners"] == k])) for f in ("updates_per_s",
                                                                                        "math_fraction")}
           for k in (1, 2)}
    n = sum(r["learners"] == 1 for r in runs)
    print(f"medians over {n} runs each: updates/s {med[1]['updates_per_s']:.1f} (1 learner), "
          f"{med[2]['updates_per_s']:.1f} (2); update math {100 * med[1]['math_fraction']:.1f}% (1), "
          f"{100 * med[2]['math_fraction']:.1f}% (2)")
    print(f"scaling 2 vs 1: {med[2]['updates_per_s'] / med[1]['updates_per_s']:.2f}x (target 1.8x); "
          f"update-math fraction {100 * min(m['math_fraction'] for m in med.values()):.1f}% (target 95%)")


def print_memory(m: dict[str, Any]) -> None:
    k = m["k"]
    print(f"memory: {k} learners replicating {m['transitions']} Hopper transitions; one buffer copy "
          f"{m['one_copy_mb']:.1f} MiB ({k} copies: {k * m['one_copy_mb']:.1f} MiB)")
    print(f"  arrays each replica owns (open tails of D and D_heldout): {m['replica_private_mb'][0]:.1f} MiB")
    print("  object-store pages mapped per learner, private / shared: "
          + ", ".join(f"{p:.1f}/{s:.1f}" for p, s in zip(m["store_private_mb"], m["store_shared_mb"], strict=True))
          + " MiB")
    print("  whole-process private memory (USS) growth per learner: "
          + ", ".join(f"{g:.1f}" for g in m["private_growth_mb"]) + " MiB (allocator and RPC buffers included)")
