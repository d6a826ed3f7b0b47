"""Telemetry: the contract names and types of docs/metrics.md, values from metrics.jsonl records, the endpoint."""

from __future__ import annotations

import math
import socket
import threading
import time
import urllib.request
from types import SimpleNamespace

import pytest
from observability_support import free_port
from prometheus_client import CollectorRegistry
from prometheus_client.parser import text_string_to_metric_families

from avtd_dist.config import ConfigError, ExperimentConfig, ServiceConfig
from avtd_dist.telemetry import Telemetry, attach

AGENTS = ["ln", "wd0.01"]
# The contract names of docs/metrics.md, copied on purpose: renaming one breaks dashboards and alerts.
CONTRACT = {
    "avtd_validation_td_error": ("gauge", {"agent"}), "avtd_train_td_error": ("gauge", {"agent"}),
    "avtd_q_gap": ("gauge", {"agent"}), "avtd_eval_return": ("gauge", {"agent"}),
    "avtd_learner_updates": ("counter", {"agent"}), "avtd_greedy_agent": ("gauge", {"agent"}),
    "avtd_env_steps": ("counter", set()), "avtd_episodes": ("counter", {"split"}),
    "avtd_replay_transitions": ("gauge", {"split"}),
}
RECORD = {
    "env_steps": 3000, "greedy_agent": "wd0.01", "eval_return": -151.25, "train_episodes": 14,
    "heldout_episodes": 1, "train_transitions": 2800, "heldout_transitions": 200, "nan_rejections": 2,
    "agents": {
        "ln": {"valid_td": 0.123456789012345, "train_td": 0.1, "q_gap": -0.5, "mc_bias": 3.0, "eval_return": None,
               "updates": 5000, "selected_frac": 0.25, "resets": 0},
        "wd0.01": {"valid_td": 0.0625, "train_td": 0.05, "q_gap": 0.25, "mc_bias": None, "eval_return": -151.25,
                   "updates": 5000, "selected_frac": 0.75, "resets": 1},
    },
}


def scrape(telemetry: Telemetry) -> dict[str, tuple[str, dict[tuple, float]]]:
    """GET /metrics and parse it with prometheus-client's own parser: family -> (type, {labels: value})."""
    with urllib.request.urlopen(f"http://127.0.0.1:{telemetry.port}/metrics", timeout=5) as r:
        text = r.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        out[family.name] = (family.type, {tuple(sorted(s.labels.items())): s.value for s in family.samples})
    return out


@pytest.fixture
def served() -> Telemetry:
    with Telemetry(AGENTS) as telemetry:
        telemetry.start_http()
        yield telemetry


def test_contract_names_types_and_labels(served: Telemetry) -> None:
    families = scrape(served)
    for name, (kind, labels) in CONTRACT.items():
        assert name in families, name
        assert families[name][0] == kind, name
        for key in families[name][1]:
            assert {k for k, _ in key} == labels, (name, key)
    assert {"avtd_learner_updates_total", "avtd_env_steps_total", "avtd_episodes_total"} <= served.sample_names()
    for name in served.sample_names():  # Conventions: prefix; counters end in _total; no agent name in a name.
        assert name.startswith("avtd_") and not any(a.replace(".", "_") in name for a in AGENTS), name


def test_series_exist_before_the_first_record(served: Telemetry) -> None:
    families = scrape(served)
    assert len(families["avtd_validation_td_error"][1]) == len(AGENTS)
    assert all(math.isnan(v) for v in families["avtd_validation_td_error"][1].values())
    assert families["avtd_greedy_agent"][1] == {(("agent", a),): 0.0 for a in AGENTS}
    assert families["avtd_learner_updates"][1] == {(("agent", a),): 0.0 for a in AGENTS}


def test_observe_record_sets_every_value_exactly(served: Telemetry) -> None:
    served.observe_record(RECORD)
    f = scrape(served)

    def agent(name: str, a: str) -> float:
        return f[name][1][(("agent", a),)]

    for a in AGENTS:
        fields = RECORD["agents"][a]
        assert agent("avtd_validation_td_error", a) == fields["valid_td"]  # Exact: no rounding on the way.
        assert agent("avtd_train_td_error", a) == fields["train_td"]
        assert agent("avtd_q_gap", a) == fields["q_gap"]
        assert agent("avtd_learner_updates", a) == fields["updates"]
        assert agent("avtd_selection_ratio", a) == fields["selected_frac"]
        assert agent("avtd_agent_resets", a) == fields["resets"]
    assert math.isnan(agent("avtd_eval_return", "ln"))  # null in the record: NaN, not a stale number.
    assert agent("avtd_eval_return", "wd0.01") == -151.25
    assert math.isnan(agent("avtd_mc_bias", "wd0.01"))
    assert f["avtd_greedy_agent"][1] == {(("agent", "ln"),): 0.0, (("agent", "wd0.01"),): 1.0}
    assert f["avtd_selected_eval_return"][1][()] == -151.25
    assert f["avtd_env_steps"][1][()] == 3000 and f["avtd_evaluation_env_steps"][1][()] == 3000
    assert f["avtd_episodes"][1] == {(("split", "heldout"),): 1.0, (("split", "train"),): 14.0}
    assert f["avtd_replay_transitions"][1] == {(("split", "heldout"),): 200.0, (("split", "train"),): 2800.0}
    assert f["avtd_nan_rejections"][1][()] == 2
    assert abs(f["avtd_last_evaluation_timestamp_seconds"][1][()] - time.time()) < 60


