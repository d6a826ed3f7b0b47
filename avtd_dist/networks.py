"""Ensembles of MLPs with stacked weights: the tanh-Gaussian actor and the regularized twin critics.

Every network holds M members along a leading dimension and runs them with one batched matmul.
A single SAC agent has one actor member and two critic members (the twin critics); a fused group
of K agents has K actor members and 2K critic members. Each critic member carries its own
regularizer settings (LayerNorm, dropout, spectral norm, feature norm), so agents with different
regularizers run as one computation (paper, Appendix "Implementation Details").
"""

from __future__ import annotations

import math
import typing
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from avtd_dist import losses, mlp_kernel, native
from avtd_dist.mlp_kernel import FN_EPS, LN_EPS, MLPStack, Plan, Run
from avtd_dist.nograd import no_grad
from avtd_dist.specs import RegularizerSpec

LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0  # jaxrl's NormalTanhPolicy clipping.
HIDDEN_GAIN = math.sqrt(2.0)  # Orthogonal init gain, as in the Reset paper's code.


def orthogonal_(weight: torch.Tensor, gain: float, generator: torch.Generator) -> None:
    """Orthogonal init of one [in, out] matrix from an explicit generator (torch's takes none)."""
    rows, cols = weight.shape
    flat = torch.randn(max(rows, cols), min(rows, cols), generator=generator, dtype=torch.float64)
    q, r = torch.linalg.qr(flat)
    q = q * torch.sign(torch.diagonal(r))  # Makes the decomposition unique (Saxe et al.).
    if rows < cols:
        q = q.T
    with torch.no_grad():
        weight.copy_((gain * q).to(weight.dtype))


def keep_mask(bits: torch.Tensor, kept: int, out: torch.Tensor) -> torch.Tensor:
    """The inverted-dropout mask of int16 draws: 2¹⁶/kept where bits < kept − 2¹⁵, else 0, into `out`.

    Kept exactly where (kept − 2¹⁵ − ½) − bits ≥ ½, which the clamp makes ½ (dropped: +0); all
    exact in float. Three vectorized passes: a comparison and a bool-to-float conversion cost more
    than twice that on the CPU.
    """
    torch.sub(torch.tensor(kept - 32768.5), bits, out=out)
    return out.clamp_(0.0, 0.5).mul_(2 * 65536 / kept)


SPARSE_RATE = 1 / 16  # At or below this dropout rate a CPU mask is drawn as its dropped units' positions.


def drop_positions(n: int, rate: float, generator: torch.Generator, chunk: int | None = None) -> torch.Tensor:
    """The sorted positions in [0, n) that a Bernoulli(`rate`) process marks: the units a mask drops.

    The gaps between successive marks of a Bernoulli process are geometric on {1, 2, …}; each is
    drawn by inversion from a float64 uniform U on [0, 1), ⌊log(1 − U) / log(1 − rate)⌋ + 1, so the
    work is proportional to the units dropped rather than to n. Gaps come in chunks (by default
    n·rate plus six standard deviations) until the marks pass n; a chunk's uniforms are the
    generator's next ones, so the positions do not depend on the chunk size.
    """
    chunk = _drop_chunk(n, rate, chunk)
    parts: list[torch.Tensor] = []
    start = 0  # The first position the next gap counts from.
    while True:
        gaps = _gaps(chunk, rate, generator)
        pos = gaps.to(torch.int64).add_(1).cumsum_(0).add_(start - 1)
        last = int(pos[-1])
        if last >= n:
            parts.append(pos[: int(torch.searchsorted(pos, n))])
            return parts[0] if len(parts) == 1 else torch.cat(parts)
        parts.append(pos)
        start = last + 1


def _drop_chunk(n: int, rate: float, chunk: int | None = None) -> int:
    """The uniforms drawn at a time for n units' dropped positions: `chunk` where given (at least
    1), else n·rate plus six standard deviations."""
    if chunk is not None:
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1 (the uniforms drawn at a time); got {chunk}")
        return chunk
    mean = n * rate
    return int(mean + 6 * math.sqrt(mean * (1 - rate))) + 16


