"""Resource requests of the service's actors, checked against the cluster before anything starts.

A laptop has fewer cores than the service has actors, so requests are fractional: the small
actors take a fixed share and the learners split the rest evenly unless `service.learner_cpus`
says otherwise. A request the cluster can never place fails here with a ConfigError naming the
field, instead of leaving actors pending forever.
"""

from __future__ import annotations

import dataclasses
import math

from avtd_dist.config import ConfigError, ExperimentConfig, learner_groups

# CPUs Ray reserves for each non-learner actor (logical shares; the OS schedules the threads).
SMALL_CPUS = {"replay": 0.1, "selector": 0.05, "env_worker": 0.25, "evaluator": 0.2}


@dataclasses.dataclass(frozen=True)
class Plan:
    learners: int
    learner_cpus: float
    learner_gpus: float
    torch_threads: int  # Per learner: its CPU share, at least one.
    small: dict[str, float]


def _fits(nodes: list[dict[str, float]], n: int, cpus: float, gpus: float) -> bool:
    """Whether n learners of `cpus` CPUs and `gpus` GPUs, then the small actors, fit on `nodes`.

    Learners are alike, so any greedy placement packs floor(free / request) of them on each node;
    each goes to the node with the most free CPUs that holds it, and each small actor after them.
    """
    free = [[nd.get("CPU", 0.0), nd.get("GPU", 0.0)] for nd in nodes]
    tol = 1e-9
    for _ in range(n):
        fit = [f for f in free if f[0] >= cpus - tol and f[1] >= gpus - tol]
        if not fit:
            return False
        best = max(fit, key=lambda f: f[0])
        best[0] -= cpus
        best[1] -= gpus
    for c in sorted(SMALL_CPUS.values(), reverse=True):
        best = max(free, key=lambda f: f[0])
        if best[0] < c - tol:
            return False
        best[0] -= c
    return True


def _floor(x: float) -> float:
    return math.floor(x * 100 + 1e-6) / 100  # Hundredths of a CPU, rounded down.


def _unplaceable(learners: str, gpus: float, small: float, nodes: list[dict[str, float]]) -> ConfigError:
    with_gpus = f" ({gpus:g} GPUs each)" if gpus else ""
    cpus = ", ".join(f"{nd.get('CPU', 0.0):g}" for nd in nodes)
    return ConfigError("service.learner_cpus", f"{learners}{with_gpus} and the other actors ({small:g} CPUs) do "
                       f"not fit on nodes of {cpus} CPUs")


def plan(config: ExperimentConfig, nodes: list[dict[str, float]]) -> Plan:
    """The resource plan for `config` on a cluster whose alive nodes have `nodes` resources.

    With `service.learner_cpus` None, every learner gets the largest equal share with which all of
    them and the small actors fit on the nodes (on one machine: its CPUs less the small actors',
    split evenly); a share no node could hold would leave a learner pending forever.

    Raises:
        ConfigError: the cluster cannot hold the request, ever.
    """
    sv, n = config.service, len(learner_groups(config))
    total_cpus = sum(nd.get("CPU", 0.0) for nd in nodes)
    total_gpus = sum(nd.get("GPU", 0.0) for nd in nodes)
    small = sum(SMALL_CPUS.values())
    gpus = sv.learner_gpus
    if config.device.startswith("cuda") and gpus == 0:
        raise ConfigError("service.learner_gpus", f"device {config.device} needs learner_gpus > 0 on the Ray backend")
    if gpus * n > total_gpus + 1e-9:
        raise ConfigError("service.learner_gpus", f"{n} learners × {gpus:g} GPUs need {gpus * n:g} "
                          f"GPUs; the cluster has {total_gpus:g}")
    if gpus >= 1 and not any(nd.get("GPU", 0.0) >= gpus for nd in nodes):
        raise ConfigError("service.learner_gpus", f"no node has {gpus:g} GPUs")
    if sv.learner_cpus is None:
        if total_cpus - small <= 0:
            raise ConfigError("service.learner_cpus", f"the cluster has {total_cpus:g} CPUs; the service needs "
                              f"more than {small:g}")
        even = _floor((total_cpus - small) / n)
        # The shares at which some node holds exactly k learners (with or without the small actors).
        shares = {_floor((nd.get("CPU", 0.0) - extra) / k) for nd in nodes for k in range(1, n + 1)
                  for extra in (0.0, small)}
        candidates = sorted((x for x in shares | {even} if 0 < x <= even), reverse=True)
        cpus = next((x for x in candidates if _fits(nodes, n, x, gpus)), 0.0)
        if cpus <= 0:
            raise _unplaceable(f"{n} learners", gpus, small, nodes)
    else:
        cpus = sv.learner_cpus
        if cpus * n + small > total_cpus + 1e-9:
            raise ConfigError("service.learner_cpus", f"{n} learners × {cpus:g} CPUs + {small:g} for the other "
                              f"actors need {cpus * n + small:g} CPUs; the cluster has {total_cpus:g}")
        if not any(nd.get("CPU", 0.0) >= cpus for nd in nodes):
            raise ConfigError("service.learner_cpus", f"no node has {cpus:g} CPUs for one learner")
        if not _fits(nodes, n, cpus, gpus):
            raise _unplaceable(f"{n} learners × {cpus:g} CPUs", gpus, small, nodes)
    return Plan(n, cpus, gpus, max(1, int(cpus)), dict(SMALL_CPUS))
