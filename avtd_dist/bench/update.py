"""`avtd-dist bench update`: one SAC update of this agent vs Stable-Baselines3's SAC, side by side.

Same network (twin critics and actor of `--hidden`), batch, and dimensions (Hopper's by default);
the full update takes the actor and temperature step every time, as SB3 does. Both sides sample
their minibatch from their own replay buffer inside the timed region.
"""

from __future__ import annotations

import sys

from avtd_dist import native
from avtd_dist.bench.common import base_parser, check_positive, interleaved, machine, set_threads, table


def main(argv: list[str]) -> int:
    p = base_parser("update", __doc__.splitlines()[0])
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim")
    from avtd_dist.bench.workloads import AVTDWorkload, SB3Workload

    set_threads(args.threads, args.matmul_precision)
    ours = AVTDWorkload(["none"], args.obs_dim, args.act_dim, args.hidden, args.batch)
    sb3 = SB3Workload(args.obs_dim, args.act_dim, args.hidden, args.batch)
    full = ours.step(True)

    def full_torch_products() -> None:  # The same update with its wide products in torch's bmm.
        with native.gemm_override(False):
            full()

    def full_plain_stores() -> None:  # The same update with its ReLU layers' row work in their own passes.
        with native.plain_stores():
            full()

    cases = {"avtd critic": ours.step(False), "sb3 critic": sb3.critic, "avtd full": full, "sb3 full": sb3.full}
    if native.gemm_on():
        cases["avtd full, torch products"] = full_torch_products
        cases["avtd full, plain stores"] = full_plain_stores
    t = interleaved(cases, args.reps, args.iters)
    rows = [[kind, f"{t['avtd ' + kind] * 1e3:.2f}", f"{t['sb3 ' + kind] * 1e3:.2f}",
             f"{t['sb3 ' + kind] / t['avtd ' + kind]:.2f}x"] for kind in ("critic", "full")]
    print(f"single-agent SAC update, batch {args.batch}, hidden {args.hidden}, dims {args.obs_dim}/{args.act_dim}, "
          f"replay sampling included on both sides, median of {args.reps}x{args.iters}; {machine()}")
    print(table(["update", "avtd ms", "sb3 ms", "speed-up (sb3 / avtd)"], rows))
    if "avtd full, torch products" in t:
        print(f"C product kernel vs torch bmm (the full update's wide products): "
              f"{t['avtd full, torch products'] / t['avtd full']:.2f}x "
              f"({t['avtd full, torch products'] * 1e3:.2f} ms with torch's)")
        print(f"ReLU layers' row work in the products' stores vs in row passes (the full update): "
              f"{t['avtd full, plain stores'] / t['avtd full']:.2f}x ({t['avtd full, plain stores'] * 1e3:.2f} ms "
              f"with row passes)")
    else:
        print(f"C product kernel not in use ({native.gemm_choice()[1]}): the update ran torch's bmm")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
