"""The paper's regularizers (Appendix "Implementation Details"), written through the plug-in API.

torch is imported inside the hooks: parsing an agent spec (a config check, the CLI's bad-input path)
needs the tokens, not torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

from avtd_dist.regularizers.base import AgentControl, Regularizer, Site, SpecError, WeightSite, register, step_period

LN_EPS = 1e-5  # torch's LayerNorm default.
FN_EPS = 1e-6  # Feature norm's floor: a dead (all-zero) feature gives Q = 0, not NaN.
DEFAULT_WD, DEFAULT_DO, DEFAULT_DROQ = 0.01, 0.03, 0.01
# Dropout noise comes in steps of 2⁻¹⁶ (networks.dropout_uniforms): rates outside these bounds would
# keep or drop every unit.
MIN_DROPOUT, MAX_DROPOUT = 2.0**-16, 1.0 - 2.0**-16


@register("none")
class NoRegularizer(Regularizer):
    """The plain SAC critic."""


@register("ln")
class LayerNorm(Regularizer):
    """LayerNorm right before each ReLU, with a learned scale and bias."""

    order = 20

    def site_parameters(self, site: Site) -> Mapping[str, float]:
        return {"ln_scale": 1.0, "ln_bias": 0.0}

    def pre_activation(self, h: torch.Tensor, site: Site, params: Mapping[str, torch.Tensor],
                       noise: torch.Tensor | None) -> torch.Tensor:
        import torch
        import torch.nn.functional as F

        return torch.addcmul(params["ln_bias"], F.layer_norm(h, h.shape[-1:], eps=LN_EPS), params["ln_scale"])


@register("wd")
class WeightDecay(Regularizer):
    """AdamW decoupled weight decay (0.01 by default) on the hidden weight matrices only."""

    def __init__(self, arg: float | None) -> None:
        coef = DEFAULT_WD if arg is None else arg
        if not coef >= 0:
            raise SpecError(f"weight decay must be ≥ 0; got {coef}")
        self.weight_decay = coef


def keep_mask(noise: torch.Tensor, rate: float) -> torch.Tensor:
    """Inverted dropout from uniform noise on [0, 1): 1/(1 − rate) where noise ≥ rate, else 0.

    ⌊noise + 1 − rate⌋ is 1 exactly where noise ≥ rate (the sum stays below 2): the same mask as
    a comparison, without a bool tensor, whose stores inductor's CPU code makes slow.
    """
    import torch
    return torch.floor(noise + (1.0 - rate)) * (1.0 / (1.0 - rate))


@register("do")
class Dropout(Regularizer):
    """Dropout before the ReLU (before LayerNorm where both are used); rate 0.03 by default.

    Active in the target computation and in the critic pass of the actor loss too (DroQ).
    """

    order = 10

    def __init__(self, arg: float | None) -> None:
        rate = self.default_rate() if arg is None else arg
        if not MIN_DROPOUT <= rate <= MAX_DROPOUT:
            raise SpecError(f"dropout rate must be between 2^-16 and 1 - 2^-16 (the noise's resolution: "
                            f"{MIN_DROPOUT:.3g} to {MAX_DROPOUT}); got {rate}")
        self.dropout = rate

    def default_rate(self) -> float:
        return DEFAULT_DO

    def pre_activation(self, h: torch.Tensor, site: Site, params: Mapping[str, torch.Tensor],
                       noise: torch.Tensor | None) -> torch.Tensor:
        return h if noise is None else h * keep_mask(noise, self.dropout)


@register("droq")
class DroQ(Dropout):
    """DroQ (Hiraoka et al., 2021): dropout then LayerNorm before each ReLU; rate 0.01 by default."""

    def __init__(self, arg: float | None) -> None:
        super().__init__(arg)
        self._ln = LayerNorm(None)

    def default_rate(self) -> float:
        return DEFAULT_DROQ

    def site_parameters(self, site: Site) -> Mapping[str, float]:
        return self._ln.site_parameters(site)

    def pre_activation(self, h: torch.Tensor, site: Site, params: Mapping[str, torch.Tensor],
                       noise: torch.Tensor | None) -> torch.Tensor:
        return self._ln.pre_activation(super().pre_activation(h, site, params, noise), site, params, None)


@register("sn")
class SpectralNorm(Regularizer):
    """Spectral normalization of the penultimate hidden→hidden matrix only: W/σ with σ = uᵀWv,
    one power-iteration step per update, gradients through σ (Gogianu et al., 2021)."""

    @staticmethod
    def _applies(site: WeightSite) -> bool:
        return site.index == site.count - 1 and site.index >= 1

    def check(self, hidden_dims: tuple[int, ...]) -> str | None:
        if len(hidden_dims) < 2:
            return "spectral norm normalizes the hidden→hidden matrix and needs two hidden layers"
        return None

    def touches_weight(self, site: WeightSite) -> bool:
        return self._applies(site)

    def weight_buffers(self, site: WeightSite) -> Mapping[str, int]:
        return {"sn_u": site.fan_in, "sn_v": site.fan_out} if self._applies(site) else {}

    def init_buffers(self, site: WeightSite, buffers: Mapping[str, torch.Tensor], generator: torch.Generator) -> None:
        import torch
        import torch.nn.functional as F
        for name in ("sn_u", "sn_v"):
            b = buffers[name]
            b.copy_(F.normalize(torch.randn(b.shape, generator=generator, dtype=b.dtype), dim=0))

    def weight(self, w: torch.Tensor, site: WeightSite, buffers: Mapping[str, torch.Tensor]) -> torch.Tensor:
        import torch
        sigma = torch.einsum("mi,mio,mo->m", buffers["sn_u"], w, buffers["sn_v"])
        return w / sigma.view(-1, 1, 1)

    def refresh(self, w: torch.Tensor, site: WeightSite, buffers: Mapping[str, torch.Tensor]) -> None:
        import torch
        import torch.nn.functional as F
        u, v = buffers["sn_u"], buffers["sn_v"]
        u.copy_(F.normalize(torch.bmm(w, v.unsqueeze(-1)).squeeze(-1), dim=-1))
        v.copy_(F.normalize(torch.bmm(u.unsqueeze(1), w).squeeze(1), dim=-1))


@register("fn")
class FeatureNorm(Regularizer):
    """Feature normalization before the last layer: Q = wᵀ f / ‖f‖₂, with no output bias."""

    output_bias = False

    def features(self, f: torch.Tensor) -> torch.Tensor:
        return f / f.norm(dim=-1, keepdim=True).clamp_min(FN_EPS)


@register("reset")
class Reset(Regularizer):
    """Every N env steps re-initialize actor, critics, targets, temperature and every optimizer
    state (Nikishin et al., 2022); the replay buffer stays. ``reset100k``: N = 100,000."""

    counts_steps = True

    def __init__(self, arg: float | None) -> None:
        self.every = step_period(arg, "reset")

    def after_env_step(self, agent: AgentControl, step: int) -> str | None:
        if step % self.every:
            return None
        agent.reset()
        return "reset"
