"""The regularizer plug-in API: one spec token → what it changes on an agent's critic.

A regularizer is a small object with a few optional hooks, written in plain torch (autograd
differentiates whatever a hook computes). The critic calls them at fixed points of its forward
pass, on the slice of ensemble members that belong to agents using the token:

- ``pre_activation(h, site, params, noise)`` — at each hidden pre-activation ``h`` [m, B, width]
  (before the ReLU): LayerNorm, dropout. Hooks run in increasing ``order`` (dropout 10, then
  LayerNorm 20: Linear → Dropout → LN → ReLU, DroQ's order).
- ``site_parameters(site)`` — learnable per-member vectors a ``pre_activation`` hook reads, by name
  (LayerNorm's scale and bias): ``{name: initial value}``, each [width].
- ``weight(w, site, buffers)`` and ``refresh(w, site, buffers)`` — transform a hidden weight matrix
  [m, in, out] as the forward pass uses it (spectral norm), with per-member buffers
  (``weight_buffers``) that ``refresh`` updates in place, without gradients, before each update.
- ``features(f)`` — the last feature [m, B, H] before the output layer (feature norm).
- ``after_env_step(agent, step)`` — a rule run after every environment step, given a handle that
  can reset or shrink-and-perturb the agent (resets, shrink-and-perturb).
- attributes: ``weight_decay`` (AdamW on the body's hidden weight matrices), ``dropout`` (> 0: the
  critic draws uniform noise for ``pre_activation`` from the agent's own generator),
  ``output_bias`` (False: Q = wᵀf), ``architecture`` (the critic body the token asks for).

Register a class under its token with `register`; it is built from the token's argument
(``wd0.01`` → ``WeightDecay(0.01)``, ``reset100k`` → ``Reset(100000.0)``, ``ln`` → ``LayerNorm(None)``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, ClassVar, Protocol, TypeVar

if TYPE_CHECKING:
    import torch


class SpecError(ValueError):
    """An agent spec that does not follow the grammar, or a token's argument that is out of range."""


@dataclasses.dataclass(frozen=True)
class Site:
    """A hidden pre-activation of a critic body, where `pre_activation` hooks run."""

    index: int
    """Position among the body's sites (0 = nearest the input)."""
    count: int
    """How many sites the body has."""
    width: int
    """Units at this site."""


@dataclasses.dataclass(frozen=True)
class WeightSite:
    """A hidden weight matrix [in, out] of a critic body, which `weight` hooks may transform."""

    index: int
    count: int
    fan_in: int
    fan_out: int


class AgentControl(Protocol):
    """What an `after_env_step` rule may do to its agent (SACGroup.member(m) gives one)."""

    def reset(self) -> None:
        """Re-initializes the whole agent: actor, critics, targets, temperature, optimizer states."""

    def shrink_perturb(self, shrink: float) -> None:
        """θ ← shrink·θ + (1 − shrink)·θ₀′ for the critic and its target, θ₀′ a fresh initialization."""


class Regularizer:
    """Base class of every regularizer: each hook does nothing until a subclass overrides it.

    Args:
        arg: the number after the token's name (``0.01`` in ``wd0.01``; ``k``/``m`` suffixes
            multiply by 10³/10⁶), or None when the token has none. Subclasses validate it.
    """

    token: str = ""
    """The token as written in the agent's spec (set by `parse_token`)."""
    architecture: ClassVar[str | None] = None
    """The critic body this token needs (``"res"``); None: any. Agents with different bodies
    run in different fused groups."""
    order: ClassVar[int] = 50
    """Where this token's `pre_activation` runs among the agent's others (lower first)."""
    weight_decay: float = 0.0
    """AdamW decoupled decay coefficient on the body's hidden weight matrices (paper: not biases,
    not LayerNorm, not the output layer)."""
    dropout: float = 0.0
    """> 0: `pre_activation` receives uniform noise [m, B, width] at every site, drawn from the
    agent's generator; dropout stays on in the target and the actor loss (DroQ)."""
    output_bias: bool = True
    """False: the output layer has no bias (Q = wᵀ f exactly)."""
    counts_steps: ClassVar[bool] = False
    """True: the token's number is a count of env steps, which may end in k (×10³) or m (×10⁶)."""

    def __init__(self, arg: float | None) -> None:
        if arg is not None:
            raise SpecError(f"spec token {self.token or type(self).__name__!r} takes no number")

    # ------------------------------------------------------------------ forward hooks
    def site_parameters(self, site: Site) -> Mapping[str, float]:
        return {}

    def pre_activation(self, h: torch.Tensor, site: Site, params: Mapping[str, torch.Tensor],
                       noise: torch.Tensor | None) -> torch.Tensor:
        return h

    def weight_buffers(self, site: WeightSite) -> Mapping[str, int]:
        """Per-member buffers this token keeps for a weight matrix: {name: length}, initialized by
        `init_buffers`. Empty where the token does not touch this matrix."""
        return {}

    def init_buffers(self, site: WeightSite, buffers: Mapping[str, torch.Tensor], generator: torch.Generator) -> None:
        """Initializes one member's buffers (1-D views) in place."""

    def touches_weight(self, site: WeightSite) -> bool:
        """Whether `weight` changes this matrix (else the critic skips it there)."""
        return type(self).weight is not Regularizer.weight

    def weight(self, w: torch.Tensor, site: WeightSite, buffers: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return w

    def refresh(self, w: torch.Tensor, site: WeightSite, buffers: Mapping[str, torch.Tensor]) -> None:
        """Updates `buffers` ([m, ·] views) in place, without gradients, before each critic update."""

    def features(self, f: torch.Tensor) -> torch.Tensor:
        return f

    # ------------------------------------------------------------------ rules and checks
    def after_env_step(self, agent: AgentControl, step: int) -> str | None:
        """Runs after environment step `step`; returns what it did (for the log), or None."""
        return None

    def check(self, hidden_dims: tuple[int, ...]) -> str | None:
        """A message if this token cannot work with these hidden sizes (checked with the config)."""
        return None

    # ------------------------------------------------------------------ derived
    @classmethod
    def changes_forward(cls) -> bool:
        """Whether the token changes the critic's forward computation (agents whose tokens do not
        share one slice of the fused computation)."""
        hooks = ("site_parameters", "pre_activation", "weight", "features")
        return any(getattr(cls, h) is not getattr(Regularizer, h) for h in hooks) or cls.output_bias is False

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.token!r})"


