"""The networks' batched products: oneDNN per member for wide float32 CPU products, torch.bmm otherwise."""

from __future__ import annotations

import dataclasses
import platform
from pathlib import Path

import pytest
import torch
from torch.profiler import profile

from avtd_dist import products
from avtd_dist.agent import SACGroup
from avtd_dist.config import ConfigError, SACConfig
from avtd_dist.networks import EnsembleLinear, set_matmul
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

needs_onednn = pytest.mark.skipif(not products.onednn_allowed(), reason="no oneDNN here (an x86 torch with it)")
ON = "onednn"  # The backend that asks for oneDNN on any x86 CPU ("auto" takes it on some CPUs only).


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def calls(fn, *names: str) -> dict[str, int]:  # noqa: ANN001
    """How often `fn()` calls each named op."""
    with profile() as p:
        fn()
    counts = {e.key: e.count for e in p.key_averages()}
    return {n: counts.get(n, 0) for n in names}


def operands(m: int, b: int, n: int, p: int, transposed: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(m * 1000 + n)
    a = torch.randn(m, n, b, generator=g).transpose(1, 2) if transposed else torch.randn(m, b, n, generator=g)
    return a.requires_grad_(), torch.randn(m, n, p, generator=g).requires_grad_()


@needs_onednn
def test_which_products_run_in_onednn() -> None:
    a, b = operands(2, 64, 64, 64)
    assert products.uses_onednn(a, b, ON)
    assert not products.uses_onednn(*operands(2, 64, 14, 64), ON)  # The critics' first layer.
    assert not products.uses_onednn(*operands(2, 64, 64, 1), ON)  # Their output layer.
    assert not products.uses_onednn(*operands(2, 32, 64, 64), ON)  # A small batch.
    assert not products.uses_onednn(a.double(), b.double(), ON)
    assert not products.uses_onednn(a, b, "torch")
    assert products.uses_onednn(a, b) == products.onednn_preferred()  # "auto": this CPU decides.
    with torch.autocast("cpu"):
        assert not products.uses_onednn(a, b, ON)
    # Shapes that do not match go to torch.bmm, whose error names them.
    for x, y in ((a, b[:1]), (a[:, :, :32], b), (a[:0], b[:0])):
        assert not products.uses_onednn(x, y, ON)
    with pytest.raises(RuntimeError, match="batch1 and batch2 must have same number of batches|Expected size"):
        products.bmm(a, b[:1], ON)
    assert products.bmm(a[:0], b[:0], ON).shape == (0, 64, 64)
    torch.backends.mkldnn.enabled = False  # torch's own switch for oneDNN.
    try:
        assert not products.uses_onednn(a, b, ON) and not products.uses_onednn(a, b)
    finally:
        torch.backends.mkldnn.enabled = True
    torch.set_float32_matmul_precision("medium")
    try:
        assert not products.uses_onednn(a, b, ON) and not products.uses_onednn(a, b)
    finally:
        torch.set_float32_matmul_precision("highest")


def test_auto_takes_onednn_only_on_amd_cpus_with_avx512() -> None:
    assert products.prefers_onednn("AuthenticAMD", "AVX512")
    assert not products.prefers_onednn("AuthenticAMD", "AVX2")  # MKL was the faster there.
    assert not products.prefers_onednn("GenuineIntel", "AVX512")  # MKL takes its AVX-512 path.
    assert not products.prefers_onednn("", "AVX512")  # An unknown vendor keeps torch's library.
    if platform.system() == "Linux" and products.cpu_vendor():
        assert f"vendor_id\t: {products.cpu_vendor()}\n" in Path("/proc/cpuinfo").read_text()
    want = products.onednn_allowed() and products.prefers_onednn(
        products.cpu_vendor(), torch.backends.cpu.get_cpu_capability())
    assert products.resolve("auto") == ("onednn" if want else "torch")
    assert products.resolve("onednn") == ("onednn" if products.onednn_allowed() else "torch")
    assert products.resolve("torch") == "torch"


@needs_onednn
def test_auto_on_an_amd_cpu_with_avx512_runs_onednn_in_built_and_compiled_networks(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from avtd_dist.bench.common import other_matmul

    monkeypatch.setattr(products, "cpu_vendor", lambda: "AuthenticAMD")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert products.onednn_preferred() and products.resolve("auto") == "onednn"
    layer = EnsembleLinear(2, 64, 64)
    set_matmul(layer, "auto")
    assert layer.matmul == "onednn"
    assert other_matmul(group(AGENTS, [1, 2, 3], dataclasses.replace(WIDE_CONFIG, matmul="auto")), B) == "torch"
    a, b = operands(2, 64, 64, 64)
    torch._dynamo.reset()
    compiled = torch.compile(lambda a, b: products.bmm(a, b), fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(a, b), torch.bmm(a, b))  # The first call traces.
    assert calls(lambda: compiled(a, b), "avtd::member_mm")["avtd::member_mm"] == 1
    torch._dynamo.reset()  # The patched answers stay out of later tests' graphs.


@needs_onednn
@pytest.mark.parametrize("transposed", [False, True])
def test_member_products_and_their_gradients_match_float64(transposed: bool) -> None:
    a, b = operands(3, 96, 80, 72, transposed)
    out = products.bmm(a, b, ON)
    grad = torch.randn_like(out)
    ga, gb = torch.autograd.grad(out, (a, b), grad)
    ref = torch.bmm(a.double(), b.double())
    rga, rgb = torch.autograd.grad(ref, (a, b), grad.double())  # type: ignore[arg-type]
    for got, want in ((out, ref), (ga, rga), (gb, rgb)):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), want.double(), rtol=1e-5, atol=1e-4)
    assert calls(lambda: products.bmm(a, b, ON), "avtd::member_mm", "aten::bmm") == {
        "avtd::member_mm": 1, "aten::bmm": 0}


