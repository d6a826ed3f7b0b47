"""The agent spec grammar: `ln+wd0.01`, `droq0.01`, `reset100k`, `none`, … → a critic regularizer."""

from __future__ import annotations

import dataclasses
import re

# Default strengths when a token carries no number (paper, Appendix "Implementation Details").
DEFAULT_WD = 0.01
DEFAULT_DO = 0.03
DEFAULT_DROQ = 0.01
# Above networks.SPARSE_RATE, dropout masks keep a unit when a 16-bit draw falls below
# round(keep·2¹⁶): a rate must be 0 or within [2⁻¹⁶, 1 − 2⁻¹⁶], the masks' resolution (one bound for
# every rate, so an agent's valid specs do not depend on the device or the drawing method).
MIN_DROPOUT, MAX_DROPOUT = 2.0**-16, 1.0 - 2.0**-16

#: The paper's AVTD set (Section 5).
PAPER_AGENTS: tuple[str, ...] = ("ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01")

_TOKEN = re.compile(r"^(ln|wd|do|droq|sn|fn|reset|none)([0-9.eE+-]*)([kKmM]?)$")
GRAMMAR_HELP = (
    "tokens joined by '+': none, ln, wd[<coef>], do[<rate>], droq[<rate>], sn, fn, reset<steps>[k|m]"
    " (e.g. ln+wd0.01, droq0.01, reset100k)"
)


class SpecError(ValueError):
    """An agent spec that does not follow the grammar."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class RegularizerSpec:
    """How one agent's critic is regularized. Every field is on the critic only."""

    name: str
    """The spec string this was parsed from (the agent's name)."""
    layer_norm: bool = False
    """LayerNorm right before each ReLU, with learned scale and bias."""
    weight_decay: float = 0.0
    """AdamW decoupled decay on the hidden weight matrices (not biases, LN, or the last layer)."""
    dropout: float = 0.0
    """Dropout rate before each ReLU (before LN when both); also active in targets (DroQ)."""
    spectral_norm: bool = False
    """Spectral normalization of the penultimate (hidden→hidden) layer."""
    feature_norm: bool = False
    """Q = wᵀ f / ‖f‖₂ before the last layer."""
    reset_every: int | None = None
    """Re-initialize the whole agent every this many env steps (the buffer stays)."""


def _number(token: str, digits: str, default: float | None) -> float:
    if not digits:
        if default is None:
            raise SpecError(f"spec token {token!r} needs a number; {GRAMMAR_HELP}")
        return default
    try:
        return float(digits)
    except ValueError:
        raise SpecError(f"spec token {token!r} has a bad number {digits!r}; {GRAMMAR_HELP}") from None


def parse_agent_spec(spec: str) -> RegularizerSpec:
    """Parses one agent spec.

    Args:
        spec: e.g. ``"ln+wd0.01"``.

    Returns:
        The regularizer the spec names; its ``name`` is the spec as given.

    Raises:
        SpecError: the spec does not follow the grammar, or a value is out of range.
    """
    spec = spec.strip()
    if not spec:
        raise SpecError(f"empty agent spec; {GRAMMAR_HELP}")
    fields: dict[str, object] = {}
    for token in spec.lower().split("+"):
        m = _TOKEN.match(token)
        if m is None:
            raise SpecError(f"unknown agent spec token {token!r} in {spec!r}; {GRAMMAR_HELP}")
        kind, digits, suffix = m.groups()
        if suffix and kind != "reset":
            raise SpecError(f"spec token {token!r}: only reset takes a k/m suffix; {GRAMMAR_HELP}")
        if kind in fields or (kind in ("do", "droq") and ("do" in fields or "droq" in fields)):
            raise SpecError(f"spec token {token!r} repeats a regularizer in {spec!r}")
        if kind == "none":
            if digits or spec.lower() != "none":
                raise SpecError(f"'none' stands alone; got {spec!r}")
            fields["none"] = True
        elif kind in ("ln", "sn", "fn"):
            if digits:
                raise SpecError(f"spec token {token!r} takes no number; {GRAMMAR_HELP}")
            fields[kind] = True
        elif kind == "wd":
            fields["wd"] = _number(token, digits, DEFAULT_WD)
        elif kind == "do":
            fields["do"] = _number(token, digits, DEFAULT_DO)
        elif kind == "droq":
            fields["droq"] = _number(token, digits, DEFAULT_DROQ)
        elif kind == "reset":
            scale = {"": 1, "k": 1_000, "m": 1_000_000}[suffix.lower()]
            steps = _number(token, digits, None) * scale
            if steps < 1 or steps != int(steps):
                raise SpecError(f"spec token {token!r}: reset period must be a positive integer")
            fields["reset"] = int(steps)
    dropout = float(fields.get("do", fields.get("droq", 0.0)))  # type: ignore[arg-type]
    if dropout != 0.0 and not MIN_DROPOUT <= dropout <= MAX_DROPOUT:
        raise SpecError(f"dropout rate in {spec!r} must be 0 or between 2^-16 and 1 - 2^-16 (the masks' "
                        f"resolution: {MIN_DROPOUT:.3g} to {MAX_DROPOUT}); got {dropout}")
    wd = float(fields.get("wd", 0.0))  # type: ignore[arg-type]
    if wd < 0:
        raise SpecError(f"weight decay in {spec!r} must be ≥ 0; got {wd}")
    return RegularizerSpec(
        name=spec,
        # DroQ = dropout followed by LayerNorm (Hiraoka et al., 2021).
        layer_norm=bool(fields.get("ln", False)) or "droq" in fields,
        weight_decay=wd,
        dropout=dropout,
        spectral_norm=bool(fields.get("sn", False)),
        feature_norm=bool(fields.get("fn", False)),
        reset_every=fields.get("reset"),  # type: ignore[arg-type]
    )


def with_feature_norm(spec: RegularizerSpec) -> RegularizerSpec:
    """Adds FN, as the paper's offline analysis does for every critic except DroQ's (Section 3)."""
    if spec.feature_norm or spec.layer_norm and spec.dropout > 0:
        return spec
    return dataclasses.replace(spec, feature_norm=True)
