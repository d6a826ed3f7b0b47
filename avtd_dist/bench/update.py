"""`avtd-dist bench update`: one SAC update of this agent vs Stable-Baselines3's SAC, side by side.

Same network (twin critics and actor of `--hidden`), batch, and dimensions (Hopper's by default);
the full update takes the actor and temperature step every time, as SB3 does. Both sides sample
their minibatch from their own replay buffer inside the timed region. The default path (both
losses compiled) and the eager update are timed in the same interleaved run.
"""

from __future__ import annotations

import sys
import time

from avtd_dist.bench.common import (
    MATMUL_NAMES,
    base_parser,
    check_positive,
    compile_report,
    interleaved,
    machine,
    onednn_ratio,
    other_matmul,
    set_threads,
    table,
)


def main(argv: list[str]) -> int:
    p = base_parser("update", __doc__.splitlines()[0])
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim")
    from avtd_dist.bench.workloads import AVTDWorkload, SB3Workload

    set_threads(args.threads, args.matmul_precision)
    dims = (args.obs_dim, args.act_dim, args.hidden, args.batch)
    eager = AVTDWorkload(["none"], *dims)
    sb3 = SB3Workload(*dims)
    cases = {"sb3 critic": sb3.critic, "sb3 full": sb3.full, "eager critic": eager.step(False),
             "eager full": eager.step(True)}
    start = time.perf_counter()
    if not args.eager:
        ours = AVTDWorkload(["none"], *dims, compile=True)
        ours.step(True)()  # The first update compiles.
        print(compile_report(ours.group) + f"; first update {time.perf_counter() - start:.1f} s, "
              "backward graphs included")
        cases.update({"avtd critic": ours.step(False), "avtd full": ours.step(True)})
    other = other_matmul(eager.group, args.batch)
    if other:  # The default path with its products in the other library (SACConfig.matmul).
        cases["other full"] = AVTDWorkload(["none"], *dims, compile=not args.eager, matmul=other).step(True)
        cases["other full"]()  # Its first update compiles.
    t = interleaved(cases, args.reps, args.iters)
    main_side = "eager" if args.eager else "avtd"
    rows = [[kind, f"{t[f'{main_side} {kind}'] * 1e3:.2f}", f"{t['eager ' + kind] * 1e3:.2f}",
             f"{t['sb3 ' + kind] * 1e3:.2f}", f"{t['sb3 ' + kind] / t[f'{main_side} {kind}']:.2f}x",
             f"{t['sb3 ' + kind] / t['eager ' + kind]:.2f}x"] for kind in ("critic", "full")]
    print(f"single-agent SAC update, batch {args.batch}, hidden {args.hidden}, dims {args.obs_dim}/{args.act_dim}, "
          f"replay sampling included on both sides, median of {args.reps}x{args.iters}; {machine()}")
    print(table(["update", f"avtd ms ({'eager' if args.eager else 'default'})", "avtd eager ms", "sb3 ms",
                 "speed-up (sb3 / avtd)", "eager speed-up"], rows))
    if other:
        print(f"full update with {MATMUL_NAMES[other]} products: {t['other full'] * 1e3:.2f} ms, "
              f"{t['sb3 full'] / t['other full']:.2f}x sb3; oneDNN vs torch.bmm wide products: "
              f"{onednn_ratio(t, f'{main_side} full', 'other full', other):.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
