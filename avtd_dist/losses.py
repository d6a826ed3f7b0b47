"""SAC's losses and the TD quantities, as pure functions over tensors (Haarnoja et al., 2018)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from avtd_dist.nograd import no_grad

LOG_2 = math.log(2.0)


def _tanh_gaussian(u: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """tanh(u) and log π from the pre-activation u = μ + σ·ε (eq. 21's stable correction)."""
    gauss = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    correction = 2.0 * (LOG_2 - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (gauss - correction).sum(-1)


def tanh_gaussian_forward(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor,
                          ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...]]:
    """`tanh_gaussian_sample` without autograd, and what `tanh_gaussian_backward` needs."""
    std = log_std.exp()
    a, log_prob = _tanh_gaussian(torch.addcmul(mean, std, noise), log_std, noise)
    return a, log_prob, (a, std, noise)


def tanh_gaussian_backward(saved: tuple[torch.Tensor, ...], grad_a: torch.Tensor, grad_logp: torch.Tensor,
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """d/dμ and d/d log σ of a `tanh_gaussian_forward` from dL/da and dL/d log π, written out.

    With u = μ + σ·ε, a = tanh(u) and log π = Σ [−ε²/2 − log σ − log(2π)/2 − 2(log 2 − u − softplus(−2u))]:
    ∂a/∂u = 1 − a², ∂ log π/∂u = 2a (the correction's derivative is −2 tanh u), ∂u/∂μ = 1,
    ∂u/∂ log σ = σ·ε, and ∂ log π/∂ log σ has the extra −1 of the Gaussian's normalizer.
    """
    a, std, noise = saved
    gl = grad_logp.unsqueeze(-1)
    grad_u = grad_a * (1.0 - a * a) + 2.0 * gl * a
    return grad_u, grad_u * std * noise - gl


class _TanhGaussian(torch.autograd.Function):
    """`tanh_gaussian_forward` and `tanh_gaussian_backward` as one autograd node (not fifteen)."""

    @staticmethod
    def forward(ctx, mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor):  # noqa: ANN001, ANN205
        a, log_prob, saved = tanh_gaussian_forward(mean, log_std, noise)
        ctx.save_for_backward(*saved)
        return a, log_prob

    @staticmethod
    def backward(ctx, grad_a: torch.Tensor, grad_logp: torch.Tensor):  # noqa: ANN001, ANN205
        # Autograd passes zeros for an output that got no gradient.
        return (*tanh_gaussian_backward(ctx.saved_tensors, grad_a, grad_logp), None)


def tanh_gaussian_sample(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor,
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(μ + σ·ε) and log π(a|s), summed over the action dimension.

    The change of variables subtracts Σ log(1 − tanh(u)²), computed stably as
    2·(log 2 − u − softplus(−2u)) (SAC paper, Appendix C, eq. 21).
    """
    if not torch.is_grad_enabled():
        return tanh_gaussian_forward(mean, log_std, noise)[:2]
    return _TanhGaussian.apply(mean, log_std, noise)


def tanh_gaussian_sample_reference(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor,
                                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The same formula op by op under autograd (the reference the tests hold the node to)."""
    return _tanh_gaussian(mean + log_std.exp() * noise, log_std, noise)


def critic_target(reward: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor,
                  next_log_prob: torch.Tensor | None, alpha: torch.Tensor, gamma: float) -> torch.Tensor:
    """y = r + γ·(1 − terminated)·(min_j Q̄_j(s′, a′) − α·log π(a′|s′)).

    Args:
        reward, terminated: [..., B]; only termination (not time-limit truncation) zeroes the bootstrap.
        next_q: [..., J, B], the target critics at (s′, a′).
        next_log_prob: [..., B], or None for the deterministic backup (no entropy term).
        alpha: temperature, broadcastable to [..., B].
    """
    v = next_q.amin(dim=-2)
    if next_log_prob is not None:
        v = v - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * v


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """J_Q = Σ_j E[(Q_j(s, a) − y)²], the sum over the twin critics of their mean squared TD error.

    Args:
        q: [..., J, B] current critics; target: [..., B] (no gradient).

    Returns:
        (loss summed over agents, info); info's ``critic/td_error`` is the per-agent mean over
        critics and batch of the squared TD error, [...].
    """
    sq = (q - target.unsqueeze(-2)).pow(2)
    per_agent = sq.mean(dim=-1).sum(dim=-1)
    return per_agent.sum(), _critic_info(q, sq)


@no_grad
def _critic_info(q: torch.Tensor, sq: torch.Tensor) -> dict[str, torch.Tensor]:
    per_critic = sq.mean(dim=-1)  # The loss sums it over the critics, the TD error averages it.
    return {"critic/loss": per_critic.sum(dim=-1), "critic/td_error": per_critic.mean(dim=-1),
            "critic/q": q.mean(dim=(-1, -2))}


def actor_loss(q: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor,
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """J_π = E_s[α·log π(a|s) − min_j Q_j(s, a)], a ~ π(·|s) (SAC paper, eq. 12).

    Args:
        q: [..., J, B] critics at the sampled actions; log_prob: [..., B]; alpha: [..., 1].
    """
    per_agent = (alpha * log_prob - q.min(dim=-2).values).mean(dim=-1)
    return per_agent.sum(), _actor_info(per_agent, log_prob)


def _actor_info(per_agent: torch.Tensor, log_prob: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"actor/loss": per_agent.detach(), "actor/entropy": -log_prob.detach().mean(dim=-1)}


@no_grad
def critic_loss_grad(q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """dJ_Q/dQ in closed form, 2·(Q − y)/B, with `critic_loss`'s info (no autograd graph for the loss).

    The update back-propagates this through the critics directly; the tests hold it to autograd
    over `critic_loss`.
    """
    diff = q - target.unsqueeze(-2)
    info = _critic_info(q, diff.pow(2))
    return diff.mul_(2.0 / q.shape[-1]), info


@no_grad
def actor_loss_grads(q: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor,
                     ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """dJ_π/dQ and dJ_π/d log π in closed form, with `actor_loss`'s info.

    J_π = mean_b(α·log π − min_j Q_j): −1/B on the smaller critic, 0 on the other; α/B on log π.
    """
    low = q.min(dim=-2, keepdim=True)
    b = q.shape[-1]
    grad_q = torch.zeros_like(q).scatter_(-2, low.indices, -1.0 / b)
    per_agent = (alpha * log_prob - low.values.squeeze(-2)).mean(dim=-1)
    return grad_q, (alpha / b).expand_as(log_prob), _actor_info(per_agent, log_prob)


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float,
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """J(α) = E[α·(−log π(a|s) − H̄)] with α = exp(log α) (jaxrl's temperature loss)."""
    return temperature_loss_of_entropy(log_alpha, -log_prob.detach().mean(dim=-1), target_entropy)


def temperature_loss_of_entropy(log_alpha: torch.Tensor, entropy: torch.Tensor, target_entropy: float,
                                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """`temperature_loss` from the entropy estimate −mean log π (shaped as log α) the actor step already has."""
    alpha = log_alpha.exp()
    per_agent = alpha * (entropy - target_entropy)
    return per_agent.sum(), {"alpha/value": alpha.detach(), "alpha/loss": per_agent.detach()}


@no_grad
def polyak_update(target: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """θ̄ ← (1 − τ)·θ̄ + τ·θ."""
    torch._foreach_lerp_(target, online, tau)
