"""ΔQ and the Monte-Carlo bias against hand computations, on networks whose outputs are known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from avtd_dist.agent import SACGroup
from avtd_dist.config import SACConfig
from avtd_dist.evaluation import discounted_reward_to_go, mc_bias
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch


def test_discounted_reward_to_go_by_hand() -> None:
    # γ = 0.5: Q̂ = [1 + 0.5·2 + 0.25·3, 2 + 0.5·3, 3].
    np.testing.assert_allclose(discounted_reward_to_go(np.array([1.0, 2.0, 3.0]), 0.5), [2.75, 3.5, 3.0])


def test_mc_bias_by_hand() -> None:
    rewards = [np.array([1.0, 2.0, 3.0]), np.array([4.0])]
    q = np.array([3.0, 3.0, 3.0, 5.0])
    # Q − Q̂ = [0.25, −0.5, 0, 1]; the mean over all four steps.
    assert mc_bias(q, rewards, 0.5) == pytest.approx((0.25 - 0.5 + 0 + 1) / 4)
    with pytest.raises(ValueError, match="3 Q values for 4 steps"):
        mc_bias(q[:3], rewards, 0.5)


def _known_group(policy_mean: float) -> SACGroup:
    """One agent with Q(s, a) = a + 2 (both critics) and π(s) ≈ tanh(policy_mean) (log-std at its minimum)."""
    g = SACGroup([parse_agent_spec("none")], 2, 1, SACConfig(hidden_dims=(4,)), [0])
    with torch.no_grad():
        for p in [*g.critic.parameters(), *g.actor.parameters()]:
            p.zero_()
        layer0, out = g.critic.body.layers[0], g.critic.out
        layer0.weight[:, 2, 0] = 1.0  # Input = (obs₀, obs₁, a): unit 0 carries a …
        layer0.bias[:, 0, 0] = 2.0  # … plus 2, positive for a ∈ [−1, 1], so the ReLU passes it.
        out.weight[:, 0, 0] = 1.0
        g.actor.head.bias[0, 0] = torch.tensor([policy_mean, -20.0])  # (mean, log-std → clipped to −10).
    g.target_critic.load_state_dict(g.critic.state_dict())
    return g


def test_q_gap_by_hand() -> None:
    g = _known_group(0.5)
    actions = torch.tensor([[-1.0], [0.0], [0.5], [0.1]])
    batch = Batch(torch.randn(4, 2), actions, torch.zeros(4), torch.randn(4, 2), torch.zeros(4))
    np.testing.assert_allclose(g.q_values(batch.obs, actions)[0].numpy(), (actions[:, 0] + 2).numpy(), atol=1e-6)
    # ΔQ = E[Q(s, π(s))] − E[Q(s, a_D)] = tanh(0.5) − mean(a_D); π's noise is scaled by e^−10.
    expected = math.tanh(0.5) - float(actions.mean())
    assert float(g.q_gap(batch)[0]) == pytest.approx(expected, abs=1e-3)


def test_td_error_by_hand() -> None:
    # Deterministic backup: y = r + γ(1 − d)·Q̄(s′, tanh(mean)), with Q̄ = Q at init (targets are copies).
    g = _known_group(0.0)
    g.config = SACConfig(hidden_dims=(4,), backup="deterministic", gamma=0.5)
    batch = Batch(torch.zeros(2, 2), torch.tensor([[1.0], [0.0]]), torch.tensor([1.0, 0.0]), torch.zeros(2, 2),
                  torch.tensor([0.0, 1.0]))
    # Q = [3, 2]; y = [1 + 0.5·(0 + 2), 0] = [2, 0]; errors² = [1, 4].
    assert float(g.td_error(batch)[0]) == pytest.approx(2.5, abs=1e-5)
