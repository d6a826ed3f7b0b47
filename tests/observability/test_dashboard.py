"""The Grafana dashboard and the alert rules use only metrics Telemetry really exports, in valid PromQL."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator

import pytest
import yaml
from observability_support import DEPLOY, Prometheus

from avtd_dist.telemetry import Telemetry

DASHBOARD = DEPLOY / "grafana" / "avtd-dashboard.json"
RULES = DEPLOY / "prometheus" / "avtd.rules.yml"
# Grafana's variables, replaced by what Grafana would send.
GRAFANA_VARS = {"$__rate_interval": "1m", "$__interval": "1m", "$__range": "1h", "$job": ".*", "$instance": ".*"}
KEYWORDS = {"and", "or", "unless", "by", "without", "on", "ignoring", "group_left", "group_right", "bool",
            "offset", "inf", "nan"}
PROMETHEUS_OWN = {"up"}  # Written by Prometheus itself for every target.


def grafana_to_promql(expr: str) -> str:
    for var, value in GRAFANA_VARS.items():
        expr = expr.replace(var, value)
    return expr


def metric_names(expr: str) -> set[str]:
    """The metric names an expression selects (not functions, keywords, label names or durations)."""
    grafana = re.fullmatch(r"\s*label_values\((.*),\s*[A-Za-z_]\w*\s*\)\s*", expr, re.S)
    if grafana:  # Grafana's label_values(selector, label): the label is not a metric.
        expr = grafana.group(1)
    expr = re.sub(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'', '""', grafana_to_promql(expr))
    expr = re.sub(r"\{[^}]*\}", " ", expr)  # Label matchers.
    expr = re.sub(r"\[[^\]]*\]", " ", expr)  # Ranges and subqueries.
    expr = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", expr)
    expr = re.sub(r"\boffset\s+\S+", " ", expr)
    names = set()
    for m in re.finditer(r"\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|([A-Za-z_:][A-Za-z0-9_:]*)(\s*\()?", expr):
        name, call = m.group(1), m.group(2)
        if name and not call and name.lower() not in KEYWORDS:
            names.add(name)
    return names


@pytest.mark.parametrize(("expr", "names"), [
    ('rate(avtd_learner_updates_total{job=~"$job"}[$__rate_interval])', {"avtd_learner_updates_total"}),
    ("max without (agent) (a_x and on (job, instance, agent) (b_y == 1))", {"a_x", "b_y"}),
    ("x_1 > 1.1e3 * (x_1 offset 30m) and deriv(x_1[30m:1m]) > 0", {"x_1"}),
    ('up{job=~"avtd.*"} == 0', {"up"}),
    ('label_values(avtd_env_steps_total{job=~"$job"}, instance)', {"avtd_env_steps_total"}),
    ('sum by (split) (increase(avtd:foo:rate5m{split="train"}[1h]))', {"avtd:foo:rate5m"}),
])
def test_metric_name_extraction(expr: str, names: set[str]) -> None:
    assert metric_names(expr) == names


def dashboard_exprs() -> Iterator[tuple[str, str]]:
    """(where, expression) for every panel target and templating query of the dashboard."""
    dash = json.loads(DASHBOARD.read_text())
    for panel in dash["panels"]:
        for target in panel.get("targets", []):
            yield f"panel {panel['title']!r} {target['refId']}", target["expr"]
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            query = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
            yield f"variable {var['name']}", query


def rule_exprs() -> Iterator[tuple[str, str]]:
    for group in yaml.safe_load(RULES.read_text())["groups"]:
        for rule in group["rules"]:
            yield rule.get("alert") or rule["record"], rule["expr"]


def recorded_names() -> set[str]:
    return {rule["record"] for g in yaml.safe_load(RULES.read_text())["groups"] for rule in g["rules"]
            if "record" in rule}


def test_dashboard_and_rules_use_only_exported_metrics() -> None:
    exported = Telemetry(["ln", "wd0.01"]).sample_names()  # From the registry, not a hand-written list.
    assert "avtd_validation_td_error" in exported
    used: set[str] = set()
    for where, expr in [*dashboard_exprs(), *rule_exprs()]:
        names = metric_names(expr)
        assert names, f"{where}: no metric in {expr!r}"
        unknown = names - exported - recorded_names() - PROMETHEUS_OWN
        assert not unknown, f"{where} uses {sorted(unknown)}, which Telemetry does not export"
        used |= names
    # The dashboard shows what the issue asks for.
    for name in ("avtd_validation_td_error", "avtd_greedy_agent", "avtd_eval_return", "avtd_learner_updates_total",
                 "avtd_rate_limiter_wait_seconds_total"):
        assert name in used, name


def test_dashboard_panels() -> None:
    dash = json.loads(DASHBOARD.read_text())
    panels = {p["title"]: p for p in dash["panels"]}
    assert len({p["id"] for p in dash["panels"]}) == len(dash["panels"])
    td = panels["Validation TD error per agent"]
    assert td["fieldConfig"]["defaults"]["custom"]["scaleDistribution"] == {"type": "log", "log": 10}
    assert td["targets"][0]["legendFormat"] == "{{agent}}"
    assert panels["Greedy agent over time"]["type"] == "state-timeline"
    assert "rate(avtd_learner_updates_total" in panels["Learner updates/s"]["targets"][0]["expr"]
    for p in dash["panels"]:
        assert 0 <= p["gridPos"]["x"] and p["gridPos"]["x"] + p["gridPos"]["w"] <= 24, p["title"]
        for t in p.get("targets", []):
            assert t["datasource"]["uid"] == "${datasource}", p["title"]


def test_every_expression_parses_in_a_real_prometheus(prometheus: Prometheus | None) -> None:
    if prometheus is None:
        pytest.skip("prometheus is not installed (apt-get install -y prometheus); CI is unset, so skipping")
    for where, expr in [*dashboard_exprs(), *rule_exprs()]:
        if expr.startswith("label_values("):
            continue  # Grafana's own function, not PromQL.
        answer = prometheus.api("query", query=grafana_to_promql(expr))
        assert answer["status"] == "success", f"{where}: {answer.get('error')}"
    broken = prometheus.api("query", query="rate(avtd_env_steps_total[1m]")  # The check can fail.
    assert broken["status"] == "error"
