"""The networks: init, where each paper regularizer sits in the critic, and the actor's head."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from avtd_dist.config import ConfigError, ExperimentConfig, SACConfig
from avtd_dist.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    EnsembleCritic,
    TanhGaussianActor,
    bound_log_std,
    dropout_uniforms,
    relu,
)
from avtd_dist.specs import parse_agent_spec

OBS, ACT, H = 4, 2, 16


def critic_of(*specs: str, hidden: tuple[int, ...] = (H, H)) -> EnsembleCritic:
    critic = EnsembleCritic([parse_agent_spec(s) for s in specs], OBS, ACT, hidden)
    g = torch.Generator().manual_seed(0)
    for m in range(critic.members):
        critic.init_member(m, g)
    return critic


def inputs(m: int, b: int = 32, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(m, b, OBS, generator=g), torch.rand(m, b, ACT, generator=g) * 2 - 1


def by_hand(critic: EnsembleCritic, c: int, obs: torch.Tensor, act: torch.Tensor, ln: bool, fn: bool = False,
            masks: list[torch.Tensor] | None = None) -> torch.Tensor:
    x = torch.cat([obs, act], -1)
    for i, layer in enumerate(critic.body.layers):
        h = x @ layer.weight[c] + layer.bias[c]
        if masks is not None:
            h = h * masks[i]
        if ln:
            h = F.layer_norm(h, (h.shape[-1],)) * critic.site_params[f"s{i}_ln_scale"][c] \
                + critic.site_params[f"s{i}_ln_bias"][c]
        x = F.relu(h)
    if fn:
        x = x / x.norm(dim=-1, keepdim=True)
        return (x @ critic.out.weight[c]).squeeze(-1)
    return (x @ critic.out.weight[c] + critic.out.bias[c]).squeeze(-1)


def test_orthogonal_init_with_gain_sqrt2_and_zero_bias() -> None:
    critic = critic_of("none")
    for layer in critic.body.layers[1:]:
        w = layer.weight[0].detach()
        assert torch.allclose(w.T @ w, 2.0 * torch.eye(H), atol=1e-5)
        assert torch.count_nonzero(layer.bias) == 0


def test_a_spec_without_ln_has_no_ln_parameters() -> None:
    assert not [n for n, _ in critic_of("none", "wd0.01").named_parameters() if "ln_" in n]
    assert [n for n, _ in critic_of("ln").named_parameters() if "ln_" in n]


@pytest.mark.parametrize("spec", ["none", "ln", "fn", "ln+fn"])
def test_each_critic_computes_its_regularizers_formula(spec: str) -> None:
    critic = critic_of(spec)
    with torch.no_grad():  # A non-trivial LN affine.
        for p in critic.site_params.values():
            p.add_(0.3 * torch.randn_like(p))
    obs, act = inputs(2)
    q = critic(obs, act)
    parsed = parse_agent_spec(spec)
    for c in range(2):
        ref = by_hand(critic, c, obs[c], act[c], parsed.layer_norm, parsed.feature_norm)
        assert torch.allclose(q[c], ref, atol=1e-5), spec


def test_mixed_critic_applies_ln_only_to_its_members() -> None:
    critic = critic_of("ln", "none", "ln")
    obs, act = inputs(6)
    q = critic(obs, act)
    for c, ln in enumerate([True, True, False, False, True, True]):
        assert torch.allclose(q[c], by_hand(critic, c, obs[c], act[c], ln), atol=1e-5), c
    assert [r.stop - r.start for r in critic.runs] == [2, 2, 2]


def test_dropout_sits_before_layer_norm_and_is_inverted() -> None:
    critic = critic_of("droq0.2")
    obs, act = inputs(2)
    keys = critic.draw_keys([torch.Generator().manual_seed(3)], torch.device("cpu"))
    noise = critic.expand_noise(keys, 32)
    q = critic(obs, act, noise)
    # Each site's units take the counters after the previous site's (32 rows of H units each).
    assert keys[0] is not None
    uniforms = [dropout_uniforms(keys[0], 32 * H * i, (2, 32, H)) for i in range(2)]
    assert all(torch.equal(u, n[0]) for u, n in zip(uniforms, noise))
    for c in range(2):
        masks = [(u[c] >= 0.2).float() / 0.8 for u in uniforms]
        assert torch.allclose(q[c], by_hand(critic, c, obs[c], act[c], True, masks=masks), atol=1e-5)
    kept = (uniforms[0][0] >= 0.2).float().mean()
    assert 0.75 < kept < 0.85
    assert not torch.allclose(q, critic(obs, act))  # Dropout off without noise.


def test_the_dropout_keys_are_two_32_bit_values_per_member_of_a_dropout_run() -> None:
    critic = critic_of("droq0.2", "ln")
    gens = [torch.Generator().manual_seed(3), torch.Generator().manual_seed(4)]
    noise = critic.draw_keys(gens, torch.device("cpu"))
    keys = noise[0]
    assert len(noise) == 2 and noise[1] is None  # The `ln` run has no dropout.
    assert keys is not None and keys.dtype == torch.int64 and keys.shape == (2, 2)
    assert 0 <= int(keys.min()) and int(keys.max()) < 2**32 and len(set(keys.flatten().tolist())) == 4
    # Drawn from the first agent's generator alone: the second's stream is untouched.
    assert gens[1].get_state().equal(torch.Generator().manual_seed(4).get_state())


def test_dropout_uniforms_are_uniform_and_independent_across_units_members_and_keys() -> None:
    keys = torch.randint(0, 2**32, (4, 2), dtype=torch.int64, generator=torch.Generator().manual_seed(0))
    shape = (4, 256, 256)
    u = dropout_uniforms(keys, 0, shape)
    assert u.shape == shape and u.dtype == torch.float32
    assert float(u.min()) >= 0 and float(u.max()) < 1
    assert torch.equal(u * 65536, (u * 65536).round())  # Steps of 2⁻¹⁶.
    counts = torch.histc(u[0], 64, 0, 1)
    expected = u[0].numel() / 64
    assert float(((counts - expected) ** 2 / expected).sum()) < 110  # χ² with 63 dof: p ≈ 2e-4.
    f = (u - 0.5) * math.sqrt(12)  # Unit variance; a correlation estimate over 65,536 pairs has σ ≈ 0.004.

    def corr(a: torch.Tensor, b: torch.Tensor) -> float:
        return abs(float((a * b).mean()))

    assert corr(f[:, :, 1:], f[:, :, :-1]) < 0.02  # Neighbouring units.
    assert corr(f[:, 1:], f[:, :-1]) < 0.02  # Neighbouring rows.
    assert corr(f[0], f[1]) < 0.02 and corr(f[2], f[3]) < 0.02  # Members (twin critics).
    assert corr(f, (dropout_uniforms(keys, 256 * 256, shape) - 0.5) * math.sqrt(12)) < 0.02  # The next site.
    for col in (0, 1):
        for bit in (0, 7, 15, 16, 31):  # A key one bit apart gives an unrelated stream.
            other = keys.clone()
            other[0, col] ^= 1 << bit
            assert corr(f[0], (dropout_uniforms(other, 0, shape)[0] - 0.5) * math.sqrt(12)) < 0.02, (col, bit)


def test_dropout_uniforms_compiled_equal_eager_and_refuse_counter_overflow() -> None:
    keys = torch.randint(0, 2**32, (2, 2), dtype=torch.int64, generator=torch.Generator().manual_seed(5))

    def mask(k: torch.Tensor) -> torch.Tensor:
        return dropout_uniforms(k, 1000, (2, 8, 16)) * 2.0

    assert torch.equal(torch.compile(mask, backend="inductor", dynamic=False)(keys), mask(keys))
    with pytest.raises(ValueError, match="exceed 32 bits"):
        dropout_uniforms(keys, 2**32 - 10, (2, 8, 16))
    with pytest.raises(ValueError, match=r"dropout keys of shape \(2, 2\) for 3 members"):
        dropout_uniforms(keys, 0, (3, 8, 16))


@pytest.mark.parametrize("compiled", [False, True])
def test_the_critics_relu_has_f_relus_values_and_gradient(compiled: bool) -> None:
    x = torch.tensor([[-2.0, -0.0, 0.0, 1e-30, 3.0]]).repeat(3, 1) * torch.tensor([[1.0], [2.0], [-1.0]])
    upstream = torch.arange(15.0).view(3, 5) - 7

    def value_and_grad(f):  # noqa: ANN001, ANN202
        def loss(x: torch.Tensor) -> torch.Tensor:
            return (f(x) * upstream).sum()
        xx = x.clone().requires_grad_(True)
        out = (torch.compile(loss, backend="inductor") if compiled else loss)(xx)
        (g,) = torch.autograd.grad(out, xx)
        return out, g

    ours, ref = value_and_grad(relu), value_and_grad(F.relu)
    assert torch.equal(ours[0], ref[0]) and torch.equal(ours[1], ref[1])  # Zero gradient at 0, as torch's.


def test_feature_norm_gives_unit_norm_features_only_for_fn_members() -> None:
    critic = critic_of("fn", "none")
    f = critic.features(*inputs(4))
    norms = f.norm(dim=-1)
    assert torch.allclose(norms[:2], torch.ones_like(norms[:2]), atol=1e-5)
    assert not torch.allclose(norms[2:], torch.ones_like(norms[2:]))


def test_spectral_norm_power_iteration_finds_the_largest_singular_value() -> None:
    critic = critic_of("sn")
    for _ in range(100):
        critic.refresh()
    w = critic.body.layers[1].weight.detach()
    u, v = critic.w1_sn_u, critic.w1_sn_v
    sigma = torch.einsum("mi,mio,mo->m", u, w, v)
    assert torch.allclose(sigma, torch.linalg.matrix_norm(w, ord=2), rtol=1e-3)


def test_spectral_norm_gradient_flows_through_sigma() -> None:
    critic = critic_of("sn")
    critic.refresh()
    obs, act = inputs(2)
    w = critic.body.layers[1].weight
    (g,) = torch.autograd.grad(critic(obs, act).sum(), [w])
    # The same forward with σ held constant gives another gradient: σ's own gradient is in there.
    u, v = critic.w1_sn_u, critic.w1_sn_v
    sigma = torch.einsum("mi,mio,mo->m", u, w, v).detach()
    x = F.relu(critic.body.layers[0](torch.cat([obs, act], -1)))
    h = F.relu(torch.baddbmm(critic.body.layers[1].bias, x, w / sigma.view(-1, 1, 1)))
    (g_const,) = torch.autograd.grad(torch.baddbmm(critic.out.bias, h, critic.out.weight).sum(), [w])
    assert not torch.allclose(g, g_const)
    assert torch.allclose(critic(obs, act), torch.baddbmm(critic.out.bias, h, critic.out.weight).squeeze(-1),
                          atol=1e-5)


def test_spectral_norm_needs_two_hidden_layers() -> None:
    with pytest.raises(ConfigError, match="sac.hidden_dims.*two hidden layers"):
        ExperimentConfig(agents=("sn",), sac=SACConfig(hidden_dims=(8,)))


@pytest.mark.parametrize("form", ["clip", "tanh"])
def test_actor_log_std_is_bounded_and_member_forward_agrees(form: str) -> None:
    actor = TanhGaussianActor(2, OBS, ACT, (H, H), log_std=form)
    g = torch.Generator().manual_seed(0)
    for m in range(2):
        actor.init_member(m, g)
    with torch.no_grad():
        actor.head.bias[:, :, ACT:] = torch.tensor([5.0, -20.0])
    obs = torch.randn(2, 8, OBS)
    mean, log_std = actor(obs)
    assert log_std.max() <= 2.0 and log_std.min() >= -10.0
    for m in range(2):
        mm, ls = actor.forward_member(m, obs[m])
        assert torch.allclose(mm, mean[m], atol=1e-6) and torch.allclose(ls, log_std[m])


def test_the_policy_heads_have_their_reference_inits() -> None:
    """Mean head orthogonal with gain √2, log-std head orthogonal with gain 1, zero biases (jaxrl)."""
    actor = TanhGaussianActor(2, OBS, 3, (H, H))
    g = torch.Generator().manual_seed(1)
    for m in range(2):
        actor.init_member(m, g)
    for m in range(2):
        w = actor.head.weight[m].detach()
        assert torch.allclose(w[:, :3].T @ w[:, :3], 2 * torch.eye(3), atol=1e-5)
        assert torch.allclose(w[:, 3:].T @ w[:, 3:], torch.eye(3), atol=1e-5)
        assert not torch.allclose(w[:, :3] / math.sqrt(2), w[:, 3:])  # Two draws, not one matrix rescaled.
        assert torch.count_nonzero(actor.head.bias[m]) == 0


def test_the_two_log_std_forms() -> None:
    x = torch.tensor([-100.0, -3.0, 0.0, 0.5, 3.0, 100.0])
    assert torch.equal(bound_log_std(x, "clip"), x.clamp(LOG_STD_MIN, LOG_STD_MAX))
    squashed = bound_log_std(x, "tanh")
    assert float(squashed[2]) == pytest.approx(-4.0)  # rl_with_resets' σ at a zero head output: e⁻⁴.
    assert float(squashed[0]) == pytest.approx(LOG_STD_MIN) and float(squashed[-1]) == pytest.approx(LOG_STD_MAX)
    assert torch.all(squashed[1:] > squashed[:-1])
    assert float(squashed[3]) == pytest.approx(-10 + 6 * (1 + math.tanh(0.5)))
    # Smooth: the gradient at the bounds is small but the clip form's is exactly 0 outside them.
    y = x.clone().requires_grad_(True)
    bound_log_std(y, "tanh").sum().backward()
    assert y.grad is not None and torch.all(y.grad[1:-1] > 0) and float(y.grad[2]) == pytest.approx(6.0)
    with pytest.raises(ValueError, match="log-std form"):
        bound_log_std(x, "softplus")
    with pytest.raises(ValueError, match="log-std form"):
        TanhGaussianActor(1, OBS, ACT, (H,), log_std="softplus")


def test_sac_log_std_is_a_config_field() -> None:
    assert SACConfig().log_std == "tanh"  # The form nearer rl_with_resets' published returns (§10).
    with pytest.raises(ConfigError, match="sac.log_std"):
        ExperimentConfig(sac=SACConfig(log_std="softplus"))  # type: ignore[arg-type]
