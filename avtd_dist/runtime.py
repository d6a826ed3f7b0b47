"""Per-process settings: torch's intra-op thread count and float32 matmul precision, and MuJoCo's renderer.

Every process that runs the networks (the serial runner, each learner actor, the env worker, the
evaluator, the gRPC server's runner) applies the same settings, so an action chosen in the env
worker is computed as the serial runner computes it.
"""

from __future__ import annotations

import typing

MatmulPrecision = typing.Literal["highest", "high", "medium"]
MATMUL_PRECISIONS: tuple[MatmulPrecision, ...] = typing.get_args(MatmulPrecision)


def headless_rendering() -> None:
    """MuJoCo renders through EGL unless MUJOCO_GL says otherwise: headless machines have no display
    for GLFW (physics needs no renderer; evaluation videos do). The process's setting: runners call it."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (the classic-control tasks' renderer) likewise.
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


def configure_torch(threads: int, matmul_precision: str = "highest") -> None:
    """Sets torch's intra-op threads and `torch.set_float32_matmul_precision`.

    highest: float32 products (the default; the parity tests and the SB3 comparison hold this).
    high: TF32 products on CUDA GPUs that have them; float32 elsewhere.
    medium: on a CPU whose oneDNN build has bf16 kernels (measured on AMX), bfloat16 inputs with
    float32 accumulation: the inputs keep 8 of their 24 mantissa bits. On CUDA the same as high.
    The setting is the process's: it stays after the call (a runner sets it and leaves it).
    """
    import torch

    if matmul_precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision must be one of {', '.join(MATMUL_PRECISIONS)}; got {matmul_precision!r}")
    torch.set_num_threads(threads)
    torch.set_float32_matmul_precision(matmul_precision)


def torch_settings() -> dict[str, object]:
    """This process's settings, as `configure_torch` left them (actors report them for checks)."""
    import torch

    return {"threads": torch.get_num_threads(), "matmul_precision": torch.get_float32_matmul_precision()}