def _gaps(count: int, rate: float, generator: torch.Generator) -> torch.Tensor:
    """The generator's next `count` geometric gaps, ⌊log(1 − U) / log(1 − rate)⌋ (float64, whole numbers)."""
    gaps = torch.rand(count, dtype=torch.float64, generator=generator, device=generator.device)
    return gaps.neg_().log1p_().mul_(1.0 / math.log1p(-rate)).floor_()


def fill_sparse_mask(into: torch.Tensor, rate: float, generator: torch.Generator, chunk: int | None = None) -> None:
    """A contiguous `into` <- the inverted dropout mask whose dropped units are `drop_positions`
    (into.numel(), rate, generator, chunk): 1/(1 − rate) where kept, +0 where dropped, from the
    same draws of the generator. Float32 CPU masks are written by the C kernel in one pass from
    the gaps (`native.sparse_mask`); others by a fill and an index_fill_ of the positions."""
    n = into.numel()
    if not native.usable(into):
        into.fill_(1.0 / (1.0 - rate)).view(-1).index_fill_(0, drop_positions(n, rate, generator, chunk), 0.0)
        return
    chunk = _drop_chunk(n, rate, chunk)
    start = 0
    while start >= 0:
        start = native.sparse_mask(into, _gaps(chunk, rate, generator), rate, start)


class EnsembleLinear(nn.Module):
    """M independent affine maps: x [M, B, in] → [M, B, out] by one `baddbmm`."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_features))

    def init_member(self, m: int, gain: float, generator: torch.Generator) -> None:
        orthogonal_(self.weight.data[m], gain, generator)
        self.bias.data[m].zero_()

    def forward(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight if weight is None else weight)


class _HotParams(nn.Module):
    """A network that keeps plain lists of the parameters its update reads (`_refresh`).

    nn.Module resolves a submodule or parameter attribute through `__getattr__` (about 2 µs) and a
    ModuleList index in about 4 µs; an update reads dozens. The lists are rebuilt wherever
    nn.Module can put new parameter objects in place: `_apply` (`.to()`, `.cuda()`, …) and
    `load_state_dict`; a deepcopy copies them along with the parameters they hold.
    """

    def _refresh(self) -> None:
        raise NotImplementedError

    def _apply(self, fn, recurse=True):  # noqa: ANN001, ANN202
        out = super()._apply(fn, recurse)
        self._refresh()
        return out

    def load_state_dict(self, state_dict, strict=True, assign=False):  # noqa: ANN001, ANN201
        out = super().load_state_dict(state_dict, strict, assign)
        self._refresh()
        return out


def _c_sample(head: torch.Tensor, *contiguous: torch.Tensor) -> bool:
    """Whether the tanh-Gaussian sample runs in the C kernel: a float32 CPU head of any strides
    and contiguous float32 CPU tensors beside it (`native.usable`)."""
    return head.dim() == 3 and head.is_cpu and head.dtype is torch.float32 and native.usable(*contiguous)


def stack_params(weights: Sequence[torch.Tensor], hidden: Sequence[EnsembleLinear],
                 ln: Sequence[torch.Tensor], out: EnsembleLinear) -> list[torch.Tensor]:
    """MLPStack's parameter order: W_i, b_i per hidden layer, the LN scales and biases, the last layer."""
    params: list[torch.Tensor] = []
    for weight, layer in zip(weights, hidden):
        params += [weight, layer.bias]
    return [*params, *ln, out.weight, out.bias]


class CriticTape(NamedTuple):
    kernel: mlp_kernel.Tape
    sigma: torch.Tensor | None  # The SN layer's divisors [M] (1 for members without SN), or None.
    obs_dim: int


