"""``res``: the residual critic body (`networks.ResidualBody`: pre-LayerNorm MLP blocks, as BRO,
Nauman et al. 2024, and SimBa, Lee et al. 2024) in place of the MLP."""

from __future__ import annotations

from avtd_dist.regularizers.base import Regularizer, register


@register("res")
class Residual(Regularizer):
    """The residual critic body (`ResidualBody`) instead of the MLP."""

    architecture = "res"

    def check(self, hidden_dims: tuple[int, ...]) -> str | None:
        if len(set(hidden_dims)) != 1:
            return f"the residual critic needs equal hidden sizes; got {hidden_dims}"
        return None
