"""The networks' batched matrix products: `bmm(a, b)`, [M, B, n] @ [M, n, p] → [M, B, p].

With the "onednn" backend, a wide float32 product on a CPU (batch, inner and output size all at
least `WIDE`) runs as one oneDNN product per member (`member_mm`, a torch custom op with its
autograd formula, so torch.compile keeps it as one call); every other product is `torch.bmm`.
"auto" is "onednn" where `onednn_allowed()` and `onednn_preferred()`, and "torch" elsewhere;
`set_matmul` (networks.py) fixes that choice on a network when it is built, so a compiled graph's
choice is the network's own.

Why: torch's x86 builds compute float32 products in MKL, which picks its code path by the CPU's
vendor: on AMD CPUs it takes its generic path, without AVX-512 even where the cores have it. oneDNN,
part of the same torch builds, picks its kernels by the instruction set. On a 2-core AMD host with
AVX-512 (Zen 5), a [256, 256] @ [256, 256] product took 108 µs in oneDNN against 195 µs in MKL; the
fused update of the paper's five agents took 1.18-1.31x less time in scripts that timed both paths
side by side, and 1.08-1.30x in five `bench fused` runs. On a 2-core AMD host with AVX2 alone
(Zen 3) MKL was the faster: 208 against 240 µs for that product, and `bench update` and `bench fused`
ran 0.67-0.86x as fast with oneDNN's products (docs/performance.md, "Wide products in oneDNN"). So "auto"
takes oneDNN on AMD CPUs with AVX-512 only (`prefers_onednn`; the vendor as Linux reports it, so
elsewhere "auto" keeps torch.bmm). oneDNN against MKL was not measured on Intel CPUs: MKL takes its
AVX-512 path there, and "auto" keeps it; "onednn" asks for oneDNN on any x86 CPU. Narrow
products (the critics' first and last layers, the policy's heads) stay with torch.bmm, which was
faster on most of them.

oneDNN's product for one member depends on that member's operands alone, so a fused group and its
agents run separately still compute the same numbers. Neither "auto" nor "onednn" means oneDNN off
x86, in a torch without oneDNN, with `torch.backends.mkldnn` disabled (torch's own switch), or at a
float32 matmul precision other than "highest" (torch.bmm then runs the reduced-precision products
asked for); under CPU autocast every product is torch.bmm's.
"""

from __future__ import annotations

import functools
import platform
from typing import Any

import torch

WIDE = 64
"""The smallest batch, inner and output size of a product that runs in oneDNN."""


def _onednn_linear() -> Any:
    """torch's oneDNN linear op (`mkldnn::_linear_pointwise`, which inductor's CPU lowerings call), or
    None in a torch built without oneDNN."""
    if not torch.backends.mkldnn.is_available():
        return None
    try:
        return torch.ops.mkldnn._linear_pointwise.default
    except (AttributeError, RuntimeError):
        return None


_LINEAR = _onednn_linear()
_X86 = platform.machine().lower() in ("x86_64", "amd64")
BACKENDS = ("auto", "onednn", "torch")
"""`bmm`'s backends, which `SACConfig.matmul` offers (config.MATMUL_BACKENDS)."""


@torch.library.custom_op("avtd::member_mm", mutates_args=())
def member_mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """aᵢ @ bᵢ for each member i of float32 CPU tensors a [M, B, n] and b [M, n, p], one oneDNN product each."""
    if _LINEAR is None:
        return torch.bmm(a, b)
    if a.stride(-1) != 1:
        a = a.contiguous()  # oneDNN took 1.5x as long on a column-major input as a copy and a product did.
    # oneDNN's linear computes x @ wᵀ for w [p, n]: bᵢᵀ, a view, is that w.
    return torch.stack([_LINEAR(a[i], b[i].t(), None, "none", [], "") for i in range(a.shape[0])])


@member_mm.register_fake
def _(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a.new_empty(a.shape[0], a.shape[1], b.shape[2])


def _setup_context(ctx: Any, inputs: tuple[torch.Tensor, torch.Tensor], output: torch.Tensor) -> None:
    ctx.save_for_backward(*inputs)


def _backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """d/da = grad @ bᵀ and d/db = aᵀ @ grad (products of the same sizes, so oneDNN's too), each only
    where it is asked for."""
    a, b = ctx.saved_tensors
    need_a, need_b = ctx.needs_input_grad
    return (member_mm(grad, b.transpose(1, 2)) if need_a else None,
            member_mm(a.transpose(1, 2), grad) if need_b else None)


member_mm.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.assume_constant_result
def onednn_allowed() -> bool:
    """Whether oneDNN may run the wide products here: an x86 torch with oneDNN, enabled, at float32
    matmul precision "highest" (torch.compile reads it once per trace and keeps the answer in its graph)."""
    return (_X86 and _LINEAR is not None and bool(torch.backends.mkldnn.enabled)
            and torch.get_float32_matmul_precision() == "highest")


def prefers_onednn(vendor: str, capability: str) -> bool:
    """Whether "auto" takes oneDNN on an x86 CPU with this vendor id ("AuthenticAMD", "GenuineIntel",
    or "" where unknown) and torch CPU capability (`torch.backends.cpu.get_cpu_capability()`): on AMD
    CPUs with AVX-512, where MKL's generic path leaves AVX-512 unused (the module's docstring)."""
    return vendor == "AuthenticAMD" and capability == "AVX512"


@functools.cache
def cpu_vendor() -> str:
    """The CPU's vendor id as Linux reports it (/proc/cpuinfo's vendor_id), or "" where it is unknown."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return ""


@torch.compiler.assume_constant_result
def onednn_preferred() -> bool:
    """Whether "auto" means oneDNN on this CPU where oneDNN is allowed (`prefers_onednn`)."""
    return _X86 and prefers_onednn(cpu_vendor(), torch.backends.cpu.get_cpu_capability())


def check_backend(backend: str) -> str:
    """`backend` if it names one (`BACKENDS`); a ValueError naming the choices otherwise."""
    if backend not in BACKENDS:
        raise ValueError(f"matmul backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    return backend


def resolve(backend: str) -> str:
    """"onednn" or "torch": what `backend` means under torch's settings now."""
    if check_backend(backend) == "torch" or not onednn_allowed():
        return "torch"
    return "onednn" if backend == "onednn" or onednn_preferred() else "torch"


def uses_onednn(a: torch.Tensor, b: torch.Tensor, backend: str = "auto") -> bool:
    """Whether `bmm(a, b, backend)` runs in oneDNN (`member_mm`) rather than torch.bmm: a wide float32
    CPU product of matching shapes, outside autocast, with a backend that means oneDNN."""
    return (a.device.type == "cpu" and b.device.type == "cpu" and a.dtype == torch.float32
            and b.dtype == torch.float32 and a.dim() == 3 and b.dim() == 3
            and a.shape[0] == b.shape[0] > 0 and a.shape[2] == b.shape[1]
            and min(a.shape[1], a.shape[2], b.shape[2]) >= WIDE and not torch.is_autocast_enabled("cpu")
            and resolve(backend) == "onednn")


def bmm(a: torch.Tensor, b: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """[M, B, n] @ [M, n, p] → [M, B, p]: `member_mm` where `uses_onednn(a, b, backend)`, else
    torch.bmm (whose errors name shapes that do not match)."""
    return member_mm(a, b) if uses_onednn(a, b, backend) else torch.bmm(a, b)
