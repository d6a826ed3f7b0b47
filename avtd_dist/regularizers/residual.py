"""``res``: a residual critic of pre-LayerNorm MLP blocks (BRO, Nauman et al. 2024; SimBa, Lee et al. 2024).

x₀ = W_in (s ⊕ a); each block adds x ← x + W₂ ReLU(W₁ LN(x)); the feature is LN(x) before the
output layer. The blocks' LayerNorms are the architecture's own (learned scale and bias); the
other tokens' hooks still apply: at each block's pre-activation (before its ReLU) and to the
hidden weight matrices (W_in, then each block's W₁ and W₂; weight decay covers them all).
"""

from __future__ import annotations

import typing
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from avtd_dist.networks import HIDDEN_GAIN, Body, EnsembleLinear, Hooks, register_body
from avtd_dist.regularizers.base import Regularizer, Site, WeightSite, register
from avtd_dist.regularizers.paper import LN_EPS


@register_body("res")
class ResidualBody(Body):
    """One block per hidden layer after the first, at the width of the hidden layers (all equal):
    with (256, 256), an input projection and one block."""

    inner: Sequence[EnsembleLinear]  # nn.ModuleLists (typed for the checker).
    outer: Sequence[EnsembleLinear]

    def __init__(self, members: int, in_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        width, blocks = hidden[0], max(1, len(hidden) - 1)
        self.embed = EnsembleLinear(members, in_dim, width)
        self.inner = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(members, width, width) for _ in range(blocks)))
        self.outer = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(members, width, width) for _ in range(blocks)))
        self.norm_scale = nn.Parameter(torch.ones(blocks + 1, members, 1, width))
        self.norm_bias = nn.Parameter(torch.zeros(blocks + 1, members, 1, width))
        self.sites = tuple(Site(i, blocks, width) for i in range(blocks))
        n = 1 + 2 * blocks
        self.weight_sites = tuple(WeightSite(j, n, in_dim if j == 0 else width, width) for j in range(n))
        self.feature_dim = width

    def weights(self) -> list[nn.Parameter]:
        out = [self.embed.weight]
        for inner, outer in zip(self.inner, self.outer):
            out += [inner.weight, outer.weight]
        return out

    def init_member(self, m: int, generator: torch.Generator) -> None:
        self.embed.init_member(m, 1.0, generator)  # A linear projection: no ReLU follows it.
        for inner, outer in zip(self.inner, self.outer):
            inner.init_member(m, HIDDEN_GAIN, generator)
            outer.init_member(m, 1.0, generator)
        with torch.no_grad():
            self.norm_scale[:, m].fill_(1.0)
            self.norm_bias[:, m].zero_()

    def _norm(self, k: int, x: torch.Tensor, rows: slice) -> torch.Tensor:
        scale, bias = self.norm_scale[k, rows], self.norm_bias[k, rows]
        return torch.addcmul(bias, F.layer_norm(x, x.shape[-1:], eps=LN_EPS), scale)

    def forward(self, x: torch.Tensor, hooks: Hooks) -> torch.Tensor:
        rows = hooks.rows
        x = self.embed(x, hooks.weight(0, self.embed.weight[rows]), rows)
        for b, (inner, outer) in enumerate(zip(self.inner, self.outer)):
            y = hooks.activate(b, inner(self._norm(b, x, rows), hooks.weight(1 + 2 * b, inner.weight[rows]), rows))
            x = x + outer(y, hooks.weight(2 + 2 * b, outer.weight[rows]), rows)
        return self._norm(len(self.inner), x, rows)


@register("res")
class Residual(Regularizer):
    """The residual critic body (`ResidualBody`) instead of the MLP."""

    architecture = "res"

    def check(self, hidden_dims: tuple[int, ...]) -> str | None:
        if len(set(hidden_dims)) != 1:
            return f"the residual critic needs equal hidden sizes; got {hidden_dims}"
        return None
