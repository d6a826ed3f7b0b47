"""SAC's targets and losses against numbers worked out by hand, and the tanh log-prob correction."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from avtd_dist import losses


def test_entropy_backup_target_by_hand() -> None:
    # Two transitions; twin target critics at (s', a'): min is 3 for the first, 1 for the second.
    reward = torch.tensor([1.0, 2.0])
    terminated = torch.tensor([0.0, 0.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])  # [J=2, B=2]
    log_prob = torch.tensor([0.5, -1.0])
    y = losses.critic_target(reward, terminated, next_q, log_prob, torch.tensor(0.2), gamma=0.9)
    # y = r + γ (min Q̄ − α log π): 1 + 0.9·(3 − 0.1) = 3.61 ; 2 + 0.9·(1 + 0.2) = 3.08
    assert torch.allclose(y, torch.tensor([3.61, 3.08]), atol=1e-6)


def test_deterministic_backup_drops_the_entropy_term() -> None:
    reward = torch.tensor([1.0, 2.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])
    y = losses.critic_target(reward, torch.zeros(2), next_q, None, torch.tensor(0.2), gamma=0.9)
    assert torch.allclose(y, torch.tensor([1.0 + 0.9 * 3.0, 2.0 + 0.9 * 1.0]), atol=1e-6)


def test_termination_zeroes_the_bootstrap() -> None:
    reward = torch.tensor([1.0, 2.0])
    terminated = torch.tensor([1.0, 0.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])
    log_prob = torch.tensor([0.5, -1.0])
    y = losses.critic_target(reward, terminated, next_q, log_prob, torch.tensor(0.2), gamma=0.9)
    assert y[0].item() == pytest.approx(1.0)  # Terminated: the reward alone, no entropy either.
    assert y[1].item() == pytest.approx(3.08)


def test_grouped_target_broadcasts_alpha_per_agent() -> None:
    # [K=2, J=2, B=1], one α per agent ([K, 1]).
    next_q = torch.tensor([[[2.0], [3.0]], [[5.0], [4.0]]])
    y = losses.critic_target(torch.zeros(2, 1), torch.zeros(2, 1), next_q, torch.ones(2, 1),
                             torch.tensor([[0.5], [2.0]]), gamma=1.0)
    assert torch.allclose(y, torch.tensor([[2.0 - 0.5], [4.0 - 2.0]]))


def test_critic_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 4.0], [0.0, 2.0]], requires_grad=True)  # [J=2, B=2]
    target = torch.tensor([2.0, 1.0])
    loss, info = losses.critic_loss(q, target)
    # Squared errors [[1, 9], [4, 1]]: critic means 5 and 2.5, summed 7.5; mean over all 3.75.
    assert loss.item() == pytest.approx(7.5)
    assert info["critic/td_error"].item() == pytest.approx(3.75)
    assert info["critic/q"].item() == pytest.approx(7.0 / 4)
    loss.backward()
    # d/dq of mean_b (q − y)² = 2 (q − y) / B
    assert torch.allclose(q.grad, torch.tensor([[-1.0, 3.0], [-2.0, 1.0]]))


def test_actor_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 3.0], [2.0, 0.0]])
    log_prob = torch.tensor([0.5, -1.0])
    loss, info = losses.actor_loss(q, log_prob, torch.tensor(0.1))
    # α log π − min Q = [0.05 − 1, −0.1 − 0] → mean −0.525
    assert loss.item() == pytest.approx(-0.525)
    assert info["actor/entropy"].item() == pytest.approx(0.25)


def test_temperature_loss_and_gradient_by_hand() -> None:
    log_alpha = torch.tensor([math.log(0.5)], requires_grad=True)
    log_prob = torch.tensor([[0.5, -1.5]])  # Entropy estimate 0.5.
    loss, _ = losses.temperature_loss(log_alpha, log_prob, target_entropy=-1.0)
    # α (H − H̄) = 0.5 · 1.5; the entropy above target pushes log α down (gradient +0.75).
    assert loss.item() == pytest.approx(0.75)
    loss.backward()
    assert log_alpha.grad.item() == pytest.approx(0.75)


def test_polyak_update_by_hand() -> None:
    target, online = torch.zeros(3), torch.tensor([1.0, 2.0, -4.0])
    losses.polyak_update(target, online, tau=0.25)
    assert torch.allclose(target, torch.tensor([0.25, 0.5, -1.0]))


def test_tanh_gaussian_log_prob_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(64, 3, generator=g), torch.randn(64, 3, generator=g).clamp(-3, 1)
    noise = torch.randn(64, 3, generator=g)
    action, log_prob = losses.tanh_gaussian_sample(mean, log_std, noise)
    u = mean + log_std.exp() * noise
    dist = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform(cache_size=1)])
    a = dist.transforms[0](u)  # Caches u, so log_prob inverts exactly.
    assert torch.allclose(action, a)
    assert torch.allclose(log_prob, dist.log_prob(a).sum(-1), atol=1e-4)


@pytest.mark.parametrize("u", [-50.0, -20.0, -8.0, 8.0, 20.0, 50.0])
def test_tanh_correction_is_finite_and_right_for_large_pre_activations(u: float) -> None:
    # log(1 − tanh(u)²) = log 4 − 2|u| − 2 log(1 + e^{−2|u|}); in float64 that is exact here,
    # while float32 1 − tanh(u)² underflows to 0 for |u| ≳ 9 (−inf log-prob).
    mean, log_std, noise = torch.tensor([[u]]), torch.tensor([[0.0]]), torch.tensor([[0.0]])
    action, log_prob = losses.tanh_gaussian_sample(mean, log_std, noise)
    expected_corr = math.log(4.0) - 2 * abs(u) - 2 * math.log1p(math.exp(-2 * abs(u)))
    expected = -0.5 * math.log(2 * math.pi) - expected_corr
    assert torch.isfinite(log_prob).all()
    assert log_prob.item() == pytest.approx(expected, rel=1e-5)
    assert abs(action.item()) <= 1.0
    dist = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform(cache_size=1)])
    a = dist.transforms[0](mean)
    assert dist.log_prob(a).sum().item() == pytest.approx(expected, rel=1e-4)


def test_reparameterized_gradient_flows_to_mean_and_log_std() -> None:
    mean = torch.zeros(1, 2, requires_grad=True)
    log_std = torch.zeros(1, 2, requires_grad=True)
    action, log_prob = losses.tanh_gaussian_sample(mean, log_std, torch.tensor([[0.5, -1.0]]))
    (action.sum() + log_prob.sum()).backward()
    assert mean.grad is not None and torch.all(mean.grad != 0)
    assert log_std.grad is not None and torch.all(log_std.grad != 0)


def test_tanh_gaussian_node_gradcheck() -> None:
    g = torch.Generator().manual_seed(1)
    args = (torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True),
            (0.3 * torch.randn(2, 5, 3, generator=g, dtype=torch.float64)).requires_grad_(True),
            torch.randn(2, 5, 3, generator=g, dtype=torch.float64))
    assert torch.autograd.gradcheck(losses.tanh_gaussian_sample, args)


def test_temperature_gradient_is_the_temperature_loss_itself() -> None:
    # The agent steps log α with J(α) per agent (dJ/d log α = α·(H − H̄) = J): check against autograd.
    log_alpha = torch.tensor([0.3, -1.2], requires_grad=True)
    log_prob = torch.tensor([[0.5, -1.0, 2.0], [0.1, 0.2, -0.3]])
    loss, info = losses.temperature_loss(log_alpha, log_prob, target_entropy=-1.5)
    (grad,) = torch.autograd.grad(loss, log_alpha)
    assert torch.allclose(grad, info["alpha/loss"], atol=1e-7)


