"""MLPStack (the hand-written backward) computes what autograd computes over the layer-by-layer code."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import torch

from avtd_dist import native
from avtd_dist.networks import SPARSE_RATE, EnsembleCritic, drop_positions, keep_mask
from avtd_dist.specs import parse_agent_spec

OBS, ACT, B = 5, 2, 12
# Runs of every kind, not contiguous by kind: LN, none, LN+dropout, SN, FN, SN+FN+LN, dropout alone.
MIXED = ["ln+wd0.01", "wd0.01", "droq0.03", "sn", "ln", "fn", "do0.1", "none", "sn+fn+ln", "droq0.2+wd0.001"]
CASES = {
    "mixed": MIXED,
    "all ln": ["ln", "ln+wd0.01"],
    "all droq": ["droq0.5"],
    "plain": ["none"],
    "all fn": ["fn", "fn"],
    "all sn": ["sn"],
}


def critic(names: list[str], hidden: tuple[int, ...] = (16, 16), dtype: torch.dtype = torch.float32,
           per_spec: int = 2) -> EnsembleCritic:
    c = EnsembleCritic([parse_agent_spec(n) for n in names], OBS, ACT, hidden, per_spec)
    g = torch.Generator().manual_seed(0)
    for m in range(c.members):
        c.init_member(m, g)
    with torch.no_grad():  # Non-trivial LN affine and biases, so their gradients are exercised.
        for p in c.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return c.to(dtype)


def inputs(c: EnsembleCritic, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(c.members, B, OBS, generator=g, dtype=dtype)
    act = (torch.rand(c.members, B, ACT, generator=g, dtype=dtype) * 2 - 1).requires_grad_(True)
    return obs, act


def gens(c: EnsembleCritic, seed: int) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(seed + i) for i in range(c.members // c.members_per_spec)]


# (hidden sizes, members per spec): the default, layers of different widths with one member per
# spec, and a single hidden layer (no SN there: it needs two).
SHAPES = {"16-16 x2": ((16, 16), 2), "16-8-12 x1": ((16, 8, 12), 1)}


@pytest.fixture(params=["c", "c rows, torch products", "torch"])
def row_ops(request: pytest.FixtureRequest) -> Iterator[str]:
    """The hidden layers' row operations and wide products: both in the C kernels, C rows with torch's
    bmm, or all torch's (native.disabled())."""
    if request.param == "torch":
        with native.disabled():
            yield "torch"
        return
    if os.environ.get("AVTD_NATIVE") == "0":
        pytest.skip("AVTD_NATIVE=0 turns the C kernels off")
    assert native.unavailable_reason() is None, f"the C row kernel did not build: {native.unavailable_reason()}"
    products = request.param == "c"
    if products and not native.library().gemm_available():  # type: ignore[union-attr]
        pytest.skip("the C product kernel needs x86 with AVX2 and FMA")
    with native.gemm_override(products), native.recording() as products_run:
        assert native.gemm_on() == products
        yield request.param
    assert bool(products_run) == products  # Every case has 16-wide layers: the C products ran when on.


@pytest.mark.parametrize("shape", list(SHAPES))
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("dropout", [False, True])
def test_values_and_every_gradient_match_autograd_over_the_reference(case: str, dropout: bool, shape: str,
                                                                    row_ops: str) -> None:
    hidden, per_spec = SHAPES[shape]
    c = critic(CASES[case], hidden=hidden, per_spec=per_spec)
    obs, act = inputs(c)
    c.power_iteration()
    params = list(c.parameters())
    w = torch.randn(c.members, B, generator=torch.Generator().manual_seed(2))  # A generic dL/dQ.

    q = c(obs, act, gens(c, 7) if dropout else None)
    grads = torch.autograd.grad((q * w).sum(), [act, *params], allow_unused=True)
    q_ref = c.reference_forward(obs, act, gens(c, 7) if dropout else None)
    grads_ref = torch.autograd.grad((q_ref * w).sum(), [act, *params], allow_unused=True)

    assert torch.allclose(q, q_ref, atol=1e-6, rtol=1e-5)
    names = ["act"] + [n for n, _ in c.named_parameters()]
    for name, g, r in zip(names, grads, grads_ref, strict=True):
        if r is None:  # Unused by the reference (never for these critics), then zero here.
            assert g is None or torch.count_nonzero(g) == 0, name
            continue
        assert g is not None, name
        assert torch.allclose(g, r, atol=1e-5, rtol=1e-4), f"{case}: d/d{name} differs by {(g - r).abs().max()}"
    # Not vacuous: the gradients are not all zero; FN members' output bias (Q = wᵀ f / ‖f‖₂, no bias)
    # alone gets none.
    by_name = dict(zip(names, grads, strict=True))
    assert all(torch.count_nonzero(g) > 0 for n, g in by_name.items() if g is not None and n != "out.bias")
    fn = torch.tensor([s.feature_norm for s in c.specs])
    assert torch.equal(by_name["out.bias"].view(-1) != 0, ~fn)