def body_of(regs: Iterable[Regularizer]) -> str:
    """The critic body an agent's tokens ask for ("mlp" unless one names another); ValueError if two do."""
    regs = list(regs)
    names = {r.architecture for r in regs if r.architecture is not None}
    if len(names) > 1:
        raise SpecError(f"tokens {', '.join(r.token for r in regs)} ask for different critic bodies {sorted(names)}")
    return names.pop() if names else "mlp"


def step_period(arg: float | None, what: str) -> int:
    """A token's number read as a period in env steps (a positive integer), else a SpecError naming `what`."""
    if arg is None or arg < 1 or arg != int(arg):
        raise SpecError(f"the {what} period must be a positive integer number of env steps; got {arg}")
    return int(arg)


R = TypeVar("R", bound=type[Regularizer])
_REGISTRY: dict[str, type[Regularizer]] = {}


def register(name: str) -> Callable[[R], R]:
    """Class decorator: `name` (lower-case letters and underscores) becomes a spec token.

    A later registration of the same name replaces the earlier one only if it is the same class
    (re-importing a plug-in is harmless); a different class under a taken name is refused.
    """
    if not name or not all(c.islower() or c == "_" for c in name):
        raise ValueError(f"a regularizer token's name is lower-case letters and underscores; got {name!r}")

    def decorate(cls: R) -> R:
        if not issubclass(cls, Regularizer):
            raise TypeError(f"{cls!r} must subclass avtd_dist.regularizers.Regularizer")
        old = _REGISTRY.get(name)
        if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ValueError(f"token {name!r} is registered already (by {old.__module__}.{old.__qualname__})")
        _REGISTRY[name] = cls
        return cls

    return decorate


def registry() -> Mapping[str, type[Regularizer]]:
    """The registered tokens."""
    return dict(_REGISTRY)


_SUFFIX = {"": 1.0, "k": 1e3, "m": 1e6}


def parse_token(token: str) -> Regularizer:
    """One token (``wd0.01``, ``reset100k``, ``ln``) → its Regularizer; SpecError naming what is wrong."""
    text = token.strip().lower()
    # A name may end in a letter the argument can also hold (e, k, m): take the longest
    # registered name that the token starts with.
    candidates = [n for n in _REGISTRY if text.startswith(n)]
    if not candidates:
        raise SpecError(f"unknown agent spec token {token!r}; {grammar_help()}")
    name = max(candidates, key=len)
    rest = text[len(name):]
    cls = _REGISTRY[name]
    if rest and rest[-1] in "km" and not cls.counts_steps:
        raise SpecError(f"spec token {token!r}: only step counts (reset, snp, …) take a k/m suffix; {grammar_help()}")
    arg: float | None = None
    if rest:
        suffix = rest[-1] if rest[-1] in "km" else ""
        digits = rest[: len(rest) - len(suffix)]
        try:
            arg = float(digits) * _SUFFIX[suffix]
        except ValueError:
            raise SpecError(f"spec token {token!r} has a bad number {rest!r}; {grammar_help()}") from None
    try:
        reg = cls.__new__(cls)
        reg.token = text
        reg.__init__(arg)  # type: ignore[misc]
    except SpecError as e:
        raise SpecError(f"spec token {token!r}: {e}") from None
    return reg


def grammar_help() -> str:
    return ("tokens joined by '+', each a registered name with an optional number (k/m: ×10³/×10⁶): "
            f"{', '.join(sorted(_REGISTRY))} (e.g. ln+wd0.01, droq0.01, reset100k)")
