"""Shared benchmark helpers: side-by-side timing with medians, Stable-Baselines3 set-up, tables."""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from avtd_dist.runtime import MATMUL_PRECISIONS

if TYPE_CHECKING:
    from avtd_dist.agent import SACGroup

HOPPER_OBS, HOPPER_ACT = 11, 3  # Hopper-v5's dimensions: the default of every update benchmark.


def base_parser(prog: str, description: str, precision_option: bool = True) -> argparse.ArgumentParser:
    """The options every timing case shares (`--matmul-precision` unless the case sets precisions itself)."""
    p = argparse.ArgumentParser(prog=f"avtd-dist bench {prog}", description=description)
    p.add_argument("--reps", type=int, default=7, help="repetitions; the median is reported")
    p.add_argument("--iters", type=int, default=30, help="updates per repetition")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--obs-dim", type=int, default=HOPPER_OBS)
    p.add_argument("--act-dim", type=int, default=HOPPER_ACT)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--eager", action="store_true", help="time the eager update only (no torch.compile)")
    if precision_option:
        add_precision_option(p)
    return p


def add_precision_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--matmul-precision", choices=MATMUL_PRECISIONS, default="highest",
                   help="torch.set_float32_matmul_precision for both sides (default: highest, float32)")


MATMUL_NAMES = {"onednn": "oneDNN", "torch": "torch.bmm"}
"""How the benches name a products backend (avtd_dist.products) in their rows."""


def other_matmul(group: SACGroup, batch: int) -> str | None:
    """The products backend the benches time beside `group`'s own (SACConfig.matmul): "torch" where
    some of its wide products (a layer's input and output sizes and the batch at least
    `products.WIDE`) run in oneDNN, "onednn" where oneDNN could run them here but "auto" kept
    torch.bmm, None where no product is wide or oneDNN cannot run."""
    from avtd_dist import products
    from avtd_dist.networks import EnsembleLinear

    wide = [m for net in (group.actor, group.critic) for m in net.modules()
            if isinstance(m, EnsembleLinear) and min(m.weight.shape[1:]) >= products.WIDE]
    if batch < products.WIDE or not wide:
        return None
    if any(m.matmul == "onednn" for m in wide):
        return "torch"
    on_cpu = all(m.weight.device.type == "cpu" for m in wide)
    return "onednn" if on_cpu and products.resolve("onednn") == "onednn" else None


def onednn_ratio(times: dict[str, float], own: str, other: str, other_backend: str) -> float:
    """torch.bmm's time over oneDNN's, from the cases `own` (the group's default) and `other` (the
    same group with `other_backend`'s products)."""
    onednn, bmm = (own, other) if other_backend == "torch" else (other, own)
    return times[bmm] / times[onednn]


def check_positive(args: argparse.Namespace, *names: str) -> None:
    from avtd_dist.config import ConfigError

    for name in names:
        value = getattr(args, name)
        values = value if isinstance(value, list) else [value]
        if any(v is None or v < 1 for v in values):
            raise ConfigError(f"--{name.replace('_', '-')}", f"must be ≥ 1; got {value}")


def set_threads(threads: int | None, matmul_precision: str = "highest") -> int:
    """Sets torch's intra-op threads (default: every core of the machine) and float32 matmul
    precision for the whole process, so both sides of a comparison run under them; returns the count."""
    import os

    from avtd_dist.runtime import configure_torch

    n = threads or len(os.sched_getaffinity(0))
    configure_torch(n, matmul_precision)
    return n


def interleaved(cases: Mapping[str, Callable[[], object]], reps: int, iters: int, warmup: int = 3,
                ) -> dict[str, float]:
    """Median seconds per call of each case, alternating the cases within every repetition.

    Alternating (A, B, A, B, …) rather than A×reps then B×reps exposes both cases to the same
    load on a shared machine, so their ratio stays meaningful when absolute times drift.
    """
    for fn in cases.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(reps):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            for _ in range(iters):
                fn()
            times[name].append((time.perf_counter() - t0) / iters)
    return {name: statistics.median(ts) for name, ts in times.items()}


def sb3_sac(env, seed: int, hidden: Sequence[int], batch: int, learning_starts: int = 100,  # noqa: ANN001
            gradient_steps: int = 1, buffer_size: int = 1_000_000, verbose: int = 0):  # noqa: ANN201
    """Stable-Baselines3's SAC with this project's hyperparameters (config.SACConfig).

    lr 3e-4, γ 0.99, τ 0.005, auto temperature from 1.0 with target entropy −|A|/2, twin critics
    of the same hidden sizes, one gradient step per env step (or `gradient_steps`).
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import HumanOutputFormat, Logger

    act_dim = int(np.prod(env.action_space.shape))
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=buffer_size, learning_starts=learning_starts,
                batch_size=batch, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=gradient_steps,
                ent_coef="auto_1.0", target_entropy=-act_dim / 2, policy_kwargs={"net_arch": list(hidden)},
                seed=seed, device="cpu", verbose=verbose)
    # SB3's default logger makes a directory under the system's temp dir for every model (SB3-<time>),
    # even with no output; a logger of our own, set before learn, writes nothing (or stdout when verbose).
    model.set_logger(Logger(None, [HumanOutputFormat(sys.stdout)] if verbose else []))
    return model


def fill_sb3_buffer(model, n: int, rng: np.random.Generator) -> None:  # noqa: ANN001
    """Puts n random transitions into an SB3 model's replay buffer (so `train` can sample)."""
    buf = model.replay_buffer
    obs_dim = buf.obs_shape[0]
    act_dim = buf.action_dim
    for _ in range(n):
        o = rng.standard_normal((1, obs_dim)).astype(np.float32)
        buf.add(o, rng.standard_normal((1, obs_dim)).astype(np.float32),
                rng.uniform(-1, 1, (1, act_dim)).astype(np.float32), rng.standard_normal(1).astype(np.float32),
                np.zeros(1, bool), [{}])


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample standard deviation / √n)."""
    v = np.asarray(values, np.float64)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v)))


def table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table (pastes straight into the README)."""
    def cell(x: object) -> str:
        return f"{x:.3g}" if isinstance(x, float) else str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def machine() -> str:
    """One line naming the CPU, core count and torch build (the table's context)."""
    import os
    import platform

    cpu = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    precision = torch.get_float32_matmul_precision()
    return (f"{cpu}, {len(os.sched_getaffinity(0))} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
            + ("" if precision == "highest" else f", matmul precision {precision}"))


def compile_report(group: SACGroup) -> str:
    """One line: how long each compiled loss's first call took (tracing and the forward graph's code;
    the backward graph compiles at the first backward pass, inside the caller's first update)."""
    seconds = group.compile_seconds()
    parts = [f"{name} {t:.1f} s" for name, t in seconds.items() if t is not None]
    if not parts:
        return "compile: none (eager)"
    fell_back = "" if group.runs_compiled() else "; fell back to eager (see the log)"
    total = sum(t for t in seconds.values() if t)
    return f"first-update compile time: {', '.join(parts)} (total {total:.1f} s, forward graphs){fell_back}"