@needs_onednn
def test_member_mm_passes_torchs_custom_op_checks() -> None:
    torch.library.opcheck(products.member_mm, operands(2, 64, 64, 64))


@needs_onednn
def test_backward_forms_only_the_gradients_asked_for() -> None:
    a, b = operands(2, 64, 64, 64)
    frozen = b.detach()

    def run(weight: torch.Tensor) -> None:
        out = products.bmm(a, weight, ON)
        torch.autograd.backward(out, torch.ones_like(out))

    linear = "mkldnn::_linear_pointwise"
    assert calls(lambda: run(b), linear)[linear] == 2 * 3  # Forward, input and weight gradients, per member.
    assert calls(lambda: run(frozen), linear)[linear] == 2 * 2  # No weight gradient.


@needs_onednn
@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
@pytest.mark.parametrize("frozen", ["none", "a", "b"])
def test_compiled_products_stay_one_call_and_equal_eager(backend: str, frozen: str) -> None:
    a, b = operands(2, 64, 64, 64)
    a.requires_grad_(frozen != "a")
    b.requires_grad_(frozen != "b")
    wrt = [t for t in (a, b) if t.requires_grad]

    def loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.relu(products.bmm(a, b, ON)).square().sum()

    torch._dynamo.reset()
    compiled = torch.compile(loss, fullgraph=True, backend=backend)  # fullgraph: a graph break fails.
    want = torch.autograd.grad(loss(a, b), wrt)
    got = torch.autograd.grad(compiled(a, b), wrt)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-6, atol=1e-6)
    n = calls(lambda: torch.autograd.grad(compiled(a, b), wrt), "avtd::member_mm")["avtd::member_mm"]
    assert n == 1 + len(wrt)  # The forward and one product per gradient asked for.


@needs_onednn
def test_a_networks_choice_is_fixed_when_it_is_built() -> None:
    a = torch.randn(2, 64, 64)

    def member_calls(layer: EnsembleLinear) -> int:
        return calls(lambda: layer(a), "avtd::member_mm")["avtd::member_mm"]

    torch.backends.mkldnn.enabled = False
    try:
        off = EnsembleLinear(2, 64, 64)
        set_matmul(off, ON)
    finally:
        torch.backends.mkldnn.enabled = True
    on = EnsembleLinear(2, 64, 64)
    set_matmul(on, ON)
    assert (off.matmul, on.matmul) == ("torch", "onednn")
    assert member_calls(off) == 0 and member_calls(on) == 1
    auto = EnsembleLinear(2, 64, 64)
    set_matmul(auto, "auto")
    assert auto.matmul == ("onednn" if products.onednn_preferred() else "torch")
    for backend in ("auto", ON):
        elsewhere = EnsembleLinear(2, 64, 64).to("meta")  # Off the CPU (a CUDA group's layers likewise).
        set_matmul(elsewhere, backend)
        assert elsewhere.matmul == "torch"


