"""`avtd-dist bench fused`: K agents as one fused group vs K separate agents vs Stable-Baselines3.

Each side does one full update (critic, actor, temperature) of every agent, minibatch sampling
included; SB3's figure is per agent-update (one SAC.train step), so "fused vs SB3" is SB3's
time × K / the fused group's time.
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
from avtd_dist.specs import PAPER_AGENTS


def main(argv: list[str]) -> int:
    p = base_parser("fused", __doc__.splitlines()[0])
    p.add_argument("--agents", nargs="+", default=list(PAPER_AGENTS), help="agent specs (default: the paper's five)")
    p.add_argument("--critic-only", action="store_true", help="time critic updates only (no actor step)")
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim")
    from avtd_dist.bench.workloads import AVTDWorkload, SB3Workload
    from avtd_dist.specs import parse_agent_spec

    for a in args.agents:
        parse_agent_spec(a)  # A bad spec fails here with the grammar in the message.
    set_threads(args.threads, args.matmul_precision)
    k, actor = len(args.agents), not args.critic_only
    dims = (args.obs_dim, args.act_dim, args.hidden, args.batch)
    compiled = not args.eager
    fused = AVTDWorkload(args.agents, *dims, compile=compiled)
    eager = AVTDWorkload(args.agents, *dims)
    separate = [AVTDWorkload([a], *dims, seeds=[i], compile=compiled) for i, a in enumerate(args.agents)]
    sb3 = SB3Workload(*dims)
    fused_step = fused.step(actor)
    separate_steps = [w.step(actor) for w in separate]

    def all_separate() -> None:
        for s in separate_steps:
            s()

    start = time.perf_counter()
    fused_step()  # The first update compiles.
    if compiled:
        print(compile_report(fused.group) + f"; first update {time.perf_counter() - start:.1f} s, "
              "backward graphs included")
    cases = {"fused": fused_step, "separate": all_separate, "sb3": sb3.full if actor else sb3.critic}
    if compiled:
        cases["fused eager"] = eager.step(actor)
    other = other_matmul(fused.group, args.batch)
    if other:  # The same group with its products in the other library (SACConfig.matmul).
        cases["fused other"] = AVTDWorkload(args.agents, *dims, compile=compiled, matmul=other).step(actor)
        cases["fused other"]()  # Its first update compiles too.
    t = interleaved(cases, args.reps, args.iters)
    per_fused, per_sep, per_sb3 = t["fused"] / k, t["separate"] / k, t["sb3"]
    rows = [
        ["fused group", f"{t['fused'] * 1e3:.2f}", f"{per_fused * 1e3:.2f}", f"{per_sb3 / per_fused:.2f}x"],
        [f"{k} separate agents", f"{t['separate'] * 1e3:.2f}", f"{per_sep * 1e3:.2f}", f"{per_sb3 / per_sep:.2f}x"],
    ]
    if compiled:
        per_eager = t["fused eager"] / k
        rows.append(["fused group, eager", f"{t['fused eager'] * 1e3:.2f}", f"{per_eager * 1e3:.2f}",
                     f"{per_sb3 / per_eager:.2f}x"])
    if other:
        per_other = t["fused other"] / k
        rows.append([f"fused group, {MATMUL_NAMES[other]} products", f"{t['fused other'] * 1e3:.2f}",
                     f"{per_other * 1e3:.2f}", f"{per_sb3 / per_other:.2f}x"])
    rows.append(["sb3 (one agent)", f"{t['sb3'] * 1e3 * k:.2f} (x{k})", f"{per_sb3 * 1e3:.2f}", "1.00x"])
    kind = "full" if actor else "critic"
    print(f"{k} agents ({', '.join(args.agents)}), {kind} update, batch {args.batch}, hidden {args.hidden}, "
          f"dims {args.obs_dim}/{args.act_dim}, {'losses compiled' if compiled else 'eager'}, sampling "
          f"included, median of {args.reps}x{args.iters}; {machine()}")
    print(table(["case", f"ms per update of all {k}", "ms per agent-update", "speed-up vs sb3"], rows))
    print(f"fused vs separate: {t['separate'] / t['fused']:.2f}x")
    if compiled:
        print(f"compiled vs eager (the fused group): {t['fused eager'] / t['fused']:.2f}x")
    if other:
        print(f"oneDNN vs torch.bmm wide products (the fused group): "
              f"{onednn_ratio(t, 'fused', 'fused other', other):.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
