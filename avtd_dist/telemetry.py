"""The Prometheus exporter: AVTD's diagnostics and the service's operational numbers (docs/metrics.md)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, Literal

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from avtd_dist.config import ConfigError

Kind = Literal["gauge", "counter"]

# name -> (type, help, label names). The first nine names are the stable contract (docs/metrics.md);
# the rest are what an operator needs. Counters keep the `_total` suffix in their exposed sample name.
METRICS: dict[str, tuple[Kind, str, tuple[str, ...]]] = {
    "avtd_validation_td_error": ("gauge", "Mean squared TD error of the agent's critics on D_heldout.", ("agent",)),
    "avtd_train_td_error": ("gauge", "Mean squared TD error of the agent's critics on a sample of D.", ("agent",)),
    "avtd_q_gap": ("gauge", "ΔQ = E[Q(s, a~π)] − E[Q(s, a~D)] over a sample of D.", ("agent",)),
    "avtd_eval_return": ("gauge", "Mean return of the agent's deterministic policy (NaN: not evaluated).",
                         ("agent",)),
    "avtd_learner_updates_total": ("counter", "Critic updates the agent's learner has done.", ("agent",)),
    "avtd_greedy_agent": ("gauge", "1 for the agent selection follows (lowest score), else 0.", ("agent",)),
    "avtd_env_steps_total": ("counter", "Environment steps taken (held-out episodes count).", ()),
    "avtd_episodes_total": ("counter", "Episodes finished, by split (train or heldout).", ("split",)),
    "avtd_replay_transitions": ("gauge", "Transitions inserted into the replay buffer, by split.", ("split",)),
    # Operator metrics.
    "avtd_selected_eval_return": ("gauge", "Mean return of the selected agent's deterministic policy "
                                           "(with none selected, the agents' mean): the reported return of AVTD.",
                                  ()),
    "avtd_mc_bias": ("gauge", "Monte-Carlo bias E[Q(s,a) − Q̂(s,a)] on evaluation trajectories.", ("agent",)),
    "avtd_selection_ratio": ("gauge", "Fraction of env steps the agent acted (as logged in metrics.jsonl).",
                             ("agent",)),
    "avtd_agent_resets_total": ("counter", "Re-initialisations of the agent by the Reset regularizer.", ("agent",)),
    "avtd_evaluation_env_steps": ("gauge", "Env step of the metrics.jsonl record the diagnostics come from.", ()),
    "avtd_last_evaluation_timestamp_seconds": ("gauge", "Unix time of the last evaluation record.", ()),
    "avtd_nan_rejections_total": ("counter", "Transitions rejected because they held NaN or inf.", ()),
    "avtd_rate_limiter_wait_seconds_total": ("counter", "Seconds spent blocked by the rate limiter, by component "
                                                        "(env_worker, learner) and agent.", ("component", "agent")),
    "avtd_weight_sync_lag_updates": ("gauge", "Learner updates the env worker's copy of the agent's actor is "
                                              "behind the learner.", ("agent",)),
    "avtd_actor_restarts_total": ("counter", "Restarts of a service actor, by component and agent.",
                                  ("component", "agent")),
    "avtd_agent_active": ("gauge", "1 while the agent trains and may act; 0 once pruning retired it.", ("agent",)),
}

# metrics.jsonl per-agent field -> metric.
_AGENT_FIELDS = {
    "valid_td": "avtd_validation_td_error", "train_td": "avtd_train_td_error", "q_gap": "avtd_q_gap",
    "eval_return": "avtd_eval_return", "updates": "avtd_learner_updates_total", "mc_bias": "avtd_mc_bias",
    "selected_frac": "avtd_selection_ratio", "resets": "avtd_agent_resets_total", "active": "avtd_agent_active",
}
_SPLITS = ("train", "heldout")
# Two default scrape intervals (15 s): long enough for Prometheus to read a run's final record.
FINAL_SCRAPE_TIMEOUT_S = 30.0


def _number(value: Any) -> float:
    """metrics.jsonl writes null for "not measured yet"; Prometheus' word for that is NaN."""
    return math.nan if value is None else float(value)