def test_the_torch_backend_and_a_bad_name() -> None:
    a, b = operands(2, 64, 64, 64)
    assert calls(lambda: products.bmm(a, b, "torch"), "avtd::member_mm", "aten::bmm") == {
        "avtd::member_mm": 0, "aten::bmm": 1}
    with pytest.raises(ValueError, match="matmul backend must be one of auto, onednn, torch; got 'mkl'"):
        products.bmm(a, b, "mkl")
    layer = EnsembleLinear(2, 4, 4)
    with pytest.raises(ValueError, match="got 'mkl'"):
        set_matmul(layer, "mkl")
    with pytest.raises(ConfigError, match="sac.matmul"):
        SACConfig(matmul="mkl")  # type: ignore[arg-type]


# ------------------------------------------------------------------ groups at widths that use oneDNN
OBS, ACT, B = 6, 2, 64
WIDE_CONFIG = SACConfig(hidden_dims=(64, 64), batch_size=B, matmul="onednn")
AGENTS = ["ln", "droq0.03", "sn+fn"]


def group(names: list[str], seeds: list[int], config: SACConfig = WIDE_CONFIG) -> SACGroup:
    return SACGroup([parse_agent_spec(n) for n in names], OBS, ACT, config, seeds)


def batch(k: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(k, B, OBS, generator=g), torch.rand(k, B, ACT, generator=g) * 2 - 1,
                 torch.randn(k, B, generator=g), torch.randn(k, B, OBS, generator=g),
                 (torch.rand(k, B, generator=g) < 0.2).float())


@needs_onednn
def test_a_wide_fused_group_matches_its_agents_alone() -> None:
    k = len(AGENTS)
    fused = group(AGENTS, [3, 4, 5])
    alone = [group([n], [3 + i]) for i, n in enumerate(AGENTS)]
    counts = calls(lambda: fused.update(batch(k, 0)), "avtd::member_mm")
    assert counts["avtd::member_mm"] > 0  # The wide products ran in oneDNN.
    for i, a in enumerate(alone):
        a.update(Batch(*(x[i : i + 1] for x in batch(k, 0))))
    for t in range(1, 4):
        fused.update(batch(k, t), t % 2 == 0)
        for i, a in enumerate(alone):
            a.update(Batch(*(x[i : i + 1] for x in batch(k, t))), t % 2 == 0)
    for i, a in enumerate(alone):
        for (name, p), q in zip(fused.critic.named_parameters(), a.critic.parameters()):
            assert (p.detach()[2 * i : 2 * i + 2] - q.detach()).abs().max().item() <= 1e-5, name
        for (name, p), q in zip(fused.actor.named_parameters(), a.actor.parameters()):
            assert (p.detach()[i : i + 1] - q.detach()).abs().max().item() <= 1e-5, name


@needs_onednn
def test_oneDNN_and_torch_products_train_the_same_group() -> None:
    k = len(AGENTS)
    onednn = group(AGENTS, [7, 8, 9])
    torch_ = group(AGENTS, [7, 8, 9], dataclasses.replace(WIDE_CONFIG, matmul="torch"))
    assert calls(lambda: torch_.update(batch(k, 0)), "avtd::member_mm")["avtd::member_mm"] == 0
    onednn.update(batch(k, 0))
    for t in range(1, 4):
        onednn.update(batch(k, t))
        torch_.update(batch(k, t))
    for net, other in ((onednn.critic, torch_.critic), (onednn.actor, torch_.actor)):
        for (name, p), q in zip(net.named_parameters(), other.parameters()):
            assert (p - q).abs().max().item() <= 1e-4, name
