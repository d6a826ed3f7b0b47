"""The agent spec grammar: what each spec means, and that bad specs are refused by name."""

from __future__ import annotations

import pytest

from avtd_dist.config import ConfigError, ExperimentConfig
from avtd_dist.specs import PAPER_AGENTS, SpecError, parse_agent_spec, with_feature_norm


@pytest.mark.parametrize(("spec", "fields"), [
    ("none", dict(layer_norm=False, weight_decay=0.0, dropout=0.0)),
    ("ln", dict(layer_norm=True, weight_decay=0.0, dropout=0.0)),
    ("wd0.01", dict(layer_norm=False, weight_decay=0.01)),
    ("wd", dict(weight_decay=0.01)),
    ("ln+wd0.01", dict(layer_norm=True, weight_decay=0.01)),
    ("do0.03", dict(layer_norm=False, dropout=0.03)),
    ("do", dict(dropout=0.03)),
    # DroQ is dropout + LayerNorm (Hiraoka et al.).
    ("droq0.01", dict(layer_norm=True, dropout=0.01)),
    ("droq", dict(layer_norm=True, dropout=0.01)),
    ("droq0.03", dict(layer_norm=True, dropout=0.03)),
    ("sn", dict(spectral_norm=True, layer_norm=False)),
    ("fn", dict(feature_norm=True)),
    ("reset100k", dict(reset_every=100_000)),
    ("reset2m", dict(reset_every=2_000_000)),
    ("reset500", dict(reset_every=500)),
    ("ln+reset200k", dict(layer_norm=True, reset_every=200_000)),
    ("sn+fn+wd1e-3", dict(spectral_norm=True, feature_norm=True, weight_decay=1e-3)),
])
def test_spec_meanings(spec: str, fields: dict) -> None:
    parsed = parse_agent_spec(spec)
    assert parsed.name == spec
    for key, value in fields.items():
        assert getattr(parsed, key) == pytest.approx(value), key


@pytest.mark.parametrize("spec", [
    "", "lnx", "ln+ln", "do0.1+droq0.01", "none+ln", "ln0.5", "reset", "reset0", "wd-1", "do1.5", "wd0.01k",
    "reset1.5",
])
def test_bad_specs_are_refused(spec: str) -> None:
    with pytest.raises(SpecError):
        parse_agent_spec(spec)


def test_paper_set_parses_to_the_papers_regularizers() -> None:
    parsed = [parse_agent_spec(s) for s in PAPER_AGENTS]
    assert [(p.layer_norm, p.weight_decay, p.dropout) for p in parsed] == [
        (True, 0.01, 0.0), (True, 0.0, 0.0), (False, 0.01, 0.0), (True, 0.0, 0.03), (True, 0.0, 0.01)]


def test_with_feature_norm_skips_droq() -> None:
    assert with_feature_norm("ln") == "ln+fn" and with_feature_norm("none") == "fn"
    assert with_feature_norm("droq0.01") == "droq0.01" and with_feature_norm("sn+fn") == "sn+fn"


def test_config_names_the_agents_field_for_a_bad_spec() -> None:
    with pytest.raises(ConfigError) as e:
        ExperimentConfig(agents=("ln", "bogus"))
    assert e.value.field == "agents" and "bogus" in str(e.value)


@pytest.mark.parametrize(("kwargs", "field"), [
    (dict(utd=0), "utd"), (dict(agents=("ln", "ln")), "agents"), (dict(steps=0), "steps"),
    (dict(compile="yes"), "compile"),
])
def test_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        ExperimentConfig(**kwargs)
    assert e.value.field == field


def test_networks_are_compiled_on_cuda_by_default_and_when_asked() -> None:
    assert not ExperimentConfig().compiles and ExperimentConfig(device="cuda").compiles
    assert ExperimentConfig(compile="on").compiles and not ExperimentConfig(device="cuda:1", compile="off").compiles


@pytest.mark.parametrize("spec", ["do0.999999", "do0.000001", "droq1e-7"])
def test_a_dropout_rate_within_the_masks_resolution_or_zero(spec: str) -> None:
    # The masks compare 16-bit uniforms with round(keep·2¹⁶): a rate that rounds keep to 0 or to 1 is refused.
    assert parse_agent_spec("do0.9999").dropout == 0.9999
    assert parse_agent_spec("do0.0001").dropout == 0.0001
    with pytest.raises(SpecError, match="between 2\\^-16 and 1 - 2\\^-16"):
        parse_agent_spec(spec)
