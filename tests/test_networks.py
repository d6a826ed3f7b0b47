"""Where LN, DO, SN and FN sit in the critic and what each does; the init; the actor's head."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from avtd_dist.networks import LOG_STD_MAX, LOG_STD_MIN, EnsembleCritic, TanhGaussianActor
from avtd_dist.specs import parse_agent_spec


def make_critic(specs: list[str], hidden: tuple[int, ...] = (16, 16), obs_dim: int = 3, act_dim: int = 2,
                seed: int = 0) -> EnsembleCritic:
    critic = EnsembleCritic([parse_agent_spec(s) for s in specs], obs_dim, act_dim, hidden)
    g = torch.Generator().manual_seed(seed)
    for m in range(critic.members):
        critic.init_member(m, g)
    return critic


def inputs(members: int, batch: int = 32, obs_dim: int = 3, act_dim: int = 2, seed: int = 1):  # noqa: ANN201
    g = torch.Generator().manual_seed(seed)
    return torch.randn(members, batch, obs_dim, generator=g), torch.rand(members, batch, act_dim, generator=g) * 2 - 1


def test_orthogonal_init_with_gain_sqrt2_and_zero_bias() -> None:
    critic = make_critic(["none"], hidden=(16, 16))
    for layer in critic.hidden:
        for m in range(critic.members):
            w = layer.weight[m]  # [in, out]
            small = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
            assert torch.allclose(small, 2.0 * torch.eye(small.shape[0]), atol=1e-5)
        assert torch.count_nonzero(layer.bias) == 0
    # The two twin critics of one agent are initialized independently.
    assert not torch.allclose(critic.hidden[0].weight[0], critic.hidden[0].weight[1])


def test_a_spec_without_ln_has_no_ln_parameters() -> None:
    names = [n for n, _ in make_critic(["none", "wd0.01", "do0.1", "sn", "fn"]).named_parameters()]
    assert not any(n.startswith("ln_") for n in names), names
    ln_names = [n for n, _ in make_critic(["ln"]).named_parameters()]
    assert sum(n.startswith("ln_scale") for n in ln_names) == 2 and sum(n.startswith("ln_bias") for n in ln_names) == 2


def _manual_layer_norm(h: torch.Tensor) -> torch.Tensor:
    mu = h.mean(-1, keepdim=True)
    var = ((h - mu) ** 2).mean(-1, keepdim=True)
    return (h - mu) / torch.sqrt(var + 1e-5)


def test_layer_norm_sits_before_each_relu_with_learned_scale_and_bias() -> None:
    critic = make_critic(["ln"], hidden=(8,))
    with torch.no_grad():
        critic.ln_scale[0].fill_(2.0)
        critic.ln_bias[0].fill_(0.5)
    obs, act = inputs(critic.members)
    h = torch.cat([obs, act], -1) @ critic.hidden[0].weight + critic.hidden[0].bias
    normed = _manual_layer_norm(h)
    # Before scale and bias, LN's output has zero mean and unit variance per row.
    assert torch.allclose(normed.mean(-1), torch.zeros(()), atol=1e-5)
    assert torch.allclose(normed.pow(2).mean(-1), torch.ones(()), atol=1e-3)
    expected = F.relu(2.0 * normed + 0.5)
    assert torch.allclose(critic.features(obs, act), expected, atol=1e-5)


def test_mixed_critic_applies_ln_only_to_its_members() -> None:
    critic = make_critic(["ln", "none"], hidden=(8,))
    obs, act = inputs(critic.members)
    h = torch.cat([obs, act], -1) @ critic.hidden[0].weight + critic.hidden[0].bias
    f = critic.features(obs, act)
    assert torch.allclose(f[:2], F.relu(_manual_layer_norm(h[:2])), atol=1e-5)
    assert torch.allclose(f[2:], F.relu(h[2:]), atol=1e-6)


def test_dropout_sits_before_layer_norm_and_is_inverted() -> None:
    # With every hidden pre-activation equal to the same c > 0, Linear → Dropout → LN → ReLU
    # gives 0 on dropped units and exactly sqrt(n_dropped / n_kept) on kept ones; had LN come
    # first, LN of a constant row would be 0 everywhere.
    critic = make_critic(["droq0.5"], hidden=(16,))
    with torch.no_grad():
        critic.hidden[0].weight.fill_(1.0)
    obs, act = inputs(critic.members, batch=200)
    obs, act = obs.abs() + 1.0, act.abs() + 1.0  # c = Σ inputs ≥ 5, so LN's ε is negligible.
    gens = [torch.Generator().manual_seed(3)]
    f = critic.features(obs, act, gens)
    kept = (f > 0).sum(-1)  # [M, B]
    frac = kept.float().mean().item() / 16
    assert 0.4 < frac < 0.6, frac  # Rate 0.5.
    for m in range(f.shape[0]):
        for b in range(f.shape[1]):
            k = int(kept[m, b])
            if 0 < k < 16:
                vals = f[m, b][f[m, b] > 0]
                assert torch.allclose(vals, torch.full_like(vals, math.sqrt((16 - k) / k)), rtol=1e-3)
    # Without generators dropout is off: every unit sees the same constant, and LN maps it to 0.
    assert torch.count_nonzero(critic.features(obs, act, None)) == 0


def test_dropout_only_scales_kept_units_by_one_over_keep_prob() -> None:
    critic = make_critic(["do0.25"], hidden=(32,))
    obs, act = inputs(critic.members, batch=64)
    plain = critic.features(obs, act, None)
    dropped = critic.features(obs, act, [torch.Generator().manual_seed(0)])
    live = plain > 0
    ratio = dropped[live] / plain[live]
    is_zero, is_kept = ratio.abs() < 1e-6, (ratio - 1 / 0.75).abs() < 1e-4
    assert bool((is_zero | is_kept).all())
    assert 0.15 < is_zero.float().mean().item() < 0.35
    # The same generator state draws the same masks (a fused group reproduces separate agents).
    again = critic.features(obs, act, [torch.Generator().manual_seed(0)])
    assert torch.equal(dropped, again)


def test_feature_norm_gives_unit_norm_features_only_for_fn_members() -> None:
    critic = make_critic(["fn", "none"])
    obs, act = inputs(critic.members)
    f = critic.features(obs, act)
    norms = f.norm(dim=-1)
    assert torch.allclose(norms[:2], torch.ones(()), atol=1e-5)
    assert not torch.allclose(norms[2:], torch.ones(()), atol=1e-2)
    # Q = wᵀ f / ‖f‖ + b: the last layer reads the normalized feature.
    q = critic(obs, act)
    assert torch.allclose(q, (f @ critic.out.weight + critic.out.bias).squeeze(-1), atol=1e-5)


def test_spectral_norm_power_iteration_finds_the_largest_singular_value() -> None:
    critic = make_critic(["sn", "none"], hidden=(16, 24))
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():  # A matrix with distinct singular values (orthogonal init has them all equal).
        critic.hidden[1].weight.copy_(torch.randn(critic.members, 16, 24, generator=g))
    for _ in range(200):
        critic.power_iteration()
    w = critic.hidden[1].weight
    true_sigma = torch.linalg.matrix_norm(w, ord=2)
    assert torch.allclose(critic.sigma(), true_sigma, rtol=1e-3)
    normalized = w[:2] / critic.sigma()[:2].view(-1, 1, 1)
    assert torch.allclose(torch.linalg.matrix_norm(normalized, ord=2), torch.ones(()), atol=2e-3)
    # The forward pass uses W/σ in the penultimate layer only, for SN members only.
    obs, act = inputs(critic.members)
    x = F.relu(torch.cat([obs, act], -1) @ critic.hidden[0].weight + critic.hidden[0].bias)
    sigma = torch.where(critic.sn_mask, critic.sigma(), torch.ones(critic.members))
    expected = F.relu(x @ (w / sigma.view(-1, 1, 1)) + critic.hidden[1].bias)
    assert torch.allclose(critic.features(obs, act), expected, atol=1e-5)


def test_spectral_norm_gradient_flows_through_sigma() -> None:
    critic = make_critic(["sn"], hidden=(8, 8))
    obs, act = inputs(critic.members)
    critic(obs, act).sum().backward()
    g = critic.hidden[1].weight.grad
    assert g is not None
    # Scaling W leaves W/σ unchanged, so the gradient is orthogonal to W (d/dc f(cW/σ(cW)) = 0).
    w = critic.hidden[1].weight.detach()
    assert abs(float((g * w).sum())) < 1e-4 * float(g.norm() * w.norm()) + 1e-6


def test_actor_log_std_is_clipped_and_member_forward_agrees() -> None:
    actor = TanhGaussianActor(2, 3, 2, (16, 16))
    g = torch.Generator().manual_seed(0)
    for m in range(2):
        actor.init_member(m, g)
    obs = torch.randn(2, 10, 3, generator=g) * 100.0
    mean, log_std = actor(obs)
    assert mean.shape == (2, 10, 2)
    assert float(log_std.detach().min()) >= LOG_STD_MIN and float(log_std.detach().max()) <= LOG_STD_MAX
    for m in range(2):
        mm, ls = actor.forward_member(m, obs[m])
        assert torch.allclose(mm, mean[m], atol=1e-4) and torch.allclose(ls, log_std[m], atol=1e-4)


def test_spectral_norm_needs_two_hidden_layers() -> None:
    with pytest.raises(ValueError):
        EnsembleCritic([parse_agent_spec("sn")], 3, 2, (8,))


def test_actor_node_matches_the_layer_by_layer_actor_with_gradients() -> None:
    actor = TanhGaussianActor(3, 4, 2, (16, 16))
    g = torch.Generator().manual_seed(0)
    for m in range(3):
        actor.init_member(m, g)
    obs = torch.randn(3, 9, 4, generator=g) * 3.0  # Large enough that some log σ clip.
    w = torch.randn(3, 9, 4, generator=g)
    params = list(actor.parameters())
    mean, log_std = actor(obs)
    mean_ref, log_std_ref = actor.reference_forward(obs)
    assert torch.allclose(mean, mean_ref, atol=1e-6) and torch.allclose(log_std, log_std_ref, atol=1e-6)
    grads = torch.autograd.grad((torch.cat([mean, log_std], -1) * w).sum(), params)
    grads_ref = torch.autograd.grad((torch.cat([mean_ref, log_std_ref], -1) * w).sum(), params)
    for (name, _), x, y in zip(actor.named_parameters(), grads, grads_ref, strict=True):
        assert torch.allclose(x, y, atol=1e-5, rtol=1e-4), name
        assert torch.count_nonzero(x) > 0, name


@pytest.mark.parametrize("spec", ["ln", "sn", "fn+do0.1"])
def test_the_kept_parameter_lists_follow_deepcopy_assign_and_to(spec: str) -> None:
    """The networks read their parameters from plain lists (`_refresh`): a copy must read its own,
    and a network whose parameters were replaced must read the new ones."""
    import copy

    torch.manual_seed(0)
    critic = make_critic([spec], obs_dim=5)
    actor = TanhGaussianActor(1, 5, 2, [16, 16])
    actor.init_member(0, torch.Generator().manual_seed(1))
    obs, act = torch.randn(2, 8, 5), torch.randn(2, 8, 2)
    target = copy.deepcopy(critic)
    assert all(a is b for a, b in zip(target._hidden_weights, (layer.weight for layer in target.hidden)))
    with torch.no_grad():
        critic.hidden[0].weight.add_(torch.randn_like(critic.hidden[0].weight))  # Moves the online critic only.
        assert torch.allclose(target.run(obs, act)[0], target.reference_forward(obs, act), atol=1e-5)
        assert not torch.allclose(target.run(obs, act)[0], critic.run(obs, act)[0], atol=1e-3)
        # assign=True puts new parameter objects in place.
        fresh = {k: v + 0.1 * torch.randn_like(v) for k, v in critic.state_dict().items()}
        critic.load_state_dict(fresh, strict=False, assign=True)
        assert critic.hidden[0].weight is not target.hidden[0].weight
        assert torch.allclose(critic.run(obs, act)[0], critic.reference_forward(obs, act), atol=1e-5)
        actor.load_state_dict({k: torch.randn_like(v) for k, v in actor.state_dict().items()}, assign=True)
        actor = actor.to(torch.float64).to(torch.float32)
        mean, log_std = actor.run(obs[:1])
        ref_mean, ref_log_std = actor.reference_forward(obs[:1])
        assert torch.allclose(mean, ref_mean, atol=1e-5) and torch.allclose(log_std, ref_log_std, atol=1e-5)
