"""`avtd-dist bench flops`: the update's analytic matmul FLOPs / its time / the machine's matmul rate.

Only the matrix products are counted (2 FLOPs per multiply-add), the work an ideal implementation
cannot avoid; elementwise work (ReLU, LayerNorm, Adam) is the overhead the utilization exposes.
The bench also records every matrix product one update really runs (shapes, from the dispatcher),
checks their FLOPs against the analytic count, and times those products alone, interleaved with
the updates: the matmul floor, and so how much of the update's time is not matmul work.
The update runs as `bench update` runs it by default (its losses compiled).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import torch

from avtd_dist.bench.common import base_parser, check_positive, interleaved, machine, set_threads, table

MM_PER_ITER = 10
MATMUL_OPS = ("bmm", "baddbmm", "mm", "addmm", "member_mm")  # member_mm: avtd_dist.products' oneDNN products.


def record_matmuls(fn: Callable[[], object]) -> list[tuple[str, tuple[int, ...], tuple[int, ...]]]:
    """The matrix products one call of `fn` dispatches (forward and backward): (op, A's shape, B's shape)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    calls: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = []

    class Recorder(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
            name = func.overloadpacket.__name__
            if name in MATMUL_OPS:
                a, b = (args[0], args[1]) if name in ("bmm", "mm", "member_mm") else (args[1], args[2])
                calls.append((name, tuple(a.shape), tuple(b.shape)))
            return func(*args, **(kwargs or {}))

    with Recorder():
        fn()
    return calls


def matmul_flops(calls: Sequence[tuple[str, tuple[int, ...], tuple[int, ...]]]) -> float:
    total = 0.0
    for _, a, b in calls:
        batch = a[0] if len(a) == 3 else 1
        total += 2.0 * batch * a[-2] * a[-1] * b[-1]
    return total


def matmul_replay(calls: Sequence[tuple[str, tuple[int, ...], tuple[int, ...]]]) -> Callable[[], None]:
    """The same products on contiguous random operands of the same shapes, each in the library it ran
    in (oneDNN's `member_mm` or torch's), torch's outputs preallocated."""
    from avtd_dist.products import member_mm

    operands = []
    for name, a, b in calls:
        x, y = torch.randn(a), torch.randn(b)
        operands.append((name == "member_mm", x, y, torch.empty(*a[:-1], b[-1])))

    def run() -> None:
        for onednn, x, y, out in operands:
            if onednn:
                member_mm(x, y)
            else:
                (torch.bmm if x.dim() == 3 else torch.mm)(x, y, out=out)

    return run


def _macs(dims: Sequence[int]) -> int:
    return sum(i * o for i, o in zip(dims[:-1], dims[1:]))


def update_flops(obs_dim: int, act_dim: int, hidden: Sequence[int], batch: int, update_actor: bool,
                 agents: int = 1, critics: int = 2) -> float:
    """Matmul FLOPs of one SAC update of `agents` agents (twin critics each).

    Critic step: the actor at s′ and the target critics at (s′, a′) forward; the critics forward,
    then backward for the weight gradients and the input gradients of every layer but the first.
    Actor step: the actor forward, the critics forward and backward to the action (input
    gradients of every layer, the first layer's for the action columns alone; no weight
    gradients), then the actor's backward.
    """
    critic = [obs_dim + act_dim, *hidden, 1]
    actor = [obs_dim, *hidden, 2 * act_dim]
    c, a = _macs(critic), _macs(actor)
    c_first, a_first = critic[0] * critic[1], actor[0] * actor[1]
    macs = a + critics * c + critics * (c + c + (c - c_first))
    if update_actor:
        macs += a + critics * (c + c - obs_dim * hidden[0]) + a + (a - a_first)
    return 2.0 * macs * batch * agents


def main(argv: list[str]) -> int:
    p = base_parser("flops", __doc__.splitlines()[0])
    p.add_argument("--agents", nargs="+", default=["none"], help="agent specs updated as one group")
    args = p.parse_args(argv)
    check_positive(args, "reps", "iters", "batch", "hidden", "obs_dim", "act_dim")
    from avtd_dist import products
    from avtd_dist.bench.workloads import AVTDWorkload

    set_threads(args.threads, args.matmul_precision)
    work = AVTDWorkload(args.agents, args.obs_dim, args.act_dim, args.hidden, args.batch, compile=not args.eager)
    # The products are recorded on an eager copy (the dispatcher sees each one; compiled code runs the same).
    eager = AVTDWorkload(args.agents, args.obs_dim, args.act_dim, args.hidden, args.batch)
    k = len(args.agents)
    # The reference matmuls run interleaved with the updates, under the same load.
    n = max(args.hidden)
    a, b, out = torch.randn(args.batch, n), torch.randn(n, n), torch.empty(args.batch, n)

    def mm() -> None:
        for _ in range(MM_PER_ITER):
            torch.mm(a, b, out=out)

    def onednn_mm() -> None:
        for _ in range(MM_PER_ITER):
            products.member_mm(a[None], b[None])

    recorded = {name: record_matmuls(eager.step(actor)) for name, actor in (("critic", False), ("full", True))}
    cases = {"critic": work.step(False), "full": work.step(True), "mm": mm}
    onednn = any(name == "member_mm" for calls in recorded.values() for name, _, _ in calls)
    if onednn:
        cases["onednn mm"] = onednn_mm
    cases.update({f"{name} matmuls": matmul_replay(calls) for name, calls in recorded.items()})
    times = interleaved(cases, args.reps, args.iters)
    flop = MM_PER_ITER * 2.0 * args.batch * n * n
    rates = {case: flop / times[case] for case in ("mm", "onednn mm") if case in times}
    rate = max(rates.values())
    rows = []
    for name, actor in (("critic", False), ("full", True)):
        flops = update_flops(args.obs_dim, args.act_dim, args.hidden, args.batch, actor, agents=k)
        achieved = flops / times[name]
        floor = times[f"{name} matmuls"]
        rows.append([f"{name} update ({k} agent{'s' if k > 1 else ''})", f"{flops / 1e6:.0f}",
                     f"{matmul_flops(recorded[name]) / 1e6:.0f}", f"{times[name] * 1e3:.2f}", f"{floor * 1e3:.2f}",
                     f"{floor / times[name]:.0%}", f"{achieved / 1e9:.1f}", f"{achieved / rate:.0%}"])
    print(f"FLOP utilization, batch {args.batch}, hidden {args.hidden}, dims {args.obs_dim}/{args.act_dim}, "
          f"{'eager' if args.eager else 'losses compiled'}; {machine()}")
    kind = "fp32" if args.matmul_precision == "highest" else f"fp32 at matmul precision {args.matmul_precision}"
    which = (f"the faster of torch.mm ({rates['mm'] / 1e9:.1f}) and oneDNN's member_mm "
             f"({rates['onednn mm'] / 1e9:.1f}), the two libraries the update's products run in"
             if onednn else "torch.mm")
    print(f"machine matmul rate ({args.batch}x{n} @ {n}x{n} {kind}, median, interleaved): {rate / 1e9:.1f} GFLOP/s, "
          f"{which}")
    print(table(["case", "MFLOP", "MFLOP run", "ms", "matmuls alone ms", "matmul share", "GFLOP/s",
                 "utilization"], rows))
    print("MFLOP run: the products the update dispatched (recorded; the compiled backward also forms the critics' "
          "weight gradients of the actor step where it runs compiled); matmuls alone: those products replayed on "
          "their own, the floor the update's other work adds to")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
