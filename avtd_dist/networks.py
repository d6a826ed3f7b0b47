"""Ensembles of MLPs with stacked weights: the tanh-Gaussian actor and the regularized twin critics.

Every network holds M members along a leading dimension and runs them with one batched matmul.
A single SAC agent has one actor member and two critic members (the twin critics); a fused group
of K agents has K actor members and 2K critic members. Everything here is plain torch: autograd
differentiates it, torch.compile fuses it.

A critic is a *body* (the trunk from (s, a) to the last feature: an MLP, or any registered body
such as the residual one) plus the hooks of each agent's regularizers (`avtd_dist.regularizers`),
applied to the contiguous slice of members of the agents that use them.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from avtd_dist import products
from avtd_dist.regularizers.base import Regularizer, Site, WeightSite, body_of
from avtd_dist.regularizers.paper import LN_EPS

LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0  # The log-std range of jaxrl's and rl_with_resets' NormalTanhPolicy.
LOG_STD_FORMS = ("clip", "tanh")
HIDDEN_GAIN = math.sqrt(2.0)  # Orthogonal init gain, as in the Reset paper's code.
MEAN_GAIN, LOG_STD_GAIN = math.sqrt(2.0), 1.0  # The policy's two heads, as jaxrl and rl_with_resets init them.


def bound_log_std(raw: torch.Tensor, form: str) -> torch.Tensor:
    """The log-std head's output mapped into [LOG_STD_MIN, LOG_STD_MAX]:
    - "clip" (jaxrl): clamp, so a head output near 0 at initialization gives σ ≈ 1;
    - "tanh" (rl_with_resets): min + (max − min)·(1 + tanh(x))/2, smooth, −4 at x = 0 (σ ≈ 0.018).
    """
    if form == "clip":
        return raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
    if form == "tanh":
        return LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * 0.5 * (1.0 + torch.tanh(raw))
    raise ValueError(f"log-std form must be one of {', '.join(LOG_STD_FORMS)}; got {form!r}")



class _ReLU(torch.autograd.Function):
    """max(x, 0), differentiated from its output: d/dx = sign(out), 1 where out > 0, else 0 (torch's
    convention at 0). The same numbers as F.relu where the incoming gradient is finite.

    F.relu's backward reads `out <= 0`; when nothing else keeps `out` (the critics in the actor loss,
    their weights detached), torch.compile saves that as a bool tensor, and inductor's CPU store of
    a bool vector ran about 20x slower than a float one (docs/performance.md). This backward needs
    `out` itself, so a compiled graph keeps a float.
    """

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return x.clamp_min(0.0)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return grad * torch.sign(out)


def relu(x: torch.Tensor) -> torch.Tensor:
    """The critics' ReLU: `_ReLU` where torch.compile traces it, F.relu's own kernels eagerly."""
    return typing.cast(torch.Tensor, _ReLU.apply(x)) if torch.compiler.is_compiling() else F.relu(x)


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


class EnsembleLinear(nn.Module):
    """M independent affine maps: x [M, B, in] → [M, B, out] by one `bmm` and a bias add.

    Not `baddbmm`: it first copies the broadcast bias into its output, a pass torch.compile cannot
    remove, while a separate add fuses into the kernel that reads the product. The product is
    `products.bmm` with the backend `matmul` names ("auto" until `set_matmul` fixes it).
    """

    matmul: str = "auto"

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_features))

    def init_member(self, m: int, gain: float, generator: torch.Generator) -> None:
        orthogonal_(self.weight.data[m], gain, generator)
        self.bias.data[m].zero_()

    def forward(self, x: torch.Tensor, weight: torch.Tensor | None = None, rows: slice = slice(None)) -> torch.Tensor:
        """x [m, B, in] → [m, B, out] for members `rows` (all by default), with `weight` in place of theirs."""
        return products.bmm(x, self.weight[rows] if weight is None else weight, self.matmul) + self.bias[rows]


def set_matmul(module: nn.Module, backend: str) -> None:
    """Every EnsembleLinear in `module` computes its product with `products.bmm`'s `backend`, resolved
    now (`products.resolve`): torch's settings and the CPU when a network is built decide its choice.
    A layer whose weight is not on the CPU gets "torch" (oneDNN's products here are CPU ones)."""
    resolved = products.resolve(backend)
    for m in module.modules():
        if isinstance(m, EnsembleLinear):
            m.matmul = resolved if m.weight.device.type == "cpu" else "torch"


class TanhGaussianActor(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s))), μ and log σ state-dependent, log σ bounded to [-10, 2] by
    `bound_log_std` in the form `log_std` names.

    The mean and the log-std are two heads (orthogonal init, gains √2 and 1, as in jaxrl and
    rl_with_resets), stored side by side in one [M, hidden, 2·act_dim] matrix so one product runs both.
    """

    hidden: Sequence[EnsembleLinear]  # An nn.ModuleList (typed for the checker, which sees Module | Tensor).

    def __init__(self, members: int, obs_dim: int, act_dim: int, hidden: Sequence[int],
                 log_std: str = "tanh") -> None:
        super().__init__()
        if log_std not in LOG_STD_FORMS:
            raise ValueError(f"log-std form must be one of {', '.join(LOG_STD_FORMS)}; got {log_std!r}")
        dims = [obs_dim, *hidden]
        self.members, self.act_dim, self.log_std_form = members, act_dim, log_std
        self.hidden = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:])))
        self.head = EnsembleLinear(members, dims[-1], 2 * act_dim)  # [mean head | log-std head].

    def init_member(self, m: int, generator: torch.Generator) -> None:
        for layer in self.hidden:
            layer.init_member(m, HIDDEN_GAIN, generator)
        a = self.act_dim
        orthogonal_(self.head.weight.data[m, :, :a], MEAN_GAIN, generator)
        orthogonal_(self.head.weight.data[m, :, a:], LOG_STD_GAIN, generator)
        self.head.bias.data[m].zero_()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [M, B, obs_dim] → (mean, log_std), each [M, B, act_dim]."""
        x = obs
        for layer in self.hidden:
            x = F.relu(layer(x))
        mean, log_std = self.head(x).chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.log_std_form)

    def forward_member(self, m: int, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One member on obs [B, obs_dim] (acting): does not run the other members."""
        x = obs
        for layer in self.hidden:
            x = F.relu(torch.addmm(layer.bias[m], x, layer.weight[m]))
        mean, log_std = torch.addmm(self.head.bias[m], x, self.head.weight[m]).chunk(2, dim=-1)
        return mean, bound_log_std(log_std, self.log_std_form)


# ---------------------------------------------------------------------------------- critic bodies
class Hooks(Protocol):
    """What a body calls at its sites (the critic provides it, for one run of members)."""

    rows: slice
    """The members this pass computes: a body slices its parameters with it."""

    def weight(self, j: int, w: torch.Tensor) -> torch.Tensor:
        """Hidden weight matrix j (its `rows`) as the forward pass uses it (spectral norm, …)."""
        ...

    def activate(self, i: int, h: torch.Tensor) -> torch.Tensor:
        """The regularizers' pre-activation hooks at site i, then the ReLU."""
        ...


class Body(nn.Module):
    """A critic trunk for M members: x = (s ⊕ a) [m, B, in] → the last feature [m, B, feature_dim]
    for the members `hooks.rows` (a contiguous run of members that share their hooks).

    A body lists its pre-activation `sites` and its hidden `weight_sites` (which the regularizers'
    hooks see), and which of its parameters weight decay applies to (`decayed`).
    """

    sites: tuple[Site, ...]
    weight_sites: tuple[WeightSite, ...]
    feature_dim: int

    def weights(self) -> list[nn.Parameter]:
        """The hidden weight matrices [M, in, out], in `weight_sites` order."""
        raise NotImplementedError

    def decayed(self) -> list[nn.Parameter]:
        """The parameters weight decay applies to: the hidden weight matrices."""
        return self.weights()

    def init_member(self, m: int, generator: torch.Generator) -> None:
        raise NotImplementedError

    def forward(self, x: torch.Tensor, hooks: Hooks) -> torch.Tensor:
        raise NotImplementedError


BODIES: dict[str, Callable[[int, int, Sequence[int]], Body]] = {}


def register_body(name: str) -> Callable[[type[Body]], type[Body]]:
    """Class decorator: a critic body that a regularizer can ask for by `architecture = name`."""

    def decorate(cls: type[Body]) -> type[Body]:
        BODIES[name] = cls
        return cls

    return decorate


@register_body("mlp")
class MLPBody(Body):
    """Linear → (hooks) → ReLU per hidden layer: the paper's critic."""

    layers: Sequence[EnsembleLinear]

    def __init__(self, members: int, in_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        self.layers = typing.cast("Sequence[EnsembleLinear]", nn.ModuleList(
            EnsembleLinear(members, i, o) for i, o in zip(dims[:-1], dims[1:])))
        n = len(hidden)
        self.sites = tuple(Site(i, n, w) for i, w in enumerate(hidden))
        self.weight_sites = tuple(WeightSite(i, n, dims[i], dims[i + 1]) for i in range(n))
        self.feature_dim = dims[-1]

    def weights(self) -> list[nn.Parameter]:
        return [layer.weight for layer in self.layers]

    def init_member(self, m: int, generator: torch.Generator) -> None:
        for layer in self.layers:
            layer.init_member(m, HIDDEN_GAIN, generator)

    def forward(self, x: torch.Tensor, hooks: Hooks) -> torch.Tensor:
        rows = hooks.rows
        for i, layer in enumerate(self.layers):
            x = hooks.activate(i, layer(x, hooks.weight(i, layer.weight[rows]), rows))
        return x


@register_body("res")
class ResidualBody(Body):
    """The ``res`` token's body: pre-LayerNorm residual MLP blocks (BRO, Nauman et al. 2024; SimBa,
    Lee et al. 2024). x₀ = W_in (s ⊕ a); each block adds x ← x + W₂ ReLU(W₁ LN(x)); the feature is
    LN(x). One block per hidden layer after the first, at the hidden width (all equal): with
    (256, 256), an input projection and one block. The LayerNorms are the body's own (learned scale
    and bias); other tokens' hooks apply at each block's pre-activation and to W_in, W₁, W₂.
    """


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



# ---------------------------------------------------------------------------------- the critic
@dataclasses.dataclass(frozen=True)
class Run:
    """Consecutive critic members [start, stop) whose agents' tokens share one forward computation."""

    start: int
    stop: int
    regs: tuple[Regularizer, ...]
    dropout: float


class EnsembleCritic(nn.Module):
    """Critic members Q_m(s, a), each with its agent's regularizers.

    Args:
        agents: one parsed spec (specs.RegularizerSpec) or tuple of Regularizers per agent.
        obs_dim, act_dim: environment dimensions.
        hidden: hidden sizes of the body.
        members_per_agent: critics per agent (2: the twin critics).
    """

    out_bias_keep: torch.Tensor  # A buffer (typed for the checker).

    def __init__(self, agents: Sequence[Any], obs_dim: int, act_dim: int,
                 hidden: Sequence[int], members_per_agent: int = 2) -> None:
        super().__init__()
        agents = [tuple(getattr(a, "regs", a)) for a in agents]
        bodies = {body_of(regs) for regs in agents}
        if len(bodies) != 1:
            raise ValueError(f"agents of one fused critic need one body; these ask for {sorted(bodies)} "
                             "(run them in different groups)")
        name = bodies.pop()
        if name not in BODIES:
            raise ValueError(f"no critic body {name!r} is registered; known: {', '.join(sorted(BODIES))}")
        self.per = members_per_agent
        self.agents = [tuple(sorted(regs, key=lambda r: r.order)) for regs in agents]
        m = self.members = len(agents) * members_per_agent
        self.body = BODIES[name](m, obs_dim + act_dim, hidden)
        self.out = EnsembleLinear(m, self.body.feature_dim, 1)
        self.runs = self._runs()
        # Per run and hidden weight matrix, the tokens whose `weight` hook changes it (fixed at build).
        self.weight_hooks = [[[r for r in run.regs if r.touches_weight(ws)] for ws in self.body.weight_sites]
                             for run in self.runs]
        # Each site's learned vectors (LayerNorm's scale and bias, …): one [M, 1, width] tensor per
        # name any agent declares; members whose tokens do not declare a name never read it.
        self.site_params = nn.ParameterDict()
        self._site_inits: list[dict[str, list[float]]] = []
        for site in self.body.sites:
            inits: dict[str, list[float]] = {}
            for a, regs in enumerate(self.agents):
                for r in regs:
                    for pname, value in r.site_parameters(site).items():
                        inits.setdefault(pname, [0.0] * len(self.agents))[a] = value
            self._site_inits.append(inits)
            for pname, values in inits.items():
                init = torch.tensor(values).repeat_interleave(self.per).view(-1, 1, 1).expand(m, 1, site.width)
                self.site_params[f"s{site.index}_{pname}"] = nn.Parameter(init.clone())
        # Per-member buffers of the weight hooks (spectral norm's singular vectors), one [M, n] each.
        self._buffer_names: list[list[str]] = []
        for ws in self.body.weight_sites:
            names: dict[str, int] = {}
            for regs in self.agents:
                for r in regs:
                    names.update(r.weight_buffers(ws))
            for bname, size in names.items():
                self.register_buffer(f"w{ws.index}_{bname}", torch.zeros(m, size))
            self._buffer_names.append(list(names))
        keep = [0.0 if any(not r.output_bias for r in regs) else 1.0 for regs in self.agents]
        self.register_buffer("out_bias_keep", torch.tensor(keep).repeat_interleave(self.per).view(-1, 1, 1),
                             persistent=False)

    def _runs(self) -> tuple[Run, ...]:
        runs: list[Run] = []
        for a, regs in enumerate(self.agents):
            fwd = tuple(r for r in regs if r.changes_forward())
            dropout = max((r.dropout for r in regs), default=0.0)
            key = (tuple((type(r), r.token) for r in fwd), dropout)
            start, stop = a * self.per, (a + 1) * self.per
            last = runs[-1] if runs else None
            if last is not None and (tuple((type(r), r.token) for r in last.regs), last.dropout) == key:
                runs[-1] = Run(last.start, stop, last.regs, dropout)
            else:
                runs.append(Run(start, stop, fwd, dropout))
        return tuple(runs)


    def _hook_buffers(self, j: int, sl: slice) -> dict[str, torch.Tensor]:
        return {b: getattr(self, f"w{j}_{b}")[sl] for b in self._buffer_names[j]}

    @property
    def dropout_on(self) -> bool:
        return any(run.dropout > 0 for run in self.runs)

    # ------------------------------------------------------------------ init
    def init_member(self, m: int, generator: torch.Generator) -> None:
        """Member m from scratch (its body, output layer, site parameters and buffers)."""
        self.body.init_member(m, generator)
        self.out.init_member(m, HIDDEN_GAIN, generator)
        a = m // self.per
        with torch.no_grad():
            for site, inits in zip(self.body.sites, self._site_inits):
                for pname, values in inits.items():
                    self.site_params[f"s{site.index}_{pname}"][m].fill_(values[a])
            for ws in self.body.weight_sites:
                bufs = self._hook_buffers(ws.index, slice(m, m + 1))
                for r in self.agents[a]:
                    if r.weight_buffers(ws):
                        r.init_buffers(ws, {k: v[0] for k, v in bufs.items()}, generator)

    def decay_coefficients(self) -> dict[nn.Parameter, torch.Tensor]:
        """Per-member AdamW coefficients [M, 1, 1] for each decayed parameter (the body's hidden
        weight matrices; paper: not biases, LayerNorm scale/bias or the output layer)."""
        wd = torch.tensor([sum(r.weight_decay for r in regs) for regs in self.agents])
        if not wd.any():
            return {}
        coef = wd.repeat_interleave(self.per).view(-1, 1, 1)
        return {p: coef for p in self.body.decayed()}

    @torch.no_grad()
    def refresh(self) -> None:
        """The weight hooks' buffer updates (spectral norm's power iteration), before an update."""
        for run, hooks in zip(self.runs, self.weight_hooks):
            rows = slice(run.start, run.stop)
            for ws, w, regs in zip(self.body.weight_sites, self.body.weights(), hooks):
                for r in regs:
                    r.refresh(w[rows], ws, self._hook_buffers(ws.index, rows))

    # ------------------------------------------------------------------ forward
    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                noise: Sequence[Sequence[torch.Tensor | None]] | None = None) -> torch.Tensor:
        """obs [M, B, d] and act [M, B, a] → Q [M, B].

        Each run of members that share their hooks is computed on its own (its slice of every
        parameter, batched over its members), so no activation is split or joined between layers.

        Args:
            noise: dropout noise per site and run (uniforms [run members, B, width], or None for
                runs without dropout), drawn by the caller from the agents' generators
                (`draw_noise`); None turns dropout off.
        """
        qs = []
        for (rows, f) in self._features(obs, act, noise):
            bias = self.out.bias[rows] * self.out_bias_keep[rows]
            qs.append((products.bmm(f, self.out.weight[rows], self.out.matmul) + bias).squeeze(-1))
        return qs[0] if len(qs) == 1 else torch.cat(qs)

    def features(self, obs: torch.Tensor, act: torch.Tensor,
                 noise: Sequence[Sequence[torch.Tensor | None]] | None = None) -> torch.Tensor:
        """The last feature [M, B, H] each member's output layer reads (feature hooks applied)."""
        parts = [f for _, f in self._features(obs, act, noise)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _features(self, obs: torch.Tensor, act: torch.Tensor,
                  noise: Sequence[Sequence[torch.Tensor | None]] | None) -> list[tuple[slice, torch.Tensor]]:
        x = torch.cat([obs, act], dim=-1)
        out = []
        for r, run in enumerate(self.runs):
            rows = slice(run.start, run.stop)
            part = x if len(self.runs) == 1 else x[rows]
            out.append((rows, _apply(run.regs, "features", self.body(part, _CriticHooks(self, r, noise)))))
        return out

    def draw_keys(self, generators: Sequence[torch.Generator], device: torch.device) -> list[torch.Tensor | None]:
        """Dropout keys: per run, each member's two 32-bit keys [run members, 2] (int64), each agent's
        rows from its own generator (so a fused group draws exactly what its agents would draw
        alone); None for runs without dropout. `expand_noise` turns them into the units' noise.
        """
        out: list[torch.Tensor | None] = []
        for run in self.runs:
            if run.dropout <= 0:
                out.append(None)
                continue
            keys = [torch.randint(0, 2**32, (self.per, 2), dtype=torch.int64, generator=generators[a], device=device)
                    for a in range(run.start // self.per, run.stop // self.per)]
            out.append(keys[0] if len(keys) == 1 else torch.cat(keys))
        return out

    def expand_noise(self, keys: Sequence[torch.Tensor | None], batch: int) -> list[list[torch.Tensor | None]]:
        """`forward`'s dropout noise from `draw_keys`' keys: per site, per run, uniforms on [0, 1) in
        steps of 2⁻¹⁶ [run members, batch, width] (`dropout_uniforms`; each site takes the counters
        after the previous site's), or None for runs without dropout. Pure in its inputs.
        """
        out: list[list[torch.Tensor | None]] = []
        offset = 0
        for site in self.body.sites:
            out.append([None if k is None else dropout_uniforms(k, offset, (k.shape[0], batch, site.width))
                        for k in keys])
            offset += batch * site.width
        return out

    def draw_noise(self, batch: int, generators: Sequence[torch.Generator], device: torch.device,
                   ) -> list[list[torch.Tensor | None]]:
        """`expand_noise(draw_keys(generators, device), batch)`: fresh dropout noise for `forward`."""
        return self.expand_noise(self.draw_keys(generators, device), batch)


# Odd multipliers below 2³¹: each product of a 32-bit value with one stays below 2⁶³ (no int64 overflow).
_HASH_MULTIPLIERS = (0x7FEB352D, 0x2C1B3C6D)
_LOW32 = 0xFFFFFFFF


def _mix32_(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """A bijective 32-bit integer hash in place (xorshift, multiply, xorshift, multiply, xorshift:
    the shape of MurmurHash3's finalizer) on an int64 tensor holding 32-bit values; `t` is scratch
    of its shape. In place because eagerly each pass would otherwise allocate a tensor as large."""
    a, b = _HASH_MULTIPLIERS
    for shift, mult in ((16, a), (15, b), (16, None)):
        x ^= torch.bitwise_right_shift(x, shift, out=t)
        if mult is not None:
            x.mul_(mult).bitwise_and_(_LOW32)
    return x


def dropout_uniforms(keys: torch.Tensor, offset: int, shape: Sequence[int]) -> torch.Tensor:
    """Uniform float32 noise on [0, 1) in steps of 2⁻¹⁶, `shape` = [members, B, width], from each member's keys.

    A counter-based generator (as JAX's and torch.compile's own in-graph random numbers are): unit j
    of member m gets the top 16 bits of a keyed 32-bit integer hash of its counter `offset + j`
    (two rounds of a 32-bit finalizer, each after XOR with one of the member's two keys). Plain
    torch integer arithmetic, so eager and compiled runs give the same bits; compiled (a compiled
    SACGroup compiles `EnsembleCritic.expand_noise`) it is vectorized, where the CPU generator
    wrote 16 bits a unit one word at a time.

    Args:
        keys: [members, 2] int64 holding 32-bit values (`EnsembleCritic.draw_keys`).
        offset: the first unit's counter (sites of one forward pass take disjoint ranges).
    """
    n = math.prod(shape[1:])
    if keys.shape != (shape[0], 2):
        raise ValueError(f"dropout keys of shape {tuple(keys.shape)} for {shape[0]} members; need [{shape[0]}, 2]")
    if offset + n > 2**32:
        raise ValueError(f"dropout counters {offset}..{offset + n} exceed 32 bits")
    x = torch.arange(offset, offset + n, dtype=torch.int64, device=keys.device).view(1, n) ^ keys[:, :1]
    t = torch.empty_like(x)
    _mix32_(_mix32_(x, t).bitwise_xor_(keys[:, 1:]), t)
    return x.bitwise_right_shift_(16).to(torch.float32).mul_(1.0 / 65536.0).view(*shape)


def _apply(regs: Sequence[Regularizer], hook: str, x: torch.Tensor) -> torch.Tensor:
    for r in regs:
        x = getattr(r, hook)(x)
    return x


class _CriticHooks:
    """The regularizers' hooks of one run of members, as one critic forward pass calls them."""

    def __init__(self, critic: EnsembleCritic, r: int, noise: Sequence[Sequence[torch.Tensor | None]] | None) -> None:
        self.critic, self.r, self.noise = critic, r, noise
        self.run = critic.runs[r]
        self.rows = slice(self.run.start, self.run.stop)

    def weight(self, j: int, w: torch.Tensor) -> torch.Tensor:
        c = self.critic
        regs = c.weight_hooks[self.r][j]
        if regs:
            ws, bufs = c.body.weight_sites[j], c._hook_buffers(j, self.rows)
            for reg in regs:
                w = reg.weight(w, ws, bufs)
        return w

    def activate(self, i: int, h: torch.Tensor) -> torch.Tensor:
        c = self.critic
        site = c.body.sites[i]
        params = {n: typing.cast(torch.Tensor, c.site_params[f"s{i}_{n}"])[self.rows] for n in c._site_inits[i]}
        noise = None if self.noise is None else self.noise[i][self.r]
        if noise is not None and noise.dtype != h.dtype:
            noise = noise.to(h.dtype)
        for reg in self.run.regs:
            h = reg.pre_activation(h, site, params, noise)
        return relu(h)
