"""The agent spec grammar: `ln+wd0.01`, `droq0.01`, `reset100k`, `none`, … → the agent's regularizers.

Each token is looked up in the regularizer registry (`avtd_dist.regularizers`), so a plug-in's
tokens parse exactly as the built-ins do.
"""

from __future__ import annotations

import dataclasses

from avtd_dist.regularizers import Regularizer, SpecError, grammar_help, parse_token
from avtd_dist.regularizers.base import body_of
from avtd_dist.regularizers.paper import DroQ, FeatureNorm, LayerNorm, Reset, SpectralNorm

__all__ = ["PAPER_AGENTS", "RegularizerSpec", "SpecError", "parse_agent_spec", "with_feature_norm"]

#: The paper's AVTD set (Section 5).
PAPER_AGENTS: tuple[str, ...] = ("ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01")


@dataclasses.dataclass(frozen=True)
class RegularizerSpec:
    """One agent's critic regularizers, parsed from its spec (the agent's name)."""

    name: str
    """The spec string as given."""
    regs: tuple[Regularizer, ...]
    """Its tokens' regularizers, in the order written."""

    def _has(self, cls: type[Regularizer]) -> bool:
        return any(isinstance(r, cls) for r in self.regs)

    @property
    def layer_norm(self) -> bool:
        return self._has(LayerNorm) or self._has(DroQ)

    @property
    def weight_decay(self) -> float:
        return sum(r.weight_decay for r in self.regs)

    @property
    def dropout(self) -> float:
        return max((r.dropout for r in self.regs), default=0.0)

    @property
    def spectral_norm(self) -> bool:
        return self._has(SpectralNorm)

    @property
    def feature_norm(self) -> bool:
        return self._has(FeatureNorm)

    @property
    def reset_every(self) -> int | None:
        return next((r.every for r in self.regs if isinstance(r, Reset)), None)

    @property
    def architecture(self) -> str:
        """The critic body ("mlp" unless a token asks for another): agents fuse only with equal bodies."""
        return body_of(self.regs)

    def check(self, hidden_dims: tuple[int, ...]) -> str | None:
        """The first token's message about these hidden sizes, or None."""
        for r in self.regs:
            message = r.check(hidden_dims)
            if message:
                return f"{self.name!r}: {message}"
        return None


def parse_agent_spec(spec: str) -> RegularizerSpec:
    """Parses one agent spec.

    Args:
        spec: e.g. ``"ln+wd0.01"``.

    Returns:
        The regularizers the spec names; ``name`` is the spec as given.

    Raises:
        SpecError: a token is not registered, its number is bad, or the tokens conflict.
    """
    spec = spec.strip()
    if not spec:
        raise SpecError(f"empty agent spec; {grammar_help()}")
    regs = tuple(parse_token(t) for t in spec.lower().split("+"))
    kinds = [type(r) for r in regs]
    if len(set(kinds)) != len(kinds):
        raise SpecError(f"{spec!r} repeats a regularizer")
    if len(regs) > 1 and any(r.token == "none" for r in regs):
        raise SpecError(f"'none' stands alone; got {spec!r}")
    if sum(r.dropout > 0 for r in regs) > 1:
        raise SpecError(f"{spec!r} has two dropout tokens (do and droq are dropout both)")
    if sum(r.architecture is not None for r in regs) > 1:
        raise SpecError(f"{spec!r} names two critic bodies")  # body_of would refuse it later, less clearly.
    return RegularizerSpec(name=spec, regs=regs)


def with_feature_norm(spec: str) -> str:
    """The spec with FN added, as the paper's offline analysis trains every critic except DroQ's
    (which keeps its LayerNorm only; Section 3)."""
    parsed = parse_agent_spec(spec)
    if parsed.feature_norm or parsed.layer_norm and parsed.dropout > 0:
        return spec
    return "fn" if spec.strip().lower() == "none" else f"{spec}+fn"
