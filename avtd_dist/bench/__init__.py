"""`avtd-dist bench CASE`: benchmarks that print ratios measured side by side in one run."""

from __future__ import annotations

import importlib

from avtd_dist.config import ConfigError

# Each case's module has `main(argv) -> int`; imported only when chosen (torch, SB3 and Ray are heavy).
CASES: dict[str, tuple[str, str]] = {
    "update": ("avtd_dist.bench.update", "one SAC update vs Stable-Baselines3 (critic-only and full)"),
    "fused": ("avtd_dist.bench.fused", "K paper agents fused vs K separate vs SB3 per agent-update"),
    "flops": ("avtd_dist.bench.flops", "analytic matmul FLOPs / time / the machine's matmul rate"),
    "precision": ("avtd_dist.bench.precision", "the fused update at float32 vs bfloat16 matmuls: speed and drift"),
    "e2e": ("avtd_dist.bench.e2e", "env steps/s of AVTD (K = 5, UTD 20) vs five SB3 SAC runs at UTD 20"),
    "parity": ("avtd_dist.bench.parity", "eval returns of this SAC vs SB3's SAC on Hopper-v5 (3 seeds)"),
    "gpu": ("avtd_dist.bench.gpu", "ms per fused K = 5 update on CUDA and a paper-gym run's projected time"),
    "scale": ("avtd_dist.bench.scale", "the Ray service's throughput as learners are added"),
    "act": ("avtd_dist.bench.rpc_load", "the gRPC Act endpoint under load"),
}


def usage() -> str:
    width = max(map(len, CASES))
    lines = [f"  {name:<{width}}  {doc}" for name, (_, doc) in CASES.items()]
    return "usage: avtd-dist bench CASE [options]   (avtd-dist bench CASE --help for its options)\n\ncases:\n" + \
        "\n".join(lines)


def main(argv: list[str]) -> int:
    """Runs one benchmark case; a missing or unknown case is a usage error (exit code 2)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    case, rest = argv[0], list(argv[1:])
    if case not in CASES:
        raise ConfigError("bench", f"unknown case {case!r}; allowed: {', '.join(CASES)}")
    module_name = CASES[case][0]
    from avtd_dist.allocator import keep_freed_memory

    keep_freed_memory()  # As a learner process has it; the same for both sides of every comparison.
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name:
            raise
        print(f"avtd-dist bench {case}: not available in this build ({module_name} is not installed yet)")
        return 2
    return int(module.main(rest))