class TanhGaussianActor(_HotParams):
    """π(a|s) = tanh(N(μ(s), σ(s))), μ and log σ state-dependent, log σ clipped to [-10, 2]."""

    # The forward computation `run` calls: pure (no randomness, no input changed), so an instance
    # may replace it by a compiled version (SACGroup(compile=True)).
    kernel_forward = staticmethod(mlp_kernel.forward)
    # For the type checker (nn.Module resolves these through __getattr__): hidden is an nn.ModuleList.
    hidden: Sequence[EnsembleLinear]
    _stack: list[torch.Tensor]

    def __init__(self, members: int, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        dims = [obs_dim, *hidden]
        self.members = members
        self.hidden = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:])))
        # Mean and log-std come from one head of 2·|A| outputs.
        self.head = EnsembleLinear(members, dims[-1], 2 * act_dim)
        self.act_dim = act_dim
        self.plan = Plan((Run(0, members, False, False, False),), len(self.hidden), False, members)
        self._refresh()

    def _refresh(self) -> None:
        self.__dict__["_stack"] = stack_params([layer.weight for layer in self.hidden], self.hidden, [], self.head)

    def init_member(self, m: int, generator: torch.Generator) -> None:
        for layer in self.hidden:
            layer.init_member(m, HIDDEN_GAIN, generator)
        # jaxrl initializes the policy head with gain 1 (final_fc_init_scale).
        self.head.init_member(m, 1.0, generator)

    def _params(self) -> list[torch.Tensor]:
        return self._stack

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [M, B, obs_dim] → (mean, log_std), each [M, B, act_dim] (one autograd node, `MLPStack`)."""
        if not torch.is_grad_enabled():
            return self.run(obs)
        out = MLPStack.apply(self.plan, self._no_masks(), obs, *self._params())
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _no_masks(self) -> list[list[None]]:
        return [[None]] * self.plan.layers

    @no_grad
    def run(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward` without autograd."""
        mean, raw = self.run_head(obs)[0].chunk(2, dim=-1)
        return mean, raw.clamp(LOG_STD_MIN, LOG_STD_MAX)

    @no_grad
    def run_head(self, obs: torch.Tensor) -> tuple[torch.Tensor, mlp_kernel.Tape]:
        """The head's output [M, B, 2·|A|] (μ, then log σ before its clip) and the tape `grads` takes."""
        return self.kernel_forward(self.plan, self._no_masks(), obs, self._params())

    @no_grad
    def sample(self, head: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """a = tanh(μ + σ·ε) [M, B, |A|] and log π(a|s) [M, B] from a `run_head` output and ε.

        On the CPU in the C kernel (`native.tanh_gaussian_forward`), else
        `losses.tanh_gaussian_forward`: the same arithmetic (the tests hold them to each other).
        """
        if _c_sample(head, noise):
            return native.tanh_gaussian_forward(head, noise, LOG_STD_MIN, LOG_STD_MAX)
        mean, raw = head.chunk(2, dim=-1)
        return losses.tanh_gaussian_forward(mean, raw.clamp(LOG_STD_MIN, LOG_STD_MAX), noise)[:2]

    @no_grad
    def sample_grad(self, head: torch.Tensor, noise: torch.Tensor, act: torch.Tensor, grad_act: torch.Tensor,
                    grad_logp: torch.Tensor) -> torch.Tensor:
        """dL/d(head) [M, B, 2·|A|] of `sample` from dL/da and dL/d log π: through the sample, then
        the log σ clip (which passes the gradient where min ≤ log σ ≤ max, as torch.clamp's backward)."""
        if _c_sample(head, noise, act, grad_act) and grad_logp.is_cpu and grad_logp.dtype is torch.float32:
            return native.tanh_gaussian_backward(head, noise, act, grad_act, grad_logp, LOG_STD_MIN, LOG_STD_MAX)
        mean, raw = head.chunk(2, dim=-1)
        std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()
        grad_mean, grad_log_std = losses.tanh_gaussian_backward((act, std, noise), grad_act, grad_logp)
        inside = (raw >= LOG_STD_MIN) & (raw <= LOG_STD_MAX)
        return torch.cat([grad_mean, grad_log_std * inside], dim=-1)

    @no_grad
    def grads(self, tape: mlp_kernel.Tape, grad_head: torch.Tensor,
              out: Sequence[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """d/d(parameters), in `parameters()` order, from dL/d(head) of a `run_head`.

        out: tensors shaped as the parameters (their order) to write the gradients into; else new ones.
        """
        _, grads = mlp_kernel.backward(tape, grad_head, out=out)
        return grads  # type: ignore[return-value]  # stack_params' order is the registration order.

    def reference_forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward` layer by layer under autograd (the reference the tests hold it to)."""
        x = obs
        for layer in self.hidden:
            x = F.relu(layer(x))
        mean, log_std = self.head(x).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward_member(self, m: int, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One member on obs [B, obs_dim] (acting): avoids running the other members."""
        x = obs
        for layer in self.hidden:
            x = F.relu(torch.addmm(layer.bias[m], x, layer.weight[m]))
        mean, log_std = torch.addmm(self.head.bias[m], x, self.head.weight[m]).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class EnsembleCritic(_HotParams):
    """Critic members Q_m(s, a), each with its own regularizer.

    Layer order per hidden layer: Linear → Dropout → LayerNorm → ReLU (DroQ's order); SN on the
    penultimate hidden→hidden matrix; FN divides the last feature by its L2 norm.
    """

    kernel_forward = staticmethod(mlp_kernel.forward)  # As TanhGaussianActor's: masks are drawn before.
    # For the type checker (nn.Module resolves these through __getattr__): hidden is an nn.ModuleList.
    hidden: Sequence[EnsembleLinear]
    sn_mask: torch.Tensor
    out_bias_keep: torch.Tensor
    sn_u: torch.Tensor
    sn_v: torch.Tensor
    _hidden_weights: list[torch.Tensor]
    _stack_fixed: list[torch.Tensor]

    def __init__(self, specs: Sequence[RegularizerSpec], obs_dim: int, act_dim: int,
                 hidden: Sequence[int], members_per_spec: int = 2) -> None:
        super().__init__()
        if len(hidden) < 1:
            raise ValueError("critic needs at least one hidden layer")
        self.specs = [s for s in specs for _ in range(members_per_spec)]
        m = len(self.specs)
        self.members = m
        self.members_per_spec = members_per_spec
        dims = [obs_dim + act_dim, *hidden]
        self.hidden = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(m, i, o) for i, o in zip(dims[:-1], dims[1:])))
        self.out = EnsembleLinear(m, dims[-1], 1)
        def mode(values: list[float]) -> str:
            return "all" if all(values) else "none" if not any(values) else "some"

        self.ln_mode = mode([float(s.layer_norm) for s in self.specs])
        # LayerNorm's learned scale and bias exist only where some member uses LN.
        ln_dims = hidden if self.ln_mode != "none" else []
        self.ln_scale = nn.ParameterList(nn.Parameter(torch.ones(m, 1, d)) for d in ln_dims)
        self.ln_bias = nn.ParameterList(nn.Parameter(torch.zeros(m, 1, d)) for d in ln_dims)
        self.fn_mode = mode([float(s.feature_norm) for s in self.specs])
        self.do_mode = mode([s.dropout for s in self.specs])
        self.sn_mode = mode([float(s.spectral_norm) for s in self.specs])
        self.register_buffer("sn_mask", torch.tensor([s.spectral_norm for s in self.specs]), persistent=False)
        # FN members have no output bias (Q = wᵀ f / ‖f‖₂ exactly): theirs is multiplied by 0 wherever
        # it enters, so it gets no gradient and stays at its initial 0.
        self.register_buffer("out_bias_keep", torch.tensor([0.0 if s.feature_norm else 1.0 for s in self.specs])
                             .view(-1, 1, 1), persistent=False)
        # Spectral norm: running left/right singular vectors of the penultimate matrix [in, out].
        self.sn_layer = len(hidden) - 1 if len(hidden) >= 2 else None
        if self.sn_mode != "none" and self.sn_layer is None:
            raise ValueError("spectral norm needs two hidden layers (it normalizes the hidden→hidden matrix)")
        sn_in = dims[-2] if self.sn_layer is not None else 1
        sn_out = dims[-1]
        self.register_buffer("sn_u", torch.zeros(m, sn_in))
        self.register_buffer("sn_v", torch.zeros(m, sn_out))
        self.plan = self._plan()
        # Where each of `parameters()` sits in MLPStack's parameter order.
        stacked = {id(p): i for i, p in enumerate(self._stacked([layer.weight for layer in self.hidden]))}
        self._order = [stacked[id(p)] for p in self.parameters()]
        # Its inverse: which of `parameters()` each MLPStack parameter is (for `grads`' `out`).
        self._stack_order = sorted(range(len(self._order)), key=self._order.__getitem__)
        self._refresh()

    def _refresh(self) -> None:
        self.__dict__["_hidden_weights"] = [layer.weight for layer in self.hidden]
        self.__dict__["_stack_fixed"] = self._stacked(self._hidden_weights)  # The weights as they are stored.

    def init_member(self, m: int, generator: torch.Generator) -> None:
        for layer in self.hidden:
            layer.init_member(m, HIDDEN_GAIN, generator)
        self.out.init_member(m, HIDDEN_GAIN, generator)
        for scale, bias in zip(self.ln_scale, self.ln_bias):
            scale.data[m].fill_(1.0)
            bias.data[m].zero_()
        if self.sn_layer is not None:
            u = torch.randn(self.sn_u.shape[1], generator=generator)
            v = torch.randn(self.sn_v.shape[1], generator=generator)
            self.sn_u[m] = F.normalize(u, dim=0)
            self.sn_v[m] = F.normalize(v, dim=0)

    @no_grad
    def power_iteration(self) -> None:
        """One power-iteration step of the running singular vectors (Gogianu et al., 2021)."""
        if self.sn_mode == "none" or self.sn_layer is None:
            return
        w = self._hidden_weights[self.sn_layer]  # [M, in, out]
        self.sn_u.copy_(F.normalize(torch.bmm(w, self.sn_v.unsqueeze(-1)).squeeze(-1), dim=-1))
        self.sn_v.copy_(F.normalize(torch.bmm(self.sn_u.unsqueeze(1), w).squeeze(1), dim=-1))

    def sigma(self) -> torch.Tensor:
        """σ_m = uᵀ W v per member, differentiable in W (the gradient flows through the norm)."""
        w = self._hidden_weights[self.sn_layer]  # type: ignore[index]
        return torch.einsum("mi,mio,mo->m", self.sn_u, w, self.sn_v)

    def _plan(self) -> Plan:
        """Maximal runs of consecutive members that share (LN, dropout on, FN).

        A fused group applies each regularizer to the runs that use it, on contiguous slices,
        instead of computing it for every member and selecting with torch.where: the slices cost
        no copy, and members without LN or dropout pay nothing for them.
        """
        runs: list[Run] = []
        for m, s in enumerate(self.specs):
            kind = (s.layer_norm, s.dropout > 0, s.feature_norm)
            if runs and (runs[-1].layer_norm, runs[-1].dropout, runs[-1].feature_norm) == kind:
                runs[-1] = Run(runs[-1].start, m + 1, *kind)
            else:
                runs.append(Run(m, m + 1, *kind))
        return Plan(tuple(runs), len(self.hidden), self.ln_mode != "none", self.members)

    def draw_masks(self, batch: int, generators: Sequence[torch.Generator] | None,
                   ) -> list[list[torch.Tensor | None]]:
        """Inverted-dropout masks (0 or 1/keep) per hidden layer and run: [stop − start, B, H_i] or None.

        Each agent draws its own masks from its own generator, layer by layer, so a fused group
        draws exactly the masks that separate agents would (torch's F.dropout uses the global RNG).
        Agents without dropout draw nothing, so their streams match an agent run alone.

        On the CPU, at rates up to SPARSE_RATE (DroQ's 0.01, the paper's 0.03), an agent's mask is
        drawn as the positions of its dropped units (`drop_positions`): kept units are 1/keep and
        dropped ones 0, with the spec's probability. At a rate of 0.01 that costs about a third of
        the dense draw below, which touches every unit. Otherwise a unit is kept when a uniform
        16-bit integer falls below round(keep·2¹⁶): four per 64-bit draw, a fraction of the cost
        of a float draw per unit. That mask scales kept units by 2¹⁶/round(keep·2¹⁶), the inverse
        of that keep probability, so its mean is exactly 1; the probability is the spec's to
        within 2⁻¹⁷ (8·10⁻⁶).
        """
        layers = len(self._hidden_weights)
        if generators is None or self.do_mode == "none":
            return [[None] * len(self.plan.runs) for _ in range(layers)]
        per = self.members_per_spec
        out: list[list[torch.Tensor | None]] = []
        for weight in self._hidden_weights:
            width = weight.shape[-1]
            row: list[torch.Tensor | None] = []
            for run in self.plan.runs:
                if not run.dropout:
                    row.append(None)
                    continue
                masks = torch.empty(run.stop - run.start, batch, width, dtype=weight.dtype, device=weight.device)
                for first in range(run.start, run.stop, per):
                    rate, generator = self.specs[first].dropout, generators[first // per]
                    into = masks[first - run.start : first - run.start + per]
                    n = per * batch * width
                    if rate <= SPARSE_RATE and masks.device.type == "cpu":
                        fill_sparse_mask(into, rate, generator)  # A contiguous slice: the members' units in order.
                        continue
                    kept = round((1.0 - rate) * 65536)
                    if not 0 < kept < 65536:  # The spec grammar keeps rates within the resolution.
                        raise ValueError(f"dropout {rate} is below the masks' resolution")
                    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=weight.device)
                    words.random_(-(2**63), None, generator=generator)  # All 64 bits.
                    bits = words.view(torch.int16)[:n].view(per, batch, width)  # Uniform on [−2¹⁵, 2¹⁵).
                    keep_mask(bits, kept, out=into)
                row.append(masks)
            out.append(row)
        return out

    def _weights(self) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """The hidden weight matrices as used (the SN layer's divided by σ for SN members), and σ."""
        weights = list(self._hidden_weights)
        if self.sn_layer is None or self.sn_mode == "none":
            return weights, None
        sigma = self.sigma()
        if self.sn_mode == "some":
            sigma = torch.where(self.sn_mask, sigma, torch.ones_like(sigma))
        weights[self.sn_layer] = weights[self.sn_layer] / sigma.view(-1, 1, 1)
        return weights, sigma

    def _stacked(self, weights: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        return stack_params(weights, self.hidden, [*self.ln_scale, *self.ln_bias], self.out)

    def _params(self, weights: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """MLPStack's parameters: `_stacked` with the output bias as it enters Q."""
        params = list(self._stack_fixed)
        params[0 : 2 * len(weights) : 2] = weights
        params[-1] = self._out_bias()
        return params

    def _out_bias(self) -> torch.Tensor:
        """The last layer's bias as it enters Q: zero for FN members."""
        bias = self._stack_fixed[-1]
        return bias if self.fn_mode == "none" else bias * self.out_bias_keep

    def features(self, obs: torch.Tensor, act: torch.Tensor,
                 dropout: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """The post-activation feature before the last layer, [M, B, hidden[-1]], FN applied.

        Written layer by layer for autograd: the reference that `MLPStack` is held to.
        """
        x = torch.cat([obs, act], dim=-1)
        masks = self.draw_masks(x.shape[1], dropout)
        runs = self.plan.runs
        sizes = [r.stop - r.start for r in runs]
        for i, (layer, weight) in enumerate(zip(self.hidden, self._weights()[0])):
            h = layer(x, weight)
            # split (not slicing) so that autograd joins the runs' gradients with one cat.
            hs = h.split(sizes) if len(runs) > 1 else (h,)
            if self.ln_mode != "none":
                scales = self.ln_scale[i].split(sizes) if len(runs) > 1 else (self.ln_scale[i],)
                biases = self.ln_bias[i].split(sizes) if len(runs) > 1 else (self.ln_bias[i],)
            parts = []
            for r, run in enumerate(runs):
                part = hs[r]
                if masks[i][r] is not None:
                    part = part * masks[i][r]
                if run.layer_norm:
                    part = torch.addcmul(biases[r], F.layer_norm(part, part.shape[-1:], eps=LN_EPS), scales[r])
                parts.append(F.relu(part))
            x = parts[0] if len(parts) == 1 else torch.cat(parts)
        if self.fn_mode != "none":
            # Q = wᵀ f / ‖f‖₂ (paper, Appendix "Feature Normalization"); eps guards a dead feature.
            def fn(f: torch.Tensor) -> torch.Tensor:
                return f / f.norm(dim=-1, keepdim=True).clamp_min(FN_EPS)

            if self.fn_mode == "all":
                x = fn(x)
            else:
                x = torch.cat([fn(part) if run.feature_norm else part for run, part in zip(runs, x.split(sizes))])
        return x

    def reference_forward(self, obs: torch.Tensor, act: torch.Tensor,
                          dropout: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """`forward` computed layer by layer under autograd (for tests and as documentation)."""
        return torch.baddbmm(self._out_bias(), self.features(obs, act, dropout), self.out.weight).squeeze(-1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                dropout: Sequence[torch.Generator] | None = None, weight_grads: bool = True) -> torch.Tensor:
        """obs [M, B, d] and act [M, B, a] → Q [M, B].

        Args:
            dropout: one generator per agent to draw dropout masks with; None turns dropout off.
            weight_grads: False detaches the critic's parameters, so a backward pass computes the
                gradient with respect to the inputs only (the actor step's d Q / d a).
        """
        if not torch.is_grad_enabled():
            return self.run(obs, act, dropout)[0]
        x = torch.cat([obs, act], dim=-1)
        masks = self.draw_masks(x.shape[1], dropout)
        params = self._params(self._weights()[0])
        if not weight_grads:
            params = [p.detach() for p in params]
        return MLPStack.apply(self.plan, masks, x, *params).squeeze(-1)

    @no_grad
    def run(self, obs: torch.Tensor, act: torch.Tensor, dropout: Sequence[torch.Generator] | None = None,
            ) -> tuple[torch.Tensor, CriticTape]:
        """`forward` without autograd, and the tape that `grads` and `action_grad` differentiate it with."""
        x = torch.cat([obs, act], dim=-1)
        masks = self.draw_masks(x.shape[1], dropout)
        weights, sigma = self._weights()
        q, tape = self.kernel_forward(self.plan, masks, x, self._params(weights))
        return q.squeeze(-1), CriticTape(tape, sigma, obs.shape[-1])

    @no_grad
    def grads(self, tape: CriticTape, grad_q: torch.Tensor, out: Sequence[torch.Tensor] | None = None,
              ) -> list[torch.Tensor]:
        """d/d(parameters), in `parameters()` order, from dL/dQ [M, B] of a `run`.

        out: tensors shaped as the parameters (their order) to write the gradients into; else new ones.
        """
        kernel_out = None if out is None else [out[k] for k in self._stack_order]
        _, grads = mlp_kernel.backward(tape.kernel, grad_q.unsqueeze(-1), out=kernel_out)
        assert grads is not None
        if self.fn_mode != "none":
            grads[-1].mul_(self.out_bias_keep)  # d/d(out.bias) through its keep mask.
        if tape.sigma is not None:
            # W' = W/σ with σ = uᵀWv: dW = dW'/σ − ⟨dW', W⟩/σ² · u vᵀ (σ is 1, a constant, without SN).
            i = 2 * self.sn_layer  # type: ignore[operator]
            w = self._hidden_weights[self.sn_layer]  # type: ignore[index]
            u, v, mask = self.sn_u, self.sn_v, self.sn_mask
            d_sigma = (grads[i] * w).sum((1, 2)).div_(tape.sigma.square()).neg_()
            if self.sn_mode == "some":
                d_sigma.mul_(mask)
            outer = d_sigma.view(-1, 1, 1) * u.unsqueeze(-1) * v.unsqueeze(1)
            grads[i].div_(tape.sigma.view(-1, 1, 1)).add_(outer)
        return [grads[i] for i in self._order]

    @no_grad
    def action_grad(self, tape: CriticTape, grad_q: torch.Tensor) -> torch.Tensor:
        """dL/d(action) [M, B, act_dim] from dL/dQ [M, B] of a `run` (no weight gradients)."""
        grad, _ = mlp_kernel.backward(tape.kernel, grad_q.unsqueeze(-1), params=False,
                                      x_cols=slice(tape.obs_dim, None))
        return grad  # type: ignore[return-value]

    def decay_mask(self) -> dict[str, torch.Tensor]:
        """Per-member weight-decay coefficients for each decayed parameter ([M, 1, 1]).

        Only the hidden weight matrices decay: not biases, LayerNorm scale/bias, or the last layer
        (paper, Appendix "Weight decay").
        """
        wd = torch.tensor([s.weight_decay for s in self.specs], dtype=torch.float32).view(-1, 1, 1)
        if not wd.any():
            return {}
        return {f"hidden.{i}.weight": wd for i in range(len(self.hidden))}
