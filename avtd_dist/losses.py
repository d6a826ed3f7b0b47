"""SAC's losses and the TD quantities, as pure functions over tensors (Haarnoja et al., 2018).

These are what trains: the update differentiates them with autograd. Every loss returns
``(loss, info)``; the loss is summed over the agents of a group (their parameters are disjoint, so
each agent's gradient is its own loss's), and info holds per-agent [K] tensors with stable names.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_2 = math.log(2.0)


def tanh_gaussian_sample(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor,
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(μ + σ·ε) and log π(a|s), summed over the action dimension (reparameterized).

    The change of variables subtracts Σ log(1 − tanh(u)²), computed stably as
    2·(log 2 − u − softplus(−2u)) (SAC paper, Appendix C, eq. 21).
    """
    u = mean + log_std.exp() * noise
    gauss = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    correction = 2.0 * (LOG_2 - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (gauss - correction).sum(-1)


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
    per_critic = (q - target.unsqueeze(-2)).pow(2).mean(dim=-1)
    loss = per_critic.sum()
    per_critic = per_critic.detach()
    return loss, {"critic/loss": per_critic.sum(dim=-1), "critic/td_error": per_critic.mean(dim=-1),
                  "critic/q": q.detach().mean(dim=(-1, -2))}


def actor_loss(q: torch.Tensor, log_prob: torch.Tensor, alpha: torch.Tensor,
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """J_π = E_s[α·log π(a|s) − min_j Q_j(s, a)], a ~ π(·|s) (SAC paper, eq. 12).

    Args:
        q: [..., J, B] critics at the sampled actions; log_prob: [..., B]; alpha: [..., 1] (no gradient).
    """
    per_agent = (alpha * log_prob - q.amin(dim=-2)).mean(dim=-1)
    return per_agent.sum(), {"actor/loss": per_agent.detach(), "actor/entropy": -log_prob.detach().mean(dim=-1)}


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float,
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """J(α) = E[α·(−log π(a|s) − H̄)] with α = exp(log α) (jaxrl's temperature loss).

    Args:
        log_alpha: [K]; log_prob: [K, B] (treated as a constant).
    """
    alpha = log_alpha.exp()
    per_agent = alpha * (-log_prob.detach().mean(dim=-1) - target_entropy)
    return per_agent.sum(), {"alpha/value": alpha.detach(), "alpha/loss": per_agent.detach()}


@torch.no_grad()
def polyak_update(target: torch.Tensor, online: torch.Tensor, tau: float) -> None:
    """θ̄ ← (1 − τ)·θ̄ + τ·θ (one flat tensor each)."""
    target.lerp_(online, tau)
