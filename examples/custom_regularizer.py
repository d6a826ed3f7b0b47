"""A user's critic regularizer in a page: RMS normalization before each ReLU, registered as ``mynorm``.

    avtd-dist train --plugins examples/custom_regularizer.py --agents ln mynorm --steps 3000

The hook is plain torch: autograd differentiates it, torch.compile fuses it, and AVTD selects
among ``mynorm`` and the built-ins by validation TD error like any other agent. The config carries
``--plugins``, so Ray actors and ``avtd-dist serve`` import this file too.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from avtd_dist.regularizers import Regularizer, Site, register


@register("mynorm")
class RMSNorm(Regularizer):
    """h ← g ⊙ h / rms(h) before each ReLU (Zhang & Sennrich, 2019), with a learned gain g (init 1).

    ``mynorm`` takes an optional number: the epsilon inside the root (default 1e-6).
    """

    order = 20  # Where LayerNorm sits: after dropout, before the ReLU.

    def __init__(self, arg: float | None) -> None:
        self.eps = 1e-6 if arg is None else arg

    def site_parameters(self, site: Site) -> Mapping[str, float]:
        return {"rms_gain": 1.0}  # One learned vector per hidden layer and critic, initialized to 1.

    def pre_activation(self, h: torch.Tensor, site: Site, params: Mapping[str, torch.Tensor],
                       noise: torch.Tensor | None) -> torch.Tensor:
        rms = h.pow(2).mean(dim=-1, keepdim=True).add(self.eps).sqrt()
        return params["rms_gain"] * h / rms
