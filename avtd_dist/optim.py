"""Adam / AdamW over ensemble parameters, with a step count and a weight decay per member.

torch's Adam keeps one step count per tensor, so resetting one member of a stacked tensor would
leave its bias correction wrong. Here every parameter's leading dimension is the member index;
`reset_member(m)` zeroes that member's moments and step. With equal steps the arithmetic is
torch.optim.AdamW's, term for term (decay first, then the Adam update).

The parameters are re-pointed into one flat buffer (`flatten_`), and the moments and gradients
live in flat buffers of the same layout, so a step is a handful of elementwise passes over one
tensor rather than that many passes per parameter (Apex's and DeepSpeed's flat-buffer Adam):
at SAC's sizes the per-tensor kernel calls, not the arithmetic, are what an optimizer step costs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

# torch's fused Adam kernel (CPU since torch 2.4, CUDA before); the explicit formula otherwise.
FUSED = hasattr(torch, "_fused_adam_")


def flatten_(params: Sequence[torch.Tensor]) -> torch.Tensor:
    """Moves the parameters' values into one new contiguous buffer and makes each a view of it.

    The Parameter objects stay the same (modules, in-place `load_state_dict` and optimizers keep
    working); only their storage changes. Returns the buffer, whose in-place updates update every
    parameter. Whatever gives a parameter new storage (deepcopy, pickling, `.to(device)`,
    `load_state_dict(assign=True)`) cuts it off from the buffer: EnsembleAdam.step checks for that.
    """
    if not params:
        return torch.empty(0)
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    for p, view in zip(params, views(flat, params)):
        p.data = view
    return flat


def views(flat: torch.Tensor, like: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """`flat` cut into views shaped as `like` (the layout `flatten_` gave them)."""
    out, offset = [], 0
    for p in like:
        out.append(flat[offset : offset + p.numel()].view_as(p))
        offset += p.numel()
    return out


class EnsembleAdam:
    """Adam with decoupled weight decay (AdamW) for parameters stacked along dimension 0.

    Args:
        params: the parameters; each has the members along its first dimension. They are
            re-pointed into one flat buffer (`self.flat`).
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
        self.flat = flatten_(self.params)
        self._exp_avg = torch.zeros_like(self.flat)
        self._exp_avg_sq = torch.zeros_like(self.flat)
        self._grad = torch.empty_like(self.flat)
        self._step = torch.zeros((), dtype=torch.float32, device=self.flat.device)  # The fused kernel's count.
        self._last = self.flat[self.flat.numel() - self.params[-1].numel():]  # Where the last parameter lives.
        self.exp_avg = views(self._exp_avg, self.params)
        self.exp_avg_sq = views(self._exp_avg_sq, self.params)
        # Gradients handed to `step` as these views (written in place) spare the step its copy.
        self.grads = views(self._grad, self.params)
        # Each member's step count: while they are equal, `_common` alone (a tensor op a step costs
        # more than the fused step itself at SAC's sizes); `_steps` holds them once they differ.
        self._common: int | None = 0
        self._steps = torch.zeros(members, dtype=torch.float64)
        self._member: torch.Tensor | None = None  # Each flat element's member; built at the first reset.
        # Decay multipliers 1 − lr·λ, kept per decayed parameter (AdamW, Loshchilov & Hutter).
        self.decay = {i: (1.0 - lr * wd).to(self.params[i].device) for i, wd in (weight_decay or {}).items()}

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor] | None = None) -> None:
        """One step with `grads` (one per parameter, in order), or with the parameters' `.grad`.

        Gradients that already are `self.grads` (written in place) are not copied.
        """
        if grads is None:
            if any(p.grad is None for p in self.params):
                raise RuntimeError("EnsembleAdam.step: every parameter needs a gradient")
            grads = [p.grad for p in self.params]  # type: ignore[misc]
        elif len(grads) != len(self.params):
            raise ValueError(f"EnsembleAdam.step: {len(grads)} gradients for {len(self.params)} parameters")
        first, last = self.params[0], self.params[-1]
        if first.data_ptr() != self.flat.data_ptr() or last.data_ptr() != self._last.data_ptr():
            raise RuntimeError("EnsembleAdam.step: a parameter no longer lives in the optimizer's flat buffer "
                               "(deepcopy, pickling, .to() or load_state_dict(assign=True) gave it new storage); "
                               "build the optimizer again")
        g = self._grad
        if all(x is v for x, v in zip(grads, self.grads)):
            pass  # Already in the flat buffer.
        elif len(grads) == 1:
            g.copy_(grads[0].reshape(-1))
        else:
            torch.cat([x.reshape(-1) for x in grads], out=g)
        b1, b2 = self.betas
        if self._common is not None:
            self._common += 1
        else:
            self._steps += 1
        for i, mult in self.decay.items():
            self.params[i].mul_(mult)
        common = self._common
        if common is not None and FUSED:
            # Moments and the bias-corrected step in one pass; the decay was applied above.
            self._step.fill_(common)
            torch._fused_adam_([self.flat], [g], [self._exp_avg], [self._exp_avg_sq], [], [self._step],
                               lr=self.lr, beta1=b1, beta2=b2, weight_decay=0.0, eps=self.eps,
                               amsgrad=False, maximize=False)
            return
        self._exp_avg.lerp_(g, 1 - b1)
        self._exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
        if common is not None:
            t = float(common)
            bc1, bc2 = 1 - b1**t, 1 - b2**t
            denom = self._exp_avg_sq.sqrt().div_(math.sqrt(bc2)).add_(self.eps)
            self.flat.addcdiv_(self._exp_avg, denom, value=-self.lr / bc1)
            return
        # Members at different steps (after a per-member reset): bias corrections per member, each
        # element taking its member's (torch's arithmetic for that member's step).
        dtype, device = self.flat.dtype, self.flat.device
        if self._member is None:
            self._member = torch.cat([torch.arange(self.members, device=device).repeat_interleave(p[0].numel())
                                      for p in self.params])
        bc2_sqrt = (1 - b2**self._steps).sqrt().to(device, dtype)[self._member]
        step_size = (self.lr / (1 - b1**self._steps)).to(device, dtype)[self._member]
        denom = (self._exp_avg_sq.sqrt() / bc2_sqrt).add_(self.eps)
        self.flat.sub_(step_size * self._exp_avg / denom)

    def reset_member(self, m: int) -> None:
        """Forgets member m's moments and step, as a freshly built optimizer would."""
        for a, b in zip(self.exp_avg, self.exp_avg_sq):
            a[m].zero_()
            b[m].zero_()
        steps = self.steps
        steps[m] = 0
        self._set_steps(steps)

    @property
    def steps(self) -> torch.Tensor:
        """Each member's step count, [members] float64 (a copy)."""
        if self._common is not None:
            return torch.full((self.members,), float(self._common), dtype=torch.float64)
        return self._steps.clone()

    def _set_steps(self, steps: torch.Tensor) -> None:
        first = steps[0]
        self._common = int(first) if bool((steps == first).all()) else None
        self._steps = steps.to(torch.float64).clone()

    def state_dict(self) -> dict[str, object]:
        return {"exp_avg": [t.clone() for t in self.exp_avg], "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": self.steps.clone()}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        for dst, src in zip(self.exp_avg, state["exp_avg"]):  # type: ignore[call-overload]
            dst.copy_(src)
        for dst, src in zip(self.exp_avg_sq, state["exp_avg_sq"]):  # type: ignore[call-overload]
            dst.copy_(src)
        steps = state["steps"]
        if not isinstance(steps, torch.Tensor) or steps.shape != (self.members,):
            raise ValueError(f"EnsembleAdam.load_state_dict: steps {steps!r} for {self.members} members")
        self._set_steps(steps)
