"""Adam / AdamW over ensemble parameters, with a step count and a weight decay per member.

torch's Adam keeps one step count per tensor, so resetting one member of a stacked tensor would
leave its bias correction wrong. Here every parameter's leading dimension is the member index;
`reset_member(m)` zeroes that member's moments and step. With equal steps the arithmetic is
torch.optim.AdamW's, term for term (decay first, then the Adam update).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch


class EnsembleAdam:
    """Adam with decoupled weight decay (AdamW) for parameters stacked along dimension 0.

    Args:
        params: the parameters; each has the members along its first dimension.
        members: how many members the leading dimension holds.
        lr, betas, eps: as torch.optim.Adam.
        weight_decay: per-parameter per-member coefficients (broadcastable to the parameter), by
            index into ``params``; parameters not named get none.
    """

    def __init__(self, params: Sequence[torch.nn.Parameter], members: int, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 weight_decay: Mapping[int, torch.Tensor] | None = None) -> None:
        self.params = list(params)
        for p in self.params:
            if p.shape[0] != members:
                raise ValueError(f"parameter of shape {tuple(p.shape)} lacks {members} leading members")
        self.members, self.lr, self.betas, self.eps = members, lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = torch.zeros(members, dtype=torch.float64)
        # Decay multipliers 1 − lr·λ, kept per decayed parameter (AdamW, Loshchilov & Hutter).
        self.decay = {i: (1.0 - lr * wd).to(self.params[i].device) for i, wd in (weight_decay or {}).items()}

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        params = [p for p in self.params if p.grad is not None]
        if len(params) != len(self.params):
            raise RuntimeError("EnsembleAdam.step: every parameter needs a gradient")
        grads = [p.grad for p in self.params]
        b1, b2 = self.betas
        self.steps += 1
        for i, mult in self.decay.items():
            self.params[i].mul_(mult)
        torch._foreach_lerp_(self.exp_avg, grads, 1 - b1)
        torch._foreach_mul_(self.exp_avg_sq, b2)
        torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1 - b2)
        first = self.steps[0]
        if bool((self.steps == first).all()):
            t = float(first)
            bc1, bc2 = 1 - b1**t, 1 - b2**t
            denom = torch._foreach_sqrt(self.exp_avg_sq)
            torch._foreach_div_(denom, math.sqrt(bc2))
            torch._foreach_add_(denom, self.eps)
            torch._foreach_addcdiv_(self.params, self.exp_avg, denom, -self.lr / bc1)
            return
        # Members at different steps (after a per-member reset): bias corrections per member.
        bc1 = 1 - b1**self.steps
        bc2 = 1 - b2**self.steps
        for p, m, v in zip(self.params, self.exp_avg, self.exp_avg_sq):
            shape = (self.members,) + (1,) * (p.dim() - 1)
            denom = (v.sqrt() / bc2.sqrt().to(p.dtype).view(shape)).add_(self.eps)
            p.sub_((self.lr / bc1).to(p.dtype).view(shape) * m / denom)

    def reset_member(self, m: int) -> None:
        """Forgets member m's moments and step, as a freshly built optimizer would."""
        for a, b in zip(self.exp_avg, self.exp_avg_sq):
            a[m].zero_()
            b[m].zero_()
        self.steps[m] = 0

    def state_dict(self) -> dict[str, object]:
        return {"exp_avg": [t.clone() for t in self.exp_avg], "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": self.steps.clone()}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        for dst, src in zip(self.exp_avg, state["exp_avg"]):  # type: ignore[call-overload]
            dst.copy_(src)
        for dst, src in zip(self.exp_avg_sq, state["exp_avg_sq"]):  # type: ignore[call-overload]
            dst.copy_(src)
        self.steps.copy_(state["steps"])  # type: ignore[arg-type]
