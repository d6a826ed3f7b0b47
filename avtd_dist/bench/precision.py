"""`avtd-dist bench precision`: the fused group's update at float32 vs a reduced matmul precision.

Times, interleaved in one run, a fused full update of the K agents and SB3's single-agent update,
each under `highest` (float32 products) and under `--precision`: torch.set_float32_matmul_precision
is switched around every call, so both precisions see the same load. The speed-ups vs SB3 are
given against SB3 at the same precision and against SB3 at whichever precision ran it faster.

It also measures what the reduced precision does to the numbers: three copies of the group start
from the same seeds and take the same minibatches, two in float32 and one at `--precision`. After
`--drift-updates` updates it prints how far the reduced-precision copy's critic parameters are from
the float32 copy's, relative to how far training moved them, and how far its Q values (read at
float32 on fixed inputs) are, relative to their mean size; the second float32 copy is the control
(0 when the update is deterministic, as it is on a CPU).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence

import numpy as np
import torch

from avtd_dist.bench.common import base_parser, check_positive, interleaved, machine, set_threads, table
from avtd_dist.runtime import MATMUL_PRECISIONS
from avtd_dist.specs import PAPER_AGENTS


def under(precision: str, fn: Callable[[], object]) -> Callable[[], None]:
    """`fn` run with torch's float32 matmul precision set to `precision` (restored after)."""

    def run() -> None:
        before = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision(precision)
        try:
            fn()
        finally:
            torch.set_float32_matmul_precision(before)

    return run


def _flat(params: Sequence[torch.Tensor]) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in params])


def drift(agents: list[str], dims: tuple, precision: str, updates: int) -> dict[str, float]:
    """Relative distance of a `precision` copy and of a float32 control from a float32 reference."""
    from avtd_dist.bench.workloads import AVTDWorkload

    copies = {name: AVTDWorkload(agents, *dims) for name in ("reference", "control", precision)}
    start = _flat(copies["reference"].group.critic_params)
    feed = copies["reference"]
    probe = feed.buffer.sample(feed.batch, np.random.default_rng(12345))  # Fixed (s, a) the Q values are read at.
    for _ in range(updates):
        batch = feed.sample()
        for name, w in copies.items():
            under(precision if name == precision else "highest", functools.partial(w.group.update, batch, True))()
    ref = _flat(copies["reference"].group.critic_params)
    moved = float((ref - start).norm())
    with torch.no_grad():
        q_ref = copies["reference"].group.q_values(probe.obs, probe.action)
    out = {"moved": moved, "param_norm": float(ref.norm())}
    for name in ("control", precision):
        theta = _flat(copies[name].group.critic_params)
        with torch.no_grad():
            q = copies[name].group.q_values(probe.obs, probe.action)
        out[f"{name} params"] = float((theta - ref).norm()) / moved
        out[f"{name} q"] = float((q - q_ref).abs().mean() / q_ref.abs().mean())
    return out


def main(argv: list[str]) -> int:
    p = base_parser("precision", __doc__.splitlines()[0], precision_option=False)
    p.add_argument("--agents", nargs="+", default=list(PAPER_AGENTS), help="agent specs (default: the paper's five)")
    p.add_argument("--precision", choices=[m for m in MATMUL_PRECISIONS if m != "highest"], default="medium",
                   help="the reduced precision compared with highest (default: medium, bfloat16 products)")
    p.add_argument("--drift-updates", type=int, default=200, help="updates of the numerical comparison")
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim", "drift_updates")
    from avtd_dist.bench.workloads import AVTDWorkload, SB3Workload
    from avtd_dist.specs import parse_agent_spec

    for a in args.agents:
        parse_agent_spec(a)
    set_threads(args.threads)
    k, low = len(args.agents), args.precision
    dims = (args.obs_dim, args.act_dim, args.hidden, args.batch)
    fused, sb3 = AVTDWorkload(args.agents, *dims), SB3Workload(*dims)
    step = fused.step(True)
    t = interleaved({"fused highest": under("highest", step), f"fused {low}": under(low, step),
                     "sb3 highest": under("highest", sb3.full), f"sb3 {low}": under(low, sb3.full)},
                    args.reps, args.iters)
    rows = [[prec, f"{t['fused ' + prec] * 1e3:.2f}", f"{t['fused ' + prec] / k * 1e3:.2f}",
             f"{t['sb3 ' + prec] * 1e3:.2f}", f"{t['sb3 ' + prec] * k / t['fused ' + prec]:.2f}x",
             f"{min(t['sb3 highest'], t['sb3 ' + low]) * k / t['fused ' + prec]:.2f}x"]
            for prec in ("highest", low)]
    print(f"{k} agents ({', '.join(args.agents)}) fused, full update, batch {args.batch}, hidden {args.hidden}, "
          f"dims {args.obs_dim}/{args.act_dim}, sampling included, median of {args.reps}x{args.iters}; {machine()}")
    print(table(["matmul precision", f"ms per update of all {k}", "ms per agent-update", "sb3 ms per update",
                 "speed-up vs sb3 (same precision)", "speed-up vs sb3 (its faster precision)"], rows))
    print(f"fused {low} vs fused highest: {t['fused highest'] / t['fused ' + low]:.2f}x; "
          f"sb3 {low} vs sb3 highest: {t['sb3 highest'] / t['sb3 ' + low]:.2f}x")
    d = drift(args.agents, dims, low, args.drift_updates)
    print(f"after {args.drift_updates} identical full updates (training moved the critic parameters by "
          f"{d['moved']:.3g}, norm {d['param_norm']:.3g}):")
    print(table(["copy", "‖θ − θ_fp32‖ / ‖θ_fp32 − θ_0‖", "mean abs(Q − Q_fp32) / mean abs(Q_fp32)"], [
        ["float32 control", f"{d['control params']:.2e}", f"{d['control q']:.2e}"],
        [low, f"{d[low + ' params']:.2e}", f"{d[low + ' q']:.2e}"],
    ]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
