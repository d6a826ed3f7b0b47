"""Shrink-and-perturb (Ash & Adams, 2020), as BBF uses it (Schwarzer et al., 2023): every N env steps
θ ← λθ + (1 − λ)θ₀′ for the critic and its target, θ₀′ a fresh initialization. ``snp2000``: N = 2,000."""

from __future__ import annotations

from avtd_dist.regularizers.base import AgentControl, Regularizer, register, step_period

SHRINK = 0.5  # BBF's interpolation factor toward the fresh initialization.


@register("snp")
class ShrinkPerturb(Regularizer):
    """Interpolates the critic (and its target) toward a fresh initialization every N env steps.

    The actor, the temperature and the optimizer moments stay: only the critic's parameters move
    back toward their initial distribution, keeping a fraction λ of what they learned.
    """

    shrink = SHRINK

    counts_steps = True

    def __init__(self, arg: float | None) -> None:
        self.every = step_period(arg, "shrink-and-perturb")

    def after_env_step(self, agent: AgentControl, step: int) -> str | None:
        if step % self.every:
            return None
        agent.shrink_perturb(self.shrink)
        return "shrink_perturb"