class _Store(Collector):
    """Current value of every series; exposes counters and gauges set from absolute values.

    prometheus-client's Counter can only be incremented, but our counters are owned by the
    components (learner.updates, collector.nan_rejections, …) and copied here. A counter that
    goes down (a learner restored from an older checkpoint) reads as a counter reset to Prometheus,
    which rate() already handles.
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.values: dict[str, dict[tuple[str, ...], float]] = {name: {} for name in METRICS}
        self.scraped = threading.Condition(self.lock)
        self.scrapes = 0  # Reads of the registry (HTTP scrapes).
        self.scrapes_at_record = 0  # `scrapes` when the last record arrived.

    def describe(self) -> Iterator[Metric]:
        return self._families({})  # Registration reads describe(), not collect(): it is no scrape.

    def set(self, name: str, labels: tuple[str, ...], value: float) -> None:
        with self.lock:
            self.values[name][labels] = value

    def collect(self) -> Iterator[Metric]:
        with self.lock:
            snapshot = {name: dict(series) for name, series in self.values.items()}
            self.scrapes += 1
            self.scraped.notify_all()
        return self._families(snapshot)

    @staticmethod
    def _families(snapshot: Mapping[str, Mapping[tuple[str, ...], float]]) -> Iterator[Metric]:
        for name, (kind, doc, labels) in METRICS.items():
            family = (CounterMetricFamily if kind == "counter" else GaugeMetricFamily)(name, doc, labels=list(labels))
            for label_values, value in sorted(snapshot.get(name, {}).items()):
                family.add_metric(list(label_values), value)
            yield family


class Telemetry:
    """AVTD's Prometheus metrics in their own registry, served over HTTP on demand.

    Feed it with `observe_record` (one metrics.jsonl record: every diagnostic of one evaluation)
    and, in the Ray service, with the `set_*` methods for numbers that change between evaluations.
    Every method is thread-safe; a scrape sees one consistent record.

    Args:
        agents: the agent names (spec strings); their series exist from the start (NaN / 0).
        registry: the registry to register in; None makes a private one (never the global one,
            so two runs in one process do not collide).
    """

    def __init__(self, agents: Iterable[str], registry: CollectorRegistry | None = None) -> None:
        self.agents = list(agents)
        self.registry = CollectorRegistry() if registry is None else registry
        self._store = _Store()
        self.registry.register(self._store)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.final_scrape_timeout = 0.0  # Seconds close() waits for the last record to be scraped.
        for agent in self.agents:
            for name in ("avtd_validation_td_error", "avtd_train_td_error", "avtd_q_gap", "avtd_eval_return",
                         "avtd_mc_bias", "avtd_selection_ratio"):
                self._store.set(name, (agent,), math.nan)
            self._store.set("avtd_learner_updates_total", (agent,), 0.0)
            self._store.set("avtd_agent_resets_total", (agent,), 0.0)
            self._store.set("avtd_agent_active", (agent,), 1.0)
        self.set_greedy(None)
        self.set_env_steps(0)
        for split in _SPLITS:
            self.set_episodes(split, 0)
            self.set_replay_transitions(split, 0)
        self.set_nan_rejections(0)

    # ----------------------------------------------------------------- from metrics.jsonl
    def observe_record(self, record: Mapping[str, Any]) -> None:
        """Sets the gauges and counters from one metrics.jsonl record (a MetricsLog sink).

        Fields the record lacks keep their previous value; a null field becomes NaN, as in the file.
        A counter never goes down here: on the Ray service the live numbers (set_*) run ahead of the
        evaluation a record describes, and a record's older total would read as a counter reset.
        """
        agents = record.get("agents", {})
        unknown = sorted(set(agents) - set(self.agents))
        if unknown or record.get("greedy_agent") not in (None, *self.agents):
            raise ValueError(f"record names agents {unknown or record['greedy_agent']} this Telemetry was not made "
                             f"for ({self.agents})")
        with self._store.lock:  # One lock for the whole record: a scrape never sees half of it.
            values = self._store.values

            def put(name: str, key: tuple[str, ...], value: float) -> None:
                if METRICS[name][0] == "counter":
                    value = max(value, values[name].get(key, value))
                values[name][key] = value

            for agent, fields in agents.items():
                for field, name in _AGENT_FIELDS.items():
                    if field in fields:
                        put(name, (agent,), _number(fields[field]))
            if "greedy_agent" in record:
                self._greedy_locked(record["greedy_agent"])
            if "eval_return" in record:
                put("avtd_selected_eval_return", (), _number(record["eval_return"]))
            if "env_steps" in record:
                put("avtd_env_steps_total", (), float(record["env_steps"]))
                put("avtd_evaluation_env_steps", (), float(record["env_steps"]))
            for split in _SPLITS:
                if f"{split}_episodes" in record:
                    put("avtd_episodes_total", (split,), float(record[f"{split}_episodes"]))
                if f"{split}_transitions" in record:
                    put("avtd_replay_transitions", (split,), float(record[f"{split}_transitions"]))
            if "nan_rejections" in record:
                put("avtd_nan_rejections_total", (), float(record["nan_rejections"]))
            values["avtd_last_evaluation_timestamp_seconds"][()] = time.time()
            self._store.scrapes_at_record = self._store.scrapes

    # ----------------------------------------------------------------- operational numbers (absolute values)
    def set_greedy(self, agent: str | None) -> None:
        """The agent selection currently follows (None: none yet, every series 0)."""
        with self._store.lock:
            self._greedy_locked(agent)

    def _greedy_locked(self, agent: str | None) -> None:
        if agent is not None and agent not in self.agents:
            raise ValueError(f"greedy agent {agent!r} is not one of {self.agents}")
        for a in self.agents:
            self._store.values["avtd_greedy_agent"][(a,)] = 1.0 if a == agent else 0.0

    def set_learner_updates(self, agent: str, total: int) -> None:
        """Critic updates agent `agent` has done in all (updates/s is rate() of it)."""
        self._store.set("avtd_learner_updates_total", (self._known(agent),), float(total))

    def set_env_steps(self, total: int) -> None:
        self._store.set("avtd_env_steps_total", (), float(total))

    def set_episodes(self, split: str, total: int) -> None:
        """Finished episodes of `split` (train | heldout)."""
        self._store.set("avtd_episodes_total", (self._split(split),), float(total))

    def set_replay_transitions(self, split: str, count: int) -> None:
        """Transitions inserted into D (train) or D_heldout (heldout) so far."""
        self._store.set("avtd_replay_transitions", (self._split(split),), float(count))

    def set_nan_rejections(self, total: int) -> None:
        self._store.set("avtd_nan_rejections_total", (), float(total))

    def set_rate_limiter_wait(self, component: str, seconds_total: float, agent: str = "") -> None:
        """Seconds `component` (env_worker | learner, with its agent) has waited on the rate limiter."""
        self._store.set("avtd_rate_limiter_wait_seconds_total", (component, self._known(agent, "")),
                        float(seconds_total))

    def set_weight_sync_lag(self, agent: str, updates: int) -> None:
        """Learner updates between the agent's learner and the actor weights the env worker acts with."""
        self._store.set("avtd_weight_sync_lag_updates", (self._known(agent),), float(updates))

    def set_restarts(self, component: str, total: int, agent: str = "") -> None:
        """Restarts of actor `component` (replay | learner | env_worker | evaluator | selector)."""
        self._store.set("avtd_actor_restarts_total", (component, self._known(agent, "")), float(total))

    def _known(self, agent: str, *allowed: str) -> str:
        if agent not in self.agents and agent not in allowed:
            raise ValueError(f"unknown agent {agent!r}; known: {self.agents}")
        return agent

    @staticmethod
    def _split(split: str) -> str:
        if split not in _SPLITS:
            raise ValueError(f"split must be train or heldout; got {split!r}")
        return split

    # ----------------------------------------------------------------- reading and serving
    def value(self, name: str, **labels: str) -> float:
        """The current value of one series (tests and status pages)."""
        key = tuple(labels.get(label, "") for label in METRICS[name][2])
        with self._store.lock:
            return self._store.values[name][key]

    def sample_names(self) -> set[str]:
        """Every sample name the registry exposes (counters with their `_total`)."""
        names = set()
        for family in self.registry.collect():
            names.add(family.name + "_total" if family.type == "counter" else family.name)
        return names

    def start_http(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Serves /metrics on host:port in a daemon thread; port 0 picks a free one. Returns the bound port.

        Loopback by default: the metrics say nothing secret, but an endpoint on every interface is a
        choice the operator makes (the KubeRay manifest binds 0.0.0.0 inside its pod).
        """
        if self._server is not None:
            raise RuntimeError(f"already serving on port {self.port}")
        self._server, self._thread = start_http_server(port, addr=host, registry=self.registry)
        return int(self._server.server_port)

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.server_port)

    def wait_for_scrape(self, timeout: float) -> bool:
        """Waits until the registry is read after the last record; False on timeout.

        Returns at once (False) when nothing ever scraped: then no Prometheus is waiting for it.
        """
        with self._store.scraped:
            if self._store.scrapes == 0:
                return False
            return self._store.scraped.wait_for(lambda: self._store.scrapes > self._store.scrapes_at_record,
                                                timeout)

    def close(self) -> None:
        """Stops the endpoint (idempotent); first waits ≤ `final_scrape_timeout` s for the last record's scrape.

        A short run ends seconds after its last evaluation: without the wait Prometheus would miss it.
        """
        if self._server is not None and self.final_scrape_timeout > 0:
            self.wait_for_scrape(self.final_scrape_timeout)
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            if self._thread is not None:
                self._thread.join(timeout=5)
            self._server = self._thread = None

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(config: Any) -> Telemetry | None:
    """The endpoint of a run's metrics when `config.service.metrics_port` is set; None otherwise.

    Serves on `config.service.metrics_host` (127.0.0.1 unless set) and the configured port. Its close()
    waits up to FINAL_SCRAPE_TIMEOUT_S for a scraper (if any has come) to read the final record.
    """
    port = config.service.metrics_port
    if port is None:
        return None
    telemetry = Telemetry(config.agents)
    telemetry.final_scrape_timeout = FINAL_SCRAPE_TIMEOUT_S
    try:
        telemetry.start_http(config.service.metrics_host, port)
    except OSError as e:  # Port taken, or an address this machine does not have.
        raise ConfigError("service.metrics_port", f"cannot serve metrics on {config.service.metrics_host}:{port}: "
                          f"{e.strerror or e}") from None
    return telemetry


def attach(log: Any, config: Any) -> Telemetry | None:
    """`serve`, with `observe_record` added to `log.sinks` (a rundir.MetricsLog)."""
    telemetry = serve(config)
    if telemetry is not None:
        log.sinks.append(telemetry.observe_record)
    return telemetry
