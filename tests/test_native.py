"""The C row kernel for LayerNorm layers computes what torch's operations compute, and falls back to them."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import native
from avtd_dist.agent import SACGroup
from avtd_dist.config import SACConfig
from avtd_dist.networks import SPARSE_RATE, EnsembleCritic, drop_positions, fill_sparse_mask
from avtd_dist.specs import PAPER_AGENTS, parse_agent_spec
from avtd_dist.types import Batch

pytestmark = pytest.mark.skipif(os.environ.get("AVTD_NATIVE") == "0", reason="AVTD_NATIVE=0 turns the kernel off")
OBS, ACT = 11, 3


@pytest.fixture(autouse=True)
def _restore_threads() -> Iterator[None]:
    """The tests below set torch's thread count; later tests get the count they had."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_the_kernel_builds_on_this_machine() -> None:
    assert native.unavailable_reason() is None, native.unavailable_reason()


def _counting(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts the kernel's calls (the real functions still run)."""
    calls = {"ln_relu_forward": 0, "ln_relu_backward": 0, "bias_mask_relu": 0}
    for name in calls:
        real: Callable[..., object] = getattr(native, name)

        def counted(*args: object, _real: Callable[..., object] = real, _name: str = name) -> object:
            calls[_name] += 1
            return _real(*args)

        monkeypatch.setattr(native, name, counted)
    # ReLU backward passes, alone or with the critic head's outer product.
    calls.update({"relu_backward": 0, "outer relu backward": 0})
    real_relu = native._relu_backward

    def relu(grad: torch.Tensor, out: torch.Tensor, mask: torch.Tensor | None, sums: torch.Tensor | None,
             gq: torch.Tensor | None, wq: torch.Tensor | None) -> None:
        calls["relu_backward" if gq is None else "outer relu backward"] += 1
        real_relu(grad, out, mask, sums, gq, wq)

    monkeypatch.setattr(native, "_relu_backward", relu)
    # Runs whose row work the C products took in their store, by kind.
    calls.update({"fused relu": 0, "fused relu backward": 0})
    real_gemm = native._gemm

    def gemm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None, runs: tuple = ()) -> torch.Tensor:
        for run in runs:
            calls["fused relu" if run[2] == native.GEMM_RELU else "fused relu backward"] += 1
        return real_gemm(a, b, out, runs)

    monkeypatch.setattr(native, "_gemm", gemm)
    return calls