def test_operational_setters_and_bad_input(served: Telemetry) -> None:
    served.set_learner_updates("ln", 7)
    served.set_rate_limiter_wait("env_worker", 2.5)
    served.set_rate_limiter_wait("learner", 0.5, agent="wd0.01")
    served.set_weight_sync_lag("ln", 3)
    served.set_restarts("learner", 1, agent="ln")
    served.set_greedy("ln")
    f = scrape(served)
    assert f["avtd_learner_updates"][1][(("agent", "ln"),)] == 7
    waits = f["avtd_rate_limiter_wait_seconds"]
    assert waits[0] == "counter"
    assert waits[1] == {(("agent", ""), ("component", "env_worker")): 2.5,
                        (("agent", "wd0.01"), ("component", "learner")): 0.5}
    assert f["avtd_weight_sync_lag_updates"][1] == {(("agent", "ln"),): 3.0}
    assert f["avtd_actor_restarts"][1] == {(("agent", "ln"), ("component", "learner")): 1.0}
    assert served.value("avtd_greedy_agent", agent="ln") == 1.0
    with pytest.raises(ValueError, match="nope"):
        served.set_learner_updates("nope", 1)
    with pytest.raises(ValueError, match="split"):
        served.set_episodes("test", 1)
    with pytest.raises(ValueError, match="sn"):
        served.observe_record({"env_steps": 1, "agents": {"sn": {"valid_td": 1.0}}})
    with pytest.raises(ValueError, match="greedy"):
        served.set_greedy("sn")


def test_an_older_record_does_not_turn_live_counters_back(served: Telemetry) -> None:
    # The Ray service's live numbers run ahead of the evaluation a record describes.
    served.set_learner_updates("ln", 9000)
    served.set_env_steps(3500)
    served.set_episodes("train", 16)
    served.observe_record(RECORD)  # Taken at 3000 env steps, 5000 updates, 14 episodes.
    f = scrape(served)
    assert f["avtd_learner_updates"][1][(("agent", "ln"),)] == 9000  # Not back to 5000: no counter reset.
    assert f["avtd_learner_updates"][1][(("agent", "wd0.01"),)] == 5000  # Ahead of the live value (0).
    assert f["avtd_env_steps"][1][()] == 3500 and f["avtd_episodes"][1][(("split", "train"),)] == 16
    assert served.value("avtd_evaluation_env_steps") == 3000  # The gauges say which evaluation it was.
    assert served.value("avtd_validation_td_error", agent="ln") == RECORD["agents"]["ln"]["valid_td"]


def test_endpoint_is_loopback_and_private() -> None:
    a, b = Telemetry(AGENTS), Telemetry(["sn"], registry=CollectorRegistry())
    try:
        port_a, port_b = a.start_http(), b.start_http()
        assert port_a != port_b and a._server.server_address[0] == "127.0.0.1"  # noqa: SLF001
        a.observe_record(RECORD)
        assert scrape(b)["avtd_validation_td_error"][1].keys() == {(("agent", "sn"),)}  # Own registries.
        with pytest.raises(RuntimeError, match="already serving"):
            a.start_http()
    finally:
        a.close()
        b.close()
    with socket.socket() as s:  # Closed means the port is free again.
        s.bind(("127.0.0.1", port_a))


def test_close_waits_for_a_final_scrape(served: Telemetry) -> None:
    scrape(served)
    served.observe_record(RECORD)
    assert served.wait_for_scrape(0.05) is False  # Nobody read the new record yet.
    threading.Timer(0.3, scrape, args=(served,)).start()
    started = time.monotonic()
    assert served.wait_for_scrape(10) is True
    assert 0.2 < time.monotonic() - started < 5
    assert Telemetry(AGENTS).wait_for_scrape(10) is False  # Never scraped: no waiting at all.


def test_attach_wires_a_metrics_log() -> None:
    log = SimpleNamespace(sinks=[])
    assert attach(log, ExperimentConfig(agents=("ln",))) is None and log.sinks == []
    port = free_port()
    config = ExperimentConfig(agents=("ln",), service=ServiceConfig(metrics_port=port))
    telemetry = attach(log, config)
    assert telemetry is not None
    try:
        assert telemetry.port == port and log.sinks == [telemetry.observe_record]
        with pytest.raises(ConfigError, match="service.metrics_port"):  # The port is taken now.
            attach(SimpleNamespace(sinks=[]), config)
    finally:
        telemetry.close()
    with pytest.raises(ConfigError, match="metrics_port"):
        ServiceConfig(metrics_port=70000)
