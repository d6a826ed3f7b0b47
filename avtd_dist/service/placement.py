"""Resource requests of the service's actors, checked against the cluster before anything starts.

A laptop has fewer cores than the service has actors, so requests are fractional: the small
actors take a fixed share and the learners split the rest evenly unless `service.learner_cpus`
says otherwise. A request the cluster can never place fails here with a ConfigError naming the
field, instead of leaving actors pending forever.
"""

from __future__ import annotations

import dataclasses
import math

from avtd_dist.config import ConfigError, ExperimentConfig
from avtd_dist.service.env_core import learner_groups

# CPUs Ray reserves for each non-learner actor (logical shares; the OS schedules the threads).
SMALL_CPUS = {"replay": 0.1, "selector": 0.05, "env_worker": 0.25, "evaluator": 0.2}


@dataclasses.dataclass(frozen=True)
class Plan:
    learners: int
    learner_cpus: float
    learner_gpus: float
    torch_threads: int  # Per learner: its CPU share, at least one.
    small: dict[str, float]


def plan(config: ExperimentConfig, nodes: list[dict[str, float]]) -> Plan:
    """The resource plan for `config` on a cluster whose alive nodes have `nodes` resources.

    Raises:
        ConfigError: the cluster cannot hold the request, ever.
    """
    sv, n = config.service, len(learner_groups(config))
    total_cpus = sum(nd.get("CPU", 0.0) for nd in nodes)
    total_gpus = sum(nd.get("GPU", 0.0) for nd in nodes)
    small = sum(SMALL_CPUS.values())
    if config.device.startswith("cuda") and sv.learner_gpus == 0:
        raise ConfigError("service.learner_gpus", f"device {config.device} needs learner_gpus > 0 on the Ray backend")
    if sv.learner_gpus * n > total_gpus + 1e-9:
        raise ConfigError("service.learner_gpus", f"{n} learners × {sv.learner_gpus} GPUs need {sv.learner_gpus * n:g} "
                          f"GPUs; the cluster has {total_gpus:g}")
    if sv.learner_gpus >= 1 and not any(nd.get("GPU", 0.0) >= sv.learner_gpus for nd in nodes):
        raise ConfigError("service.learner_gpus", f"no node has {sv.learner_gpus:g} GPUs")
    if sv.learner_cpus is None:
        share = (total_cpus - small) / n
        if share <= 0:
            raise ConfigError("service.learner_cpus", f"the cluster has {total_cpus:g} CPUs; the service needs "
                              f"more than {small:g}")
        cpus = math.floor(share * 100) / 100
    else:
        cpus = sv.learner_cpus
        if cpus * n + small > total_cpus + 1e-9:
            raise ConfigError("service.learner_cpus", f"{n} learners × {cpus:g} CPUs + {small:g} for the other "
                              f"actors need {cpus * n + small:g} CPUs; the cluster has {total_cpus:g}")
        if not any(nd.get("CPU", 0.0) >= cpus for nd in nodes):
            raise ConfigError("service.learner_cpus", f"no node has {cpus:g} CPUs for one learner")
    return Plan(n, cpus, sv.learner_gpus, max(1, int(cpus)), dict(SMALL_CPUS))