def test_input_gradient_alone_when_the_weights_are_detached() -> None:
    c = critic(MIXED)
    obs, act = inputs(c)
    q = c(obs, act, gens(c, 3), weight_grads=False)
    (d_act,) = torch.autograd.grad(q.sum(), [act])
    q_ref = c.reference_forward(obs, act, gens(c, 3))
    (d_ref,) = torch.autograd.grad(q_ref.sum(), [act])
    assert torch.allclose(d_act, d_ref, atol=1e-5, rtol=1e-4)
    for p in c.parameters():
        assert p.grad is None


def test_a_single_hidden_layer_with_ln_fn_and_dropout_matches_the_reference() -> None:
    c = critic(["droq0.3+fn", "ln", "do0.2"], hidden=(16,))
    obs, act = inputs(c)
    params = list(c.parameters())
    q = c(obs, act, gens(c, 5))
    q_ref = c.reference_forward(obs, act, gens(c, 5))
    grads = torch.autograd.grad(q.sum(), [act, *params])
    grads_ref = torch.autograd.grad(q_ref.sum(), [act, *params])
    assert torch.allclose(q, q_ref, atol=1e-6)
    for g, r in zip(grads, grads_ref, strict=True):
        assert torch.allclose(g, r, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("case", ["mixed", "all ln"])
@pytest.mark.parametrize("dropout", [False, True])
def test_gradcheck_in_double_precision(case: str, dropout: bool) -> None:
    """Finite differences against the hand-written backward itself; each call draws the same masks."""
    c = critic(CASES[case], hidden=(6, 5), dtype=torch.float64)
    obs, act = inputs(c, torch.float64)
    c.power_iteration()
    params = [p.detach().clone().requires_grad_(True) for p in c.parameters()]
    names = [n for n, _ in c.named_parameters()]

    def q_of(a: torch.Tensor, *ps: torch.Tensor) -> torch.Tensor:
        state = dict(zip(names, ps, strict=True))
        return torch.func.functional_call(c, state, (obs, a, gens(c, 11) if dropout else None))

    assert torch.autograd.gradcheck(q_of, (act.detach().clone().requires_grad_(True), *params), eps=1e-6,
                                    atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(("rate", "scale"), [(0.2, 65536 / round(0.8 * 65536)), (0.03, 1 / 0.97)])
def test_dropout_masks_are_inverted_with_mean_one_and_the_spec_keep_rate(rate: float, scale: float) -> None:
    # 0.2 takes the dense 16-bit draws, 0.03 the dropped units' positions.
    assert (rate <= SPARSE_RATE) == (rate == 0.03)
    c = critic([f"do{rate}"], hidden=(256, 256))
    masks = c.draw_masks(4096, gens(c, 5))
    for layer in masks:
        (m,) = layer
        assert m is not None and m.shape == (2, 4096, 256)
        kept = (m > 0).float().mean().item()
        assert kept == pytest.approx(1 - rate, abs=2e-3)  # 2M draws: s.e. at most 3e-4.
        assert torch.unique(m).tolist() == pytest.approx([0.0, scale])
        assert m.mean().item() == pytest.approx(1.0, abs=3e-3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda_the_node_matches_the_reference_and_the_cpu() -> None:
    """For a GPU machine: the CUDA path (generators, 64-bit draws, fused kernels) computes the same functions."""
    c = critic(MIXED).cuda()
    obs, act = (t.detach().cuda() for t in inputs(c))
    act.requires_grad_(True)
    cuda_gens = [torch.Generator(device="cuda").manual_seed(7 + i) for i in range(c.members // 2)]
    q = c(obs, act, cuda_gens)
    cuda_gens = [torch.Generator(device="cuda").manual_seed(7 + i) for i in range(c.members // 2)]
    q_ref = c.reference_forward(obs, act, cuda_gens)
    params = list(c.parameters())
    grads = torch.autograd.grad(q.sum(), [act, *params])
    grads_ref = torch.autograd.grad(q_ref.sum(), [act, *params])
    assert torch.allclose(q, q_ref, atol=1e-5, rtol=1e-4)
    for g, r in zip(grads, grads_ref, strict=True):
        assert torch.allclose(g, r, atol=1e-4, rtol=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_each_mask_is_its_agents_draws_16_bit_or_dropped_positions(dtype: torch.dtype) -> None:
    # Two agents in one run with different rates: each agent's units come from its own stream,
    # 0.3 by 16-bit draws against the keep threshold, 0.01 by the positions of its dropped units.
    c = critic(["do0.3", "do0.01"], hidden=(16, 24), dtype=dtype)
    masks = c.draw_masks(B, gens(c, 9))
    streams = gens(c, 9)
    for layer, width in zip(masks, (16, 24), strict=True):
        (m,) = layer
        assert m is not None and m.dtype == dtype and m.shape == (4, B, width)
        n = 2 * B * width
        # Agent 0, 16-bit draws.
        kept = round(0.7 * 65536)
        words = torch.empty((n + 3) // 4, dtype=torch.int64).random_(-(2**63), None, generator=streams[0])
        bits = words.view(torch.int16)[:n].view(2, B, width)
        assert torch.equal(m[:2], (bits < kept - 32768).to(dtype) * (65536 / kept))
        # Agent 1, dropped positions.
        expected = torch.full((n,), 1 / 0.99, dtype=dtype)
        expected[drop_positions(n, 0.01, streams[1])] = 0.0
        assert torch.equal(m[2:], expected.view(2, B, width))
        assert not torch.signbit(m).any()  # Dropped units are +0.


def test_dropped_positions_do_not_depend_on_the_chunk_size() -> None:
    # The default chunk covers n in one draw; chunks of 1 and 7 take the continuation path many times.
    n, rate = 5000, 0.03
    whole = drop_positions(n, rate, torch.Generator().manual_seed(3))
    assert whole.numel() > 100
    for chunk in (1, 7, 64):
        assert torch.equal(drop_positions(n, rate, torch.Generator().manual_seed(3), chunk=chunk), whole)
    # Too few units for any drop to be likely: nothing, or a few positions, never one past n.
    for seed in range(20):
        few = drop_positions(10, 1e-3, torch.Generator().manual_seed(seed))
        assert few.numel() <= 1 and bool((few < 10).all())
    with pytest.raises(ValueError, match="chunk must be at least 1"):
        drop_positions(n, rate, torch.Generator(), chunk=0)


@pytest.mark.parametrize("rate", [0.01, 0.03, SPARSE_RATE])
def test_dropped_positions_are_a_bernoulli_process_at_the_rate(rate: float) -> None:
    n = 1 << 21
    pos = drop_positions(n, rate, torch.Generator().manual_seed(11))
    assert pos.dtype == torch.int64 and int(pos[0]) >= 0 and int(pos[-1]) < n
    assert bool((pos[1:] > pos[:-1]).all())  # Sorted, each unit at most once.
    count = pos.numel()
    sd = (n * rate * (1 - rate)) ** 0.5
    assert abs(count - n * rate) < 5 * sd
    # Gaps between drops are geometric: P(gap = k) = rate·(1 − rate)^(k − 1).
    gaps = torch.diff(pos)
    for k in (1, 2, 3, 10):
        p = rate * (1 - rate) ** (k - 1)
        frac = (gaps == k).double().mean().item()
        assert abs(frac - p) < 5 * (p * (1 - p) / gaps.numel()) ** 0.5, (k, frac, p)
    # Drops per block of 4096 units: binomial, so their variance is 4096·rate·(1 − rate).
    blocks = torch.bincount(pos // 4096, minlength=n // 4096).double()
    assert blocks.var().item() == pytest.approx(4096 * rate * (1 - rate), rel=0.35)


@pytest.mark.parametrize("rate", [0.3, 0.01, 2**-16, 1 - 2**-16])
def test_the_mask_of_every_16_bit_value_keeps_exactly_those_below_the_threshold(rate: float) -> None:
    kept = round((1 - rate) * 65536)
    bits = torch.arange(-32768, 32768, dtype=torch.int32).to(torch.int16)  # Every value once.
    for dtype in (torch.float32, torch.float64):
        mask = keep_mask(bits, kept, out=torch.empty(65536, dtype=dtype))
        assert torch.equal(mask, (bits < kept - 32768).to(dtype) * (65536 / kept))
        assert int((mask > 0).sum()) == kept and not torch.signbit(mask).any()
