"""A real Prometheus: promtool checks deploy/prometheus/, and a server scrapes a real run's endpoint."""

from __future__ import annotations

import math
import subprocess

import pytest
from observability_support import AGENTS, DEPLOY, STEPS, LiveRun, require

PROM = DEPLOY / "prometheus"


def _same(a: float | None, b: float) -> bool:
    """metrics.jsonl's null is Prometheus' NaN; anything else must be the same float64."""
    return math.isnan(b) if a is None else a == b


def test_promtool_checks_config_and_rules() -> None:
    promtool = require("promtool")
    config = subprocess.run([promtool, "check", "config", str(PROM / "prometheus.yml")],
                            capture_output=True, text=True)
    assert config.returncode == 0, config.stdout + config.stderr
    assert "avtd.rules.yml" in config.stdout + config.stderr  # The config really loads the rule file.
    rules = sorted(PROM.glob("*.rules.yml"))
    assert rules, "no alert rules in deploy/prometheus/"
    checked = subprocess.run([promtool, "check", "rules", *map(str, rules)], capture_output=True, text=True)
    assert checked.returncode == 0, checked.stdout + checked.stderr


def test_promtool_unit_tests_of_the_alerts() -> None:
    promtool = require("promtool")
    tests = sorted((PROM / "tests").glob("*.test.yml"))
    assert tests
    done = subprocess.run([promtool, "test", "rules", *map(str, tests)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "SUCCESS" in done.stdout + done.stderr


def _samples(run: LiveRun, expr: str) -> dict[tuple, dict[float, float]]:
    """Raw scraped samples of `expr` (a range selector) by series labels, then by scrape timestamp."""
    assert run.prometheus is not None
    out: dict[tuple, dict[float, float]] = {}
    for series in run.prometheus.query(expr):
        key = tuple(sorted((k, v) for k, v in series["metric"].items() if k != "__name__"))
        out[key] = {float(t): float(v) for t, v in series["values"]}
    return out


@pytest.mark.slow
def test_prometheus_scrapes_the_values_the_run_logged(live_run: LiveRun) -> None:
    require("prometheus")
    run, prom = live_run, live_run.prometheus
    assert prom is not None
    by_step = {r["env_steps"]: r for r in run.records}
    assert sorted(by_step) == list(range(100, STEPS + 1, 100))
    steps = next(iter(_samples(run, "avtd_evaluation_env_steps[10m]").values()))
    assert steps, "Prometheus never scraped the run"
    # The CLI waits for a scrape of its last record before it closes the endpoint.
    assert max(steps.values()) == STEPS, f"the final record was not scraped: {sorted(set(steps.values()))}"
    valid = _samples(run, "avtd_validation_td_error[10m]")
    assert {dict(k)["agent"] for k in valid} == set(AGENTS)
    checked = 0
    for key, values in valid.items():
        agent = dict(key)["agent"]
        for t, v in values.items():
            if t not in steps:  # A scrape before the first record: the gauges' initial NaN, no step yet.
                assert math.isnan(v), (agent, t, v)
                continue
            record = by_step[int(steps[t])]  # Same scrape, same timestamp: one consistent record.
            assert _same(record["agents"][agent]["valid_td"], v), (agent, record["env_steps"], v)
            checked += 1
    assert checked >= len(AGENTS)
    # Instant query at the final scrape: every agent present, equal to the last line of metrics.jsonl.
    final_t = max(t for t, s in steps.items() if s == STEPS)
    final = by_step[STEPS]
    result = {s["metric"]["agent"]: float(s["value"][1]) for s in prom.query("avtd_validation_td_error", final_t)}
    assert set(result) == set(AGENTS)
    for agent in AGENTS:
        assert final["agents"][agent]["valid_td"] is not None  # Held-out data exists by the end.
        assert result[agent] == final["agents"][agent]["valid_td"]
    updates = {s["metric"]["agent"]: float(s["value"][1])
               for s in prom.query("avtd_learner_updates_total", final_t)}
    assert updates == {a: float(final["agents"][a]["updates"]) for a in AGENTS}
    greedy = {s["metric"]["agent"]: float(s["value"][1]) for s in prom.query("avtd_greedy_agent", final_t)}
    assert greedy == {a: float(a == final["greedy_agent"]) for a in AGENTS}
    assert float(prom.query("avtd_env_steps_total", final_t)[0]["value"][1]) == STEPS
    replay = {s["metric"]["split"]: float(s["value"][1]) for s in prom.query("avtd_replay_transitions", final_t)}
    assert replay == {"train": final["train_transitions"], "heldout": final["heldout_transitions"]}


@pytest.mark.slow
def test_recording_rule_follows_the_greedy_agent(live_run: LiveRun) -> None:
    require("prometheus")
    recorded = _samples(live_run, "avtd:greedy_validation_td_error[10m]")
    assert len(recorded) == 1, recorded  # One run, one series: the agent label is aggregated away.
    greedy_tds = {r["agents"][r["greedy_agent"]]["valid_td"] for r in live_run.records if r["greedy_agent"]}
    values = [v for v in next(iter(recorded.values())).values() if not math.isnan(v)]
    assert values, "the rule never saw a greedy agent with a validation TD error"
    assert set(values) <= greedy_tds