def _critic_pass(c: EnsembleCritic, obs: torch.Tensor, act: torch.Tensor, seed: int) -> list[torch.Tensor]:
    gens = [torch.Generator().manual_seed(seed + i) for i in range(len(c.specs) // c.members_per_spec)]
    a = act.clone().requires_grad_(True)
    q = c(obs, a, gens)
    w = torch.randn(q.shape, generator=torch.Generator().manual_seed(seed))
    grads = torch.autograd.grad((q * w).sum(), [a, *c.parameters()])
    return [q.detach(), *grads]


def _products(on: bool) -> contextlib.AbstractContextManager[None]:
    """The C product kernel forced on or off (skips where it was not built)."""
    if on and not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    return native.gemm_override(on)


@pytest.mark.parametrize("products", [True, False], ids=["c products", "torch products"])
@pytest.mark.parametrize("threads", [1, 2])
def test_paper_critics_at_full_width_match_torch_operations(threads: int, products: bool,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The paper's five agents (LN alone, LN with dropout, none), 256 wide, a 256 batch: Q, d/da and
    every parameter's gradient agree with the torch path to 1e-5, and the kernel ran for every LN layer."""
    torch.set_num_threads(threads)
    c = EnsembleCritic([parse_agent_spec(n) for n in PAPER_AGENTS], OBS, ACT, (256, 256), 2)
    g = torch.Generator().manual_seed(0)
    for m in range(c.members):
        c.init_member(m, g)
    with torch.no_grad():
        for p in c.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    obs = torch.randn(c.members, 256, OBS, generator=g)
    act = torch.rand(c.members, 256, ACT, generator=g) * 2 - 1
    calls = _counting(monkeypatch)
    with _products(products), native.recording() as products_run:
        fast = _critic_pass(c, obs, act, 5)
    assert bool(products_run) == products  # The C products ran exactly when forced on.
    # Two LN runs (ln+wd, ln; then droq0.03, droq0.01) times two hidden layers, each way; the run
    # without LN (none) in its two layers' products with the C products, else in its own passes,
    # and its last layer's backward in the pass of the critic head's outer product either way.
    want = {"ln_relu_forward": 4, "ln_relu_backward": 4, "bias_mask_relu": 0 if products else 2,
            "relu_backward": 0 if products else 1, "outer relu backward": 1, "fused relu": 2 if products else 0,
            "fused relu backward": 1 if products else 0}
    assert calls == want
    with native.disabled():
        slow = _critic_pass(c, obs, act, 5)
    assert calls == want
    names = ["q", "act"] + [n for n, _ in c.named_parameters()]
    for name, a, b in zip(names, fast, slow, strict=True):
        scale = b.abs().max().item()
        assert scale > 0, name
        assert (a - b).abs().max().item() <= 1e-5 * max(1.0, scale), f"{name}: {(a - b).abs().max()} (scale {scale})"


@pytest.mark.parametrize("products", [True, False], ids=["c products", "torch products"])
def test_a_fused_paper_group_trains_to_the_same_parameters_either_way(products: bool) -> None:
    """Ten updates (full and critic-only) of the five paper agents, kernels on and off: same parameters."""
    torch.set_num_threads(2)
    config = SACConfig(hidden_dims=(64, 64), batch_size=32)
    g = torch.Generator().manual_seed(3)
    data = [Batch(torch.randn(5, 32, OBS, generator=g), torch.rand(5, 32, ACT, generator=g) * 2 - 1,
                  torch.randn(5, 32, generator=g), torch.randn(5, 32, OBS, generator=g),
                  (torch.rand(5, 32, generator=g) < 0.1).float()) for _ in range(10)]

    def trained() -> dict[str, torch.Tensor]:
        group = SACGroup([parse_agent_spec(n) for n in PAPER_AGENTS], OBS, ACT, config, [1, 2, 3, 4, 5])
        for t, b in enumerate(data):
            group.update(b, t % 2 == 0)
        out = {"log_alpha": group.log_alpha.detach().clone()}
        for prefix, net in (("actor", group.actor), ("critic", group.critic), ("target", group.target_critic)):
            for name, t in [*net.named_parameters(), *net.named_buffers()]:
                if t.is_floating_point():
                    out[f"{prefix}.{name}"] = t.detach().clone()
        return out

    with _products(products), native.recording() as products_run:
        fast = trained()
    assert bool(products_run) == products
    with native.disabled():
        slow = trained()
    assert fast.keys() == slow.keys()
    for name in fast:
        diff = (fast[name] - slow[name]).abs().max()
        assert torch.allclose(fast[name], slow[name], atol=1e-5, rtol=1e-5), f"{name}: {diff}"


def test_without_a_compiler_the_torch_path_runs_and_says_why(tmp_path: Path) -> None:
    script = (
        "import torch\n"
        "from avtd_dist import native\n"
        "from avtd_dist.networks import EnsembleCritic\n"
        "from avtd_dist.specs import parse_agent_spec\n"
        "c = EnsembleCritic([parse_agent_spec('droq0.1')], 3, 2, (8, 8), 2)\n"
        "g = torch.Generator().manual_seed(1)\n"
        "for m in range(c.members):\n"
        "    c.init_member(m, g)\n"
        "obs, act = torch.randn(2, 4, 3), torch.rand(2, 4, 2).requires_grad_(True)\n"
        "gens = [torch.Generator().manual_seed(0)]\n"
        "q = c(obs, act, gens)\n"
        "q.sum().backward()\n"
        "ref = c.reference_forward(obs, act, [torch.Generator().manual_seed(0)])\n"
        "assert torch.allclose(q, ref, atol=1e-6), (q, ref)\n"
        "print('REASON', native.unavailable_reason())\n"
        "try:\n"
        "    native.fma_peak(10, 1)\n"
        "except RuntimeError as e:\n"
        "    print('FMA', e)\n"
    )
    env = {**os.environ, "CC": "no-such-cc", "AVTD_NATIVE_CACHE": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "REASON no C compiler ('no-such-cc' is not on PATH)" in done.stdout
    assert "the C row kernel is unavailable" in done.stderr
    assert "FMA the C kernel is unavailable (no C compiler" in done.stdout
    assert not list(tmp_path.iterdir())


def test_a_fresh_cache_builds_the_kernel_once(tmp_path: Path) -> None:
    script = "from avtd_dist import native\nprint('REASON', native.unavailable_reason())\n"
    env = {**os.environ, "AVTD_NATIVE_CACHE": str(tmp_path)}
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and "REASON None" in done.stdout, done.stderr
    built = list(tmp_path.iterdir())
    assert len(built) == 1 and built[0].suffix == ".so", built


def test_the_fma_loop_computes_its_chains_and_runs_at_a_rate_that_bounds_a_matmul() -> None:
    """fma_peak really runs its rounds (the chains' sum is the recurrence's closed form, which a loop
    that skipped rounds would miss by percents), counts 2 FLOPs per lane of each chain per round
    per thread, and its rate is a peak: a one-thread matrix product does not beat it (best of three
    timings each, noise aside)."""
    width = native.library().fma_width()  # type: ignore[union-attr]
    assert width in (4, 8, 16)
    rounds = 100_000
    flops, total = native.fma_peak(rounds, 2)
    threads_run = flops / (2 * native.FMA_CHAINS * width * rounds)  # 2, unless OpenMP is limited to 1.
    assert threads_run in (1, 2), flops
    b, c = float(np.float32(native.FMA_B)), float(np.float32(native.FMA_C))
    limit = c / (1 - b)
    per_lane = sum(b**rounds * (i - limit) + limit for i in range(native.FMA_CHAINS))
    assert abs(total - threads_run * width * per_lane) <= 1e-2 * threads_run * width * per_lane, (total, per_lane)
    assert abs(threads_run * width * native.FMA_CHAINS * (native.FMA_CHAINS - 1) / 2 - total) > 0.05 * total

    def best_rate(fn: Callable[[], float]) -> float:
        rates = []
        for _ in range(3):
            t = time.perf_counter()
            work = fn()
            rates.append(work / (time.perf_counter() - t))
        return max(rates)

    peak = best_rate(lambda: native.fma_peak(2_000_000, 1)[0])
    a, b_, out = torch.randn(256, 256), torch.randn(256, 256), torch.empty(256, 256)
    torch.set_num_threads(1)  # The fixture restores it.
    torch.mm(a, b_, out=out)

    def mm() -> float:
        for _ in range(10):
            torch.mm(a, b_, out=out)
        return 10 * 2 * 256**3

    assert 0 < best_rate(mm) < 1.5 * peak, peak


def test_shapes_that_do_not_fit_are_named() -> None:
    h = torch.randn(2, 4, 8)
    with pytest.raises(ValueError, match=r"scale/shift \[\(3, 1, 8\)"):
        native.ln_relu_forward(h, None, None, torch.ones(3, 1, 8), torch.zeros(2, 1, 8), 1e-5)
    n, rstd = native.ln_relu_forward(h, None, None, torch.ones(2, 1, 8), torch.zeros(2, 1, 8), 1e-5)
    with pytest.raises(ValueError, match=r"out \(2, 4, 7\)"):
        native.ln_relu_backward(torch.randn(2, 4, 8), torch.randn(2, 4, 7), n, rstd, torch.ones(2, 1, 8), None, None)
    with pytest.raises(ValueError, match=r"mask \(2, 4, 7\)"):
        native.ln_relu_backward(torch.randn(2, 4, 8), h, n, rstd, torch.ones(2, 1, 8), torch.ones(2, 4, 7), None)
    with pytest.raises(ValueError, match="sums"):
        native.ln_relu_backward(torch.randn(2, 4, 8), h, n, rstd, torch.ones(2, 1, 8), None,
                                (torch.empty(2, 1, 8), torch.empty(2, 1, 8), torch.empty(1, 1, 8)))
    with pytest.raises(ValueError, match=r"relu_backward: grad \(2, 4, 8\), out \(2, 4, 7\)"):
        native.relu_backward(torch.randn(2, 4, 8), torch.randn(2, 4, 7), None, None)
    with pytest.raises(ValueError, match=r"grad_bias \(1, 1, 8\)"):
        native.relu_backward(torch.randn(2, 4, 8), h, None, torch.empty(1, 1, 8))


def test_the_relu_backward_kernel_matches_torch_with_and_without_a_mask() -> None:
    g = torch.Generator().manual_seed(3)
    out = torch.randn(3, 37, 40, generator=g).relu_()
    mask = (torch.rand(3, 37, 40, generator=g) > 0.2).float() / 0.8
    for m in (None, mask):
        grad = torch.randn(3, 37, 40, generator=g)
        ref = torch.where(out > 0, grad, 0.0) * (1.0 if m is None else m)
        bias = torch.empty(3, 1, 40)
        got = native.relu_backward(grad.clone(), out, m, bias)
        torch.testing.assert_close(got, ref, atol=0, rtol=0)  # Elementwise: the same bits.
        torch.testing.assert_close(bias, ref.sum(1, keepdim=True), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(native.relu_backward(grad.clone(), out, m, None), ref, atol=0, rtol=0)


# Widths: within one 32-wide block (8, 13), one block, a block and 8, a block, 24 and 7 (63), eight blocks.
@pytest.mark.parametrize("width", [8, 13, 32, 40, 63, 256])
@pytest.mark.parametrize(("with_bias", "with_mask"), [(False, False), (True, False), (False, True), (True, True)])
def test_the_layer_norm_kernel_matches_float64_and_a_row_is_the_same_anywhere(width: int, with_bias: bool,
                                                                               with_mask: bool) -> None:
    g = torch.Generator().manual_seed(width)
    h = torch.randn(5, 19, width, generator=g) * 3 + 1
    bias = torch.randn(5, 1, width, generator=g) if with_bias else None
    mask = (torch.rand(5, 19, width, generator=g) > 0.1).float() / 0.9 if with_mask else None
    scale, shift = torch.rand(5, 1, width, generator=g) + 0.5, torch.randn(5, 1, width, generator=g) * 0.1
    x = h.double()
    if bias is not None:
        x = x + bias.double()
    if mask is not None:
        x = x * mask.double()
    mean = x.mean(-1, keepdim=True)
    rstd_ref = 1 / (x.var(-1, unbiased=False, keepdim=True) + 1e-5).sqrt()
    n_ref = (x - mean) * rstd_ref
    out = h.clone()
    n, rstd = native.ln_relu_forward(out, bias, mask, scale, shift, 1e-5)
    torch.testing.assert_close(n.double(), n_ref, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(rstd.double(), rstd_ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out.double(), (n_ref * scale.double() + shift.double()).relu(), atol=2e-5, rtol=1e-5)
    # Member 3 alone gives the bits it gets among five: its rows' sums do not depend on where they are.
    alone = h[3:4].clone()
    n3, rstd3 = native.ln_relu_forward(alone, None if bias is None else bias[3:4].clone(),
                                       None if mask is None else mask[3:4].clone(), scale[3:4].clone(),
                                       shift[3:4].clone(), 1e-5)
    assert torch.equal(alone, out[3:4]) and torch.equal(n3, n[3:4]) and torch.equal(rstd3, rstd[3:4])


@pytest.mark.parametrize(("n", "rate", "chunk"), [(5000, 0.03, None), (5000, 0.03, 1), (5000, 0.03, 7),
                                                  (2 * 256 * 256, 0.01, None), (10, 1e-3, None),
                                                  (4096, SPARSE_RATE, 64)])
def test_the_c_sparse_mask_is_the_fill_and_index_fill_of_the_dropped_positions(n: int, rate: float,
                                                                               chunk: int | None) -> None:
    # The C pass writes the mask from the gaps; torch's path fills, then zeroes drop_positions.
    # Both take the same draws: the generators end in the same state.
    got0 = torch.empty(n)
    assert native.usable(got0)  # The C path runs (the kernel built: test_the_kernel_builds_on_this_machine).
    for seed in range(4):
        ours, ref = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
        got, want = torch.full((n,), -7.0), torch.full((n,), -7.0)  # -7: a unit left unwritten shows.
        fill_sparse_mask(got, rate, ours, chunk)
        with native.disabled():
            fill_sparse_mask(want, rate, ref, chunk)
        assert torch.equal(got, want) and not torch.signbit(got).any()
        assert set(got.unique().tolist()) <= {0.0, float(torch.tensor(1 / (1 - rate)))}
        assert torch.equal(torch.rand(4, generator=ours), torch.rand(4, generator=ref))
    # float64 masks take torch's path, with the same units.
    wide = torch.empty(n, dtype=torch.float64)
    fill_sparse_mask(wide, rate, torch.Generator().manual_seed(0), chunk)
    narrow = torch.empty(n)
    fill_sparse_mask(narrow, rate, torch.Generator().manual_seed(0), chunk)
    assert torch.equal(wide.float(), narrow)
    assert torch.equal(narrow == 0, torch.zeros(n, dtype=torch.bool).index_fill_(
        0, drop_positions(n, rate, torch.Generator().manual_seed(0), chunk), True))


def test_the_c_sparse_mask_keeps_its_contract_and_names_what_it_cannot_take() -> None:
    zeros = torch.zeros(4, dtype=torch.float64)
    with pytest.raises(ValueError, match="sparse_mask: mask torch.float64"):
        native.sparse_mask(torch.empty(8, dtype=torch.float64), zeros, 0.1, 0)
    with pytest.raises(ValueError, match="gaps torch.float32"):
        native.sparse_mask(torch.empty(8), zeros.float(), 0.1, 0)
    with pytest.raises(ValueError, match="start 9"):
        native.sparse_mask(torch.empty(8), zeros, 0.1, 9)
    with pytest.raises(ValueError, match="rate 1.0"):
        native.sparse_mask(torch.empty(8), zeros, 1.0, 0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="negative or NaN"):
            native.sparse_mask(torch.empty(8), torch.tensor([1.0, bad], dtype=torch.float64), 0.1, 0)
    with pytest.raises(ValueError, match="chunk must be at least 1"):
        fill_sparse_mask(torch.empty(8), 0.1, torch.Generator(), chunk=0)
    # Gaps of 0 drop consecutive units: four of them end a mask of 3.
    mask = torch.empty(3)
    assert native.sparse_mask(mask, zeros, 0.5, 0) == -1 and torch.equal(mask, torch.zeros(3))
    # Three end exactly at its last unit: the next start is 3, and a later chunk ends the mask
    # without writing.
    mask = torch.empty(3)
    assert native.sparse_mask(mask, zeros[:3], 0.5, 0) == 3
    assert native.sparse_mask(mask, torch.tensor([0.0, 5.0], dtype=torch.float64), 0.5, 3) == -1
    assert torch.equal(mask, torch.zeros(3))
    mask = torch.empty(6)
    assert native.sparse_mask(mask, torch.tensor([1.0, 0.0], dtype=torch.float64), 0.5, 0) == 3
    assert mask[:3].tolist() == [2.0, 0.0, 0.0] and mask[3:].tolist() == [2.0] * 3
    # A gap past any long ends the mask, without overflow.
    mask = torch.empty(6)
    assert native.sparse_mask(mask, torch.tensor([1e300], dtype=torch.float64), 0.5, 0) == -1
    assert mask.tolist() == [2.0] * 6


def test_float64_and_strided_tensors_are_not_the_kernels() -> None:
    assert native.usable(torch.zeros(2, 3))
    assert not native.usable(torch.zeros(2, 3, dtype=torch.float64))
    assert not native.usable(torch.zeros(3, 2).t())
    with native.disabled():
        assert not native.usable(torch.zeros(2, 3))


# ----------------------------------------------------------------- the product kernel
def _operand(shape: tuple[int, int, int], transposed: bool, g: torch.Generator) -> torch.Tensor:
    """A [n, r, c] tensor, or a transposed view of a [n, c, r] one (strides as the backward pass has them)."""
    n, r, c = shape
    if transposed:
        return torch.randn(n, c, r, generator=g).transpose(1, 2)
    return torch.randn(n, r, c, generator=g)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dims", [(1, 1, 1, 16), (3, 7, 5, 16), (2, 256, 256, 256), (2, 14, 256, 256),
                                  (10, 256, 14, 256), (2, 13, 600, 32), (1, 6, 256, 48)])
@pytest.mark.parametrize("layout", ["nn", "nt", "tn", "tt"])
def test_the_product_kernel_matches_a_float64_product(dims: tuple[int, int, int, int], layout: str,
                                                      threads: int) -> None:
    """a @ b for plain and transposed operands (the forward's x·W, the backward's dz·Wᵀ and xᵀ·dz), row
    counts that are no multiple of the 6-row tile, K past one 256 block, batch 1 to 10."""
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    torch.set_num_threads(threads)
    nb, m, k, n = dims
    g = torch.Generator().manual_seed(sum(dims))
    a = _operand((nb, m, k), layout[0] == "t", g)
    b = _operand((nb, k, n), layout[1] == "t", g)
    ref = torch.bmm(a.double(), b.double())
    out = native.bmm(a, b)
    assert out.shape == (nb, m, n) and out.is_contiguous()
    assert (out.double() - ref).abs().max().item() <= 2e-6 * k**0.5 * max(1.0, ref.abs().max().item())
    into = torch.full((nb, m, n), float("nan"))
    assert native.bmm(a, b, into) is into and torch.equal(into, out)


def test_a_members_product_depends_neither_on_the_batch_nor_on_the_threads() -> None:
    """Each tile is summed in one order by one thread: member 3 of a batch of 5, alone, and on 1 or 2
    threads give the same bits (so grouping agents never changes an agent's numbers)."""
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    g = torch.Generator().manual_seed(11)
    a = torch.randn(5, 256, 300, generator=g)
    b = torch.randn(5, 64, 300, generator=g).transpose(1, 2)  # [5, 300, 64] as a transposed view.
    outs = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        outs += [native.bmm(a, b)[3], native.bmm(a[3:4], b[3:4])[0]]
    assert all(torch.equal(outs[0], o) for o in outs[1:])


def test_the_product_kernel_names_what_does_not_fit() -> None:
    a, b = torch.randn(2, 4, 8), torch.randn(2, 8, 16)
    with pytest.raises(ValueError, match=r"a \(2, 4, 8\) @ b \(2, 8, 12\)"):
        native.bmm(a, torch.randn(2, 8, 12))
    with pytest.raises(ValueError, match=r"a \(2, 4, 8\) @ b \(3, 8, 16\)"):
        native.bmm(a, torch.randn(3, 8, 16))
    with pytest.raises(ValueError, match=r"a \(2, 4, 8\) @ b \(2, 7, 16\)"):
        native.bmm(a, torch.randn(2, 7, 16))
    with pytest.raises(ValueError, match=r"out \(2, 4, 32\)"):
        native.bmm(a, b, torch.empty(2, 4, 32))
    with pytest.raises(ValueError, match=r"out \(2, 4, 16\) \(contiguous: False\)"):
        native.bmm(a, b, torch.empty(2, 16, 4).transpose(1, 2))
    assert torch.equal(native.bmm(torch.randn(2, 4, 0), torch.randn(2, 0, 16)), torch.zeros(2, 4, 16))


def test_what_the_product_kernel_takes_and_who_turns_it_on() -> None:
    a, b = torch.randn(2, 4, 8), torch.randn(2, 8, 16)
    with native.gemm_override(True):
        on = bool(native.library().gemm_available())  # type: ignore[union-attr]
        assert native.gemm_usable(a, b) == on and native.gemm_usable(a, b.transpose(1, 2).contiguous().mT) == on
        assert not native.gemm_usable(a, torch.randn(2, 8, 12))  # N not a multiple of 16: torch's bmm.
        assert not native.gemm_usable(a.double(), b.double())
        assert not native.gemm_usable(a, b, torch.empty(2, 16, 4).transpose(1, 2))
    with native.gemm_override(False):
        assert not native.gemm_on() and not native.gemm_usable(a, b)


@pytest.mark.parametrize(("value", "expect"), [("torch", "False AVTD_GEMM=torch"), ("native", "True AVTD_GEMM=native"),
                                               ("fast", "ValueError AVTD_GEMM must be one of auto, native, torch; "
                                                        "got 'fast'")])
def test_avtd_gemm_picks_the_products(value: str, expect: str) -> None:
    script = ("from avtd_dist import native\n"
              "try:\n"
              "    on, why = native.gemm_choice()\n"
              "    print('CHOICE', on and bool(native.library().gemm_available()), why)\n"
              "except ValueError as e:\n"
              "    print('CHOICE ValueError', e)\n")
    done = subprocess.run([sys.executable, "-c", script], env={**os.environ, "AVTD_GEMM": value},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    if value == "native" and "CHOICE False" in done.stdout:
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    assert f"CHOICE {expect}" in done.stdout, done.stdout


def test_auto_takes_the_product_kernel_on_amd_cpus_only() -> None:
    on, why = native.gemm_choice() if os.environ.get("AVTD_GEMM", "auto") == "auto" else (None, "")
    if on is None:
        pytest.skip("AVTD_GEMM is set")
    amd = native._vendor() == "AuthenticAMD" and bool(native.library().gemm_available())  # type: ignore[union-attr]
    assert on == amd, why


def test_expanded_and_empty_operands() -> None:
    """Stride-0 operands (an expand()ed batch, as a single agent's twin critics share their input)
    are read as the values they repeat; empty batches and rows give empty results."""
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    g = torch.Generator().manual_seed(5)
    x = torch.randn(1, 9, 14, generator=g).expand(2, -1, -1)
    w = torch.randn(2, 14, 32, generator=g)
    assert torch.allclose(native.bmm(x, w), torch.bmm(x.contiguous(), w), atol=1e-5)
    row = torch.randn(1, 1, 14, generator=g).expand(2, 9, 14)  # Row and batch strides 0.
    assert torch.allclose(native.bmm(row, w), torch.bmm(row.contiguous(), w), atol=1e-5)
    assert native.bmm(torch.randn(0, 4, 8), torch.randn(0, 8, 16)).shape == (0, 4, 16)
    assert native.bmm(torch.randn(2, 0, 8), torch.randn(2, 8, 16)).shape == (2, 0, 16)
    with pytest.raises(ValueError, match=r"bmm: a is torch.float64 torch.strided on cpu"):
        native.bmm(torch.randn(2, 4, 8, dtype=torch.float64), torch.randn(2, 8, 16))


def test_recordings_nest_and_each_keeps_its_own_calls() -> None:
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    a, b = torch.randn(1, 4, 8), torch.randn(1, 8, 16)
    with native.recording() as outer:
        native.bmm(a, b)
        with native.recording() as inner:
            native.bmm(a, b)
        native.bmm(a, b)
    assert inner == [("bmm", (1, 4, 8), (1, 8, 16))] and len(outer) == 3 and not native._recorders


def test_the_row_kernel_ablation_keeps_the_products_it_is_given() -> None:
    """disabled() turns the row kernel off and, unless an override says otherwise, the products too."""
    with native.disabled():
        assert not native.gemm_on()
        with native.gemm_override(True):
            assert native.gemm_on() == bool(native.library().gemm_available())  # type: ignore[union-attr]
            assert not native.usable(torch.zeros(2, 3))


def _head_and_noise(m: int, b: int, act: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A head output laid out as the narrow product leaves it ([M, 2A, B] transposed) with log σ
    values below, inside and above the clip, means large enough for softplus's linear branch."""
    g = torch.Generator().manual_seed(seed)
    head = torch.empty(m, 2 * act, b).transpose(1, 2)
    head[..., :act] = torch.randn(m, b, act, generator=g) * 8.0
    head[..., act:] = torch.rand(m, b, act, generator=g) * 16.0 - 13.0  # [-13, 3): both sides of [-10, 2].
    head[0, 0, 0] = -60.0  # softplus(-2u) at 120, where exp overflows float32.
    return head, torch.randn(m, b, act, generator=g)


@pytest.mark.parametrize(("m", "b", "act"), [(1, 256, 3), (5, 7, 1), (2, 33, 6)])
def test_the_tanh_gaussian_kernel_matches_the_formula_and_its_autograd(m: int, b: int, act: int) -> None:
    from avtd_dist import losses
    from avtd_dist.networks import LOG_STD_MAX, LOG_STD_MIN

    head, noise = _head_and_noise(m, b, act)
    assert not head.is_contiguous()
    a, logp = native.tanh_gaussian_forward(head, noise, LOG_STD_MIN, LOG_STD_MAX)
    # The reference: the formula op by op in float64 under autograd, through the clip.
    h64 = head.double().requires_grad_(True)
    mean, raw = h64.chunk(2, dim=-1)
    ref_a, ref_logp = losses.tanh_gaussian_sample_reference(mean, raw.clamp(LOG_STD_MIN, LOG_STD_MAX), noise.double())
    torch.testing.assert_close(a.double(), ref_a.detach(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(logp.double(), ref_logp.detach(), atol=2e-5, rtol=1e-5)
    g = torch.Generator().manual_seed(1)
    grad_a = torch.randn(m, b, act, generator=g)
    grad_logp = torch.randn(m, 1, generator=g).expand(m, b)  # As the actor loss gives it: α/B per agent.
    grad = native.tanh_gaussian_backward(head, noise, a, grad_a, grad_logp, LOG_STD_MIN, LOG_STD_MAX)
    (ref_grad,) = torch.autograd.grad((ref_a * grad_a.double()).sum() + (ref_logp * grad_logp.double()).sum(), h64)
    torch.testing.assert_close(grad.double(), ref_grad, atol=2e-5, rtol=1e-4)
    outside = (head[..., act:] < LOG_STD_MIN) | (head[..., act:] > LOG_STD_MAX)
    assert outside.any() and (~outside).any() and bool((grad[..., act:][outside] == 0).all())


def test_the_actor_samples_the_same_in_c_and_in_torch() -> None:
    from avtd_dist.networks import TanhGaussianActor

    actor = TanhGaussianActor(2, 4, 3, [16])
    head, noise = _head_and_noise(2, 9, 3, seed=2)
    grad_a, grad_logp = torch.randn(2, 9, 3), torch.randn(2, 9)
    c = actor.sample(head, noise)
    c_grad = actor.sample_grad(head, noise, c[0], grad_a, grad_logp)
    with native.disabled():
        t = actor.sample(head, noise)
        t_grad = actor.sample_grad(head, noise, t[0], grad_a, grad_logp)
    for x, y in zip((*c, c_grad), (*t, t_grad)):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5)


def test_the_tanh_gaussian_kernel_names_shapes_that_do_not_fit() -> None:
    head, noise = _head_and_noise(2, 5, 3)
    with pytest.raises(ValueError, match=r"head \(2, 5, 6\), noise \(2, 5, 2\)"):
        native.tanh_gaussian_forward(head, noise[..., :2].contiguous(), -10.0, 2.0)
    a, _ = native.tanh_gaussian_forward(head, noise, -10.0, 2.0)
    with pytest.raises(ValueError, match=r"grad_logp \(2, 4\)"):
        native.tanh_gaussian_backward(head, noise, a, a, torch.zeros(2, 4), -10.0, 2.0)


# ----------------------------------------------------------------- the narrow products
def _needs_products() -> None:
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernels need x86 with AVX2 and FMA")


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("n", list(range(1, native.NARROW_MAX + 1)))
@pytest.mark.parametrize(("nb", "m", "k"), [(2, 256, 256), (1, 7, 14), (3, 5, 3), (10, 33, 261)])
def test_the_narrow_kernel_matches_a_float64_product(nb: int, m: int, k: int, n: int, threads: int) -> None:
    """x @ w (+ bias) for every narrow width, row counts that are no multiple of the row tile, K
    below and past a multiple of 8, w plain and as a transposed slice (d/da's operand)."""
    _needs_products()
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(nb * 1000 + m * 10 + k + n)
    x = torch.randn(nb, m, k, generator=g)
    with native.gemm_override(True):
        sliced = torch.randn(nb, n + 2, k, generator=g)[:, 1 : n + 1].transpose(1, 2)
        for w in (torch.randn(nb, k, n, generator=g), sliced):
            for bias in (None, torch.randn(nb, 1, n, generator=g)):
                ref = torch.bmm(x.double(), w.double()) + (0.0 if bias is None else bias.double())
                out = native.narrow(x, w, bias)
                assert out.shape == (nb, m, n) and out.is_contiguous()
                assert (out.double() - ref).abs().max().item() <= 2e-6 * k**0.5 * max(1.0, ref.abs().max().item())


def test_a_members_narrow_product_depends_neither_on_the_batch_nor_on_the_threads() -> None:
    _needs_products()
    g = torch.Generator().manual_seed(12)
    x, w, bias = torch.randn(5, 256, 256, generator=g), torch.randn(5, 256, 6, generator=g), torch.randn(5, 1, 6)
    outs = []
    with native.gemm_override(True):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            outs += [native.narrow(x, w, bias)[3], native.narrow(x[3:4], w[3:4], bias[3:4])[0]]
    assert all(torch.equal(outs[0], o) for o in outs[1:])


def test_what_the_narrow_kernel_takes() -> None:
    _needs_products()
    x, w = torch.randn(2, 8, 16), torch.randn(2, 16, 3)
    with native.gemm_override(True):
        assert native.narrow_usable(x, w) and native.narrow_usable(x, w, torch.zeros(2, 1, 3))
        assert not native.narrow_usable(x, torch.randn(2, 16, 9))  # Wider than NARROW_MAX: the wide products.
        assert not native.narrow_usable(x.transpose(1, 2).contiguous().transpose(1, 2), w)  # x's rows strided.
        assert not native.narrow_usable(x.double(), w.double())
        assert not native.narrow_usable(x, w, torch.zeros(2, 3))
        with pytest.raises(ValueError, match=r"narrow: x \(2, 8, 16\) .* @ w \(2, 15, 3\)"):
            native.narrow(x, torch.randn(2, 15, 3))
        out = native.narrow(torch.randn(2, 8, 0), torch.randn(2, 0, 3), torch.ones(2, 1, 3))
        assert torch.equal(out, torch.ones(2, 8, 3))  # K = 0: the bias alone.
    with native.gemm_override(False):
        assert not native.narrow_usable(x, w)


def _needs_products() -> None:
    if not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dims", [(2, 256, 14, 256), (1, 37, 300, 32), (3, 5, 0, 16), (1, 7, 600, 48)])
@pytest.mark.parametrize("mask", [True, False], ids=["mask", "no mask"])
def test_the_products_relu_store_is_the_product_then_the_row_pass(dims: tuple[int, int, int, int], mask: bool,
                                                                 threads: int) -> None:
    """bmm_relu gives the bits of bmm then bias_mask_relu: K = 0, one and three K blocks, row counts
    no multiple of the tile, a transposed operand, with and without bias and mask."""
    _needs_products()
    torch.set_num_threads(threads)
    nb, m, k, n = dims
    g = torch.Generator().manual_seed(sum(dims))
    a = _operand((nb, m, k), True, g)
    b = torch.randn(nb, k, n, generator=g)
    bias = torch.randn(nb, 1, n, generator=g)
    mk = (torch.rand(nb, m, n, generator=g) > 0.3).float() / 0.7 if mask else None
    for bs in (bias, None):
        ref = native.bmm(a, b)
        native.bias_mask_relu(ref, bs, mk)
        assert torch.equal(native.bmm_relu(a, b, bs, mk), ref)
        into = torch.full((nb, m, n), float("nan"))
        assert native.bmm_relu(a, b, bs, mk, out=into) is into and torch.equal(into, ref)
    # And against float64.
    ref64 = torch.relu((torch.bmm(a.double(), b.double()) + bias.double()) * (1.0 if mk is None else mk.double()))
    got = native.bmm_relu(a, b, bias, mk).double()
    assert (got - ref64).abs().max().item() <= 2e-6 * max(k, 1) ** 0.5 * max(1.0, ref64.abs().max().item())


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dims", [(2, 256, 256, 256), (1, 37, 300, 32), (3, 5, 0, 16), (1, 7, 600, 48),
                                  (1, 256, 6, 256)])
@pytest.mark.parametrize("mask", [True, False], ids=["mask", "no mask"])
def test_the_products_relu_backward_store_matches_the_row_pass_and_float64(dims: tuple[int, int, int, int],
                                                                           mask: bool, threads: int) -> None:
    """bmm_relu_backward: the values are relu_backward's bits (threshold on the layer's output, then
    the mask); the bias gradient's column sums agree with float64."""
    _needs_products()
    torch.set_num_threads(threads)
    nb, m, k, n = dims
    g = torch.Generator().manual_seed(sum(dims) + 1)
    a = torch.randn(nb, m, k, generator=g)
    b = _operand((nb, k, n), True, g)  # dz @ Wᵀ: W read transposed.
    act = torch.relu(torch.randn(nb, m, n, generator=g))
    mk = (torch.rand(nb, m, n, generator=g) > 0.3).float() / 0.7 if mask else None
    ref = native.bmm(a, b)
    ref_sums = torch.empty(nb, 1, n)
    native.relu_backward(ref, act, mk, ref_sums)
    sums = torch.full((nb, 1, n), float("nan"))
    got = native.bmm_relu_backward(a, b, act, mk, sums)
    assert torch.equal(got, ref)
    assert torch.equal(native.bmm_relu_backward(a, b, act, mk), ref)  # Without the sums.
    ref64 = torch.bmm(a.double(), b.double()) * (act > 0) * (1.0 if mk is None else mk.double())
    scale = max(1.0, ref64.abs().max().item())
    assert (sums.double() - ref64.sum(1, keepdim=True)).abs().max().item() <= 2e-6 * max(k, 1) ** 0.5 * m * scale
    assert (ref_sums - sums).abs().max().item() <= 1e-5 * m * scale


def test_a_members_fused_store_depends_neither_on_the_batch_nor_on_the_threads() -> None:
    """Each column's bias-gradient sum is one thread's, over the rows in order: member 3 of 5 and member
    3 alone, on 1 or 2 threads, give the same bits (values and sums)."""
    _needs_products()
    g = torch.Generator().manual_seed(12)
    a = torch.randn(5, 256, 256, generator=g)
    b = torch.randn(5, 256, 256, generator=g).transpose(1, 2)
    act = torch.relu(torch.randn(5, 256, 256, generator=g))
    mk = (torch.rand(5, 256, 256, generator=g) > 0.2).float() / 0.8
    outs = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for sl in (slice(None), slice(3, 4)):
            sums = torch.empty(a[sl].shape[0], 1, 256)
            vals = native.bmm_relu_backward(a[sl], b[sl], act[sl].contiguous(), mk[sl].contiguous(), sums)
            member = 3 if sl.start is None else 0
            outs.append((vals[member], sums[member]))
    assert all(torch.equal(outs[0][0], v) and torch.equal(outs[0][1], s) for v, s in outs[1:])


def test_the_fused_stores_name_what_does_not_fit() -> None:
    a, b = torch.randn(2, 4, 8), torch.randn(2, 8, 16)
    with pytest.raises(ValueError, match=r"bmm_relu: bias \(2, 16\)"):
        native.bmm_relu(a, b, torch.randn(2, 16))
    with pytest.raises(ValueError, match=r"bmm_relu: mask \(2, 4, 16\) torch.float64"):
        native.bmm_relu(a, b, None, torch.ones(2, 4, 16, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"bmm_relu_backward: act \(2, 4, 16\).*contiguous: False"):
        native.bmm_relu_backward(a, b, torch.ones(2, 16, 4).transpose(1, 2))
    with pytest.raises(ValueError, match=r"bmm_relu_backward: grad_bias \(2, 1, 8\)"):
        native.bmm_relu_backward(a, b, torch.ones(2, 4, 16), None, torch.empty(2, 1, 8))
    with pytest.raises(ValueError, match=r"bmm_relu: a \(2, 4, 8\) @ b \(2, 8, 12\)"):
        native.bmm_relu(a, torch.randn(2, 8, 12))


@pytest.mark.parametrize("agents", [["none"], ["do0.1"], ["none", "ln", "do0.1", "ln+do0.1", "fn", "sn+wd0.01"]],
                         ids=["none", "dropout", "mixed"])
@pytest.mark.parametrize("threads", [1, 2])
def test_fused_stores_give_the_row_passes_numbers_in_an_update(agents: list[str], threads: int) -> None:
    """The critic's and the actor's gradients with the products' stores taking the ReLU layers' row
    work, and with the row passes doing it (`plain_stores`): the losses the same bits, every gradient
    the same to the rounding of the bias sums; the fused stores ran, and the plain ones did not."""
    _needs_products()
    torch.set_num_threads(threads)
    config = SACConfig(hidden_dims=(64, 48), batch_size=40)
    g = torch.Generator().manual_seed(4)
    k = len(agents)
    batch = Batch(torch.randn(k, 40, OBS, generator=g), torch.rand(k, 40, ACT, generator=g) * 2 - 1,
                  torch.randn(k, 40, generator=g), torch.randn(k, 40, OBS, generator=g),
                  (torch.rand(k, 40, generator=g) < 0.1).float())
    specs = [parse_agent_spec(a) for a in agents]

    def grads(plain: bool) -> tuple[list[torch.Tensor], dict[str, torch.Tensor], list[Recorded]]:
        group = SACGroup(specs, OBS, ACT, config, list(range(k)))
        dropout = group.generators if group.dropout_on else None
        with native.gemm_override(True), (native.plain_stores() if plain else contextlib.nullcontext()), \
                _stores() as stores:
            target = group._target(batch, dropout, group.generators)
            critic, info = group.critic_grads(batch, target, dropout)
            actor, logp, actor_info = group.actor_grads(batch.obs, dropout)
        return [*critic, *actor, logp], {**info, **actor_info}, stores

    fused, fused_info, fused_runs = grads(False)
    plain, plain_info, plain_runs = grads(True)
    assert fused_runs and not plain_runs
    for name, value in fused_info.items():
        assert torch.equal(value, plain_info[name]), name
    for a, b in zip(fused, plain, strict=True):
        assert (a - b).abs().max().item() <= 1e-5 * max(1.0, b.abs().max().item())


Recorded = tuple[int, int, int]


@contextlib.contextmanager
def _stores() -> Iterator[list[Recorded]]:
    """The fused stores `_gemm` runs within: (start, stop, kind) of each."""
    runs: list[Recorded] = []
    real = native._gemm

    def gemm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None, fused: tuple = ()) -> torch.Tensor:
        runs.extend(r[:3] for r in fused)
        return real(a, b, out, fused)

    native._gemm = gemm  # type: ignore[assignment]
    try:
        yield runs
    finally:
        native._gemm = real  # type: ignore[assignment]


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(("m", "b", "h"), [(2, 256, 256), (3, 7, 48), (1, 1, 16)])
def test_the_outer_relu_backward_is_the_outer_product_then_relu_backward(m: int, b: int, h: int,
                                                                        threads: int) -> None:
    """The critic head's gradient grad_q · wᵀ through the last layer's ReLU and mask in one pass: the
    bits of the torch product followed by relu_backward, sums included, with and without a mask."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(m * b + h)
    gq, w = torch.randn(m, b, 1, generator=g), torch.randn(m, h, 1, generator=g)
    act = torch.relu(torch.randn(m, b, h, generator=g))
    for mk in ((torch.rand(m, b, h, generator=g) > 0.3).float() / 0.7, None):
        ref = gq * w.transpose(1, 2)
        ref_sums = torch.empty(m, 1, h)
        native.relu_backward(ref, act, mk, ref_sums)
        sums = torch.full((m, 1, h), float("nan"))
        got = native.outer_relu_backward(gq, w, act, mk, sums)
        assert torch.equal(got, ref) and torch.equal(sums, ref_sums)
        into = torch.full((m, b, h), float("nan"))
        assert native.outer_relu_backward(gq, w, act, mk, None, into) is into and torch.equal(into, ref)
    with pytest.raises(ValueError, match=r"outer_relu_backward: grad_q \(2, 5, 1\), w \(2, 16, 1\), out \(2, 4, 16\)"):
        native.outer_relu_backward(torch.ones(2, 5, 1), torch.ones(2, 16, 1), torch.ones(2, 4, 16), None, None)
    with pytest.raises(ValueError, match=r"outer_relu_backward: grad_bias \(2, 1, 8\)"):
        native.outer_relu_backward(torch.ones(2, 4, 1), torch.ones(2, 16, 1), torch.ones(2, 4, 16), None,
                                   torch.empty(2, 1, 8))


@pytest.mark.parametrize(("k", "j", "b"), [(1, 2, 256), (5, 2, 33), (2, 3, 7)])
def test_the_loss_kernels_compute_the_losses_formulas(k: int, j: int, b: int) -> None:
    """sac_target, sac_critic_grad and sac_actor_grad against `losses` in float64: the target (with
    and without the entropy term), every gradient and info value; ties go to the first critic, as torch.min."""
    from avtd_dist import losses

    g = torch.Generator().manual_seed(k * 100 + j * 10 + b)
    q = torch.randn(k, j, b, generator=g)
    q[:, 1, :3] = q[:, 0, :3]  # Ties.
    reward, logp = torch.randn(k, b, generator=g), torch.randn(k, b, generator=g)
    terminated = (torch.rand(k, b, generator=g) < 0.3).float()
    log_alpha = torch.randn(k, generator=g)
    alpha64 = log_alpha.double().exp().unsqueeze(-1)
    d = {t: t.double() for t in (q, reward, logp, terminated)}
    for nlogp in (logp, None):
        y = native.sac_target(reward, terminated, q, nlogp, log_alpha, 0.99)
        ref = losses.critic_target(d[reward], d[terminated], d[q], None if nlogp is None else d[logp], alpha64, 0.99)
        assert torch.allclose(y.double(), ref, rtol=1e-6, atol=1e-6)
    target = torch.randn(k, b, generator=g)
    grad, info = native.sac_critic_grad(q, target)
    ref_grad, ref_info = losses.critic_loss_grad(d[q], target.double())
    assert torch.allclose(grad.double(), ref_grad, rtol=1e-6, atol=1e-7)
    assert info.keys() == ref_info.keys()
    for name, value in info.items():
        assert value.shape == (k,) and torch.allclose(value.double(), ref_info[name], rtol=1e-6, atol=1e-6), name
    grad_q, grad_logp, info = native.sac_actor_grad(q, logp, log_alpha)
    ref_q, ref_logp, ref_info = losses.actor_loss_grads(d[q], d[logp], alpha64)
    assert torch.equal(grad_q != 0, ref_q != 0)  # The same critic is the smaller one, ties included.
    assert torch.allclose(grad_q.double(), ref_q, rtol=1e-6) and torch.allclose(grad_logp.double(), ref_logp, rtol=1e-6)
    assert info.keys() == ref_info.keys()
    for name, value in info.items():
        assert value.shape == (k,) and torch.allclose(value.double(), ref_info[name], rtol=1e-6, atol=1e-6), name


def test_the_loss_kernels_name_shapes_that_do_not_fit() -> None:
    q = torch.randn(2, 2, 8)
    with pytest.raises(ValueError, match=r"sac_target: reward \(2, 7\) for q \(2, 2, 8\): need \(2, 8\)"):
        native.sac_target(torch.randn(2, 7), torch.randn(2, 8), q, None, torch.zeros(2), 0.99)
    with pytest.raises(ValueError, match=r"sac_actor_grad: log_alpha \(1,\) for q \(2, 2, 8\): need \(2,\)"):
        native.sac_actor_grad(q, torch.randn(2, 8), torch.zeros(1))
    with pytest.raises(ValueError, match=r"sac_critic_grad: q \(2, 8\): need \[K, J, B\]"):
        native.sac_critic_grad(torch.randn(2, 8), torch.randn(2, 8))


def test_an_update_takes_the_loss_kernels_and_matches_the_torch_losses() -> None:
    """One update's critic and actor gradients with the kernels (the loss kernels called once each),
    and inside `native.disabled()` (`losses`' torch operations): the same to float32 rounding."""
    config = SACConfig(hidden_dims=(32, 32), batch_size=24)
    g = torch.Generator().manual_seed(9)
    batch = Batch(torch.randn(2, 24, OBS, generator=g), torch.rand(2, 24, ACT, generator=g) * 2 - 1,
                  torch.randn(2, 24, generator=g), torch.randn(2, 24, OBS, generator=g),
                  (torch.rand(2, 24, generator=g) < 0.2).float())
    specs = [parse_agent_spec(a) for a in ("ln", "do0.1")]
    calls: list[str] = []

    def grads() -> list[torch.Tensor]:
        group = SACGroup(specs, OBS, ACT, config, [0, 1])
        with pytest.MonkeyPatch.context() as mp:
            for name in ("sac_target", "sac_critic_grad", "sac_actor_grad"):
                fn = getattr(native, name)
                mp.setattr(native, name, lambda *a, _fn=fn, _n=name: (calls.append(_n), _fn(*a))[1])
            dropout = group.generators
            target = group._target(batch, dropout, group.generators)
            critic, info = group.critic_grads(batch, target, dropout)
            actor, logp, actor_info = group.actor_grads(batch.obs, dropout)
        return [target, *critic, *actor, logp, *info.values(), *actor_info.values()]

    fast = grads()
    assert calls == ["sac_target", "sac_critic_grad", "sac_actor_grad"]
    with native.disabled():
        slow = grads()
    assert len(calls) == 3  # None inside disabled().
    for a, b in zip(fast, slow, strict=True):
        assert (a - b).abs().max().item() <= 1e-5 * max(1.0, b.abs().max().item())
