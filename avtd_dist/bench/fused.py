"""`avtd-dist bench fused`: K agents as one fused group vs K separate agents vs Stable-Baselines3.

Each side does one full update (critic, actor, temperature) of every agent, minibatch sampling
included; SB3's figure is per agent-update (one SAC.train step), so "fused vs SB3" is SB3's
time × K / the fused group's time.
"""

from __future__ import annotations

import sys

from avtd_dist import mlp_kernel, native
from avtd_dist.bench.common import base_parser, check_positive, interleaved, machine, set_threads, table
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
    fused = AVTDWorkload(args.agents, *dims)
    separate = [AVTDWorkload([a], *dims, seeds=[i]) for i, a in enumerate(args.agents)]
    sb3 = SB3Workload(*dims)
    fused_step = fused.step(actor)
    separate_steps = [w.step(actor) for w in separate]

    def all_separate() -> None:
        for s in separate_steps:
            s()

    products_on = native.gemm_on()

    def fused_torch_rows() -> None:  # The same group with its hidden layers' row work as torch kernels
        with native.disabled(), native.gemm_override(products_on):  # (and its products as they were).
            fused_step()

    def fused_plain_heads() -> None:  # The same group with its narrow products (heads, d/da) as plain bmm.
        narrow, mlp_kernel.NARROW = mlp_kernel.NARROW, 0
        try:
            fused_step()
        finally:
            mlp_kernel.NARROW = narrow

    def fused_torch_products() -> None:  # The same group with its wide products in torch's bmm.
        with native.gemm_override(False):
            fused_step()

    def fused_plain_stores() -> None:  # The same group with its ReLU layers' row work in their own passes.
        with native.plain_stores():
            fused_step()

    cases = {"fused": fused_step, "separate": all_separate, "sb3": sb3.full if actor else sb3.critic,
             "fused, plain heads": fused_plain_heads}
    if native.unavailable_reason() is None:
        cases["fused, torch rows"] = fused_torch_rows
    if products_on:
        cases["fused, torch products"] = fused_torch_products
        cases["fused, plain stores"] = fused_plain_stores
    t = interleaved(cases, args.reps, args.iters)
    per_fused, per_sep, per_sb3 = t["fused"] / k, t["separate"] / k, t["sb3"]
    rows = [
        ["fused group", f"{t['fused'] * 1e3:.2f}", f"{per_fused * 1e3:.2f}", f"{per_sb3 / per_fused:.2f}x"],
        [f"{k} separate agents", f"{t['separate'] * 1e3:.2f}", f"{per_sep * 1e3:.2f}", f"{per_sb3 / per_sep:.2f}x"],
        ["sb3 (one agent)", f"{t['sb3'] * 1e3 * k:.2f} (x{k})", f"{per_sb3 * 1e3:.2f}", "1.00x"],
    ]
    kind = "full" if actor else "critic"
    print(f"{k} agents ({', '.join(args.agents)}), {kind} update, batch {args.batch}, hidden {args.hidden}, "
          f"dims {args.obs_dim}/{args.act_dim}, sampling included, median of {args.reps}x{args.iters}; {machine()}")
    print(table(["case", f"ms per update of all {k}", "ms per agent-update", "speed-up vs sb3"], rows))
    print(f"fused vs separate: {t['separate'] / t['fused']:.2f}x")
    narrow = "in the C kernel" if products_on else "transposed"
    print(f"narrow products {narrow} vs plain bmm (the fused group): {t['fused, plain heads'] / t['fused']:.2f}x "
          f"({t['fused, plain heads'] * 1e3:.2f} ms with plain bmm)")
    if "fused, torch rows" in t:
        print(f"C row kernel vs torch row operations (the fused group's hidden layers): "
              f"{t['fused, torch rows'] / t['fused']:.2f}x ({t['fused, torch rows'] * 1e3:.2f} ms with torch's)")
    else:
        print(f"C row kernel not in use ({native.unavailable_reason()}): the fused group ran torch row operations")
    if "fused, torch products" in t:
        print(f"C product kernel vs torch bmm (the fused group's wide products): "
              f"{t['fused, torch products'] / t['fused']:.2f}x "
              f"({t['fused, torch products'] * 1e3:.2f} ms with torch's)")
        print(f"ReLU layers' row work in the products' stores vs in row passes (the fused group): "
              f"{t['fused, plain stores'] / t['fused']:.2f}x ({t['fused, plain stores'] * 1e3:.2f} ms with row passes)")
    else:
        print(f"C product kernel not in use ({native.gemm_choice()[1]}): the fused group ran torch's bmm")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
