"""The control logic without Ray: rate-limiter arithmetic, stale reports, resource plans."""

from __future__ import annotations

import dataclasses
import math

import pytest

from avtd_dist.config import ConfigError, ServiceConfig
from avtd_dist.service.placement import SMALL_CPUS, plan
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.scoreboard import PushOrder, ScoreBoard


@pytest.mark.parametrize("inserted,updates,tol,learner_may,env_waits", [
    (100, 0, 0, 0, False),      # Warm-up: no update allowed, nothing to wait for.
    (101, 0, 0, 2, True),       # One transition past warm-up at UTD 2: 2 updates due.
    (101, 2, 0, 2, False),
    (110, 15, 5, 25, False),    # 20 due, 15 done: 5 behind is within the tolerance …
    (110, 14, 5, 25, True),     # … 6 behind is not.
    (110, 25, 5, 25, False),    # Ahead by the tolerance, and no further.
])
def test_rate_limiter(inserted, updates, tol, learner_may, env_waits):
    lim = RateLimiter(utd=2, warmup=100, tolerance=tol)
    assert lim.learner_limit(inserted) == learner_may
    assert lim.env_must_wait(inserted, [updates]) is env_waits
    assert lim.env_must_wait(inserted, []) is False  # No live learner: nothing to wait for.


def test_stale_or_missing_reports_are_not_selectable():
    board = ScoreBoard([[0], [1, 2]], stale_steps=100)
    assert board.greedy() is None and all(math.isnan(x) for x in board.vector())
    board.offer(0, {"env_steps": 100, "scores": [5.0]})
    assert board.tag() == 0  # Learner 1 is live but has not reported: the scores are not complete.
    board.offer(1, {"env_steps": 100, "scores": [3.0, 4.0]})
    assert board.greedy() == 1 and board.tag() == 100
    board.mark_down(1)  # Its learner stopped answering: agents 1 and 2 are out.
    assert board.greedy() == 0 and math.isnan(board.vector()[1])
    board.offer(1, None)  # Back, but restarted: no report yet.
    assert board.greedy() == 0
    board.offer(1, {"env_steps": 100, "scores": [3.0, 4.0]})
    board.offer(0, {"env_steps": 300, "scores": [5.0]})
    assert board.greedy() == 0  # Learner 1's report is 200 steps older than the newest: stale.
    board.offer(1, {"env_steps": 250, "scores": [3.0, 4.0]})
    assert board.greedy() == 1 and board.tag() == 250


def test_in_lockstep_a_down_or_behind_learner_holds_the_tag_with_its_scores():
    board = ScoreBoard([[0], [1, 2]], stale_steps=100, lockstep=True)
    board.offer(0, {"env_steps": 100, "scores": [5.0]})
    board.offer(1, {"env_steps": 100, "scores": [3.0, 4.0]})
    assert board.tag() == 100
    board.mark_down(1)  # Restarting: its scores of step 100 are still step 100's, and it holds the tag.
    board.offer(0, {"env_steps": 200, "scores": [6.0]})
    assert board.tag() == 100 and board.vector() == [6.0, 3.0, 4.0]
    board.offer(1, None)  # Back from its checkpoint, no report yet: the tag waits for it.
    assert board.tag() == 0
    board.offer(1, {"env_steps": 50, "scores": [1.0, 1.0]})  # Catching up: far behind, yet not skipped.
    assert board.tag() == 50 and board.vector()[1:] == [1.0, 1.0]
    board.offer(1, {"env_steps": 200, "scores": [3.5, 4.5]})
    assert board.tag() == 200 and board.vector() == [6.0, 3.5, 4.5]


def test_score_pushes_that_arrive_late_are_dropped():
    order = PushOrder()
    assert order.accept((100, 1)) and order.accept((100, 3))
    assert not order.accept((100, 2))  # Overtaken by push 3: its board is older.
    assert not order.accept((100, 3))  # A duplicate.
    assert order.accept([250, 1])  # A restarted selector (later start time) counts from 1 again.
    assert not order.accept((100, 4))  # The dead selector's last calls, delivered late.
    assert order.accept(None) and order.accept((250, 2))  # Unnumbered pushes pass and change nothing.


def test_fractional_plan_on_a_two_core_laptop_and_impossible_requests(make_config):
    laptop = [{"CPU": 2.0}]
    p = plan(make_config(agents=("ln", "wd0.01", "droq0.01", "do0.03", "sn")), laptop)
    assert p.learners == 5 and p.learner_cpus * 5 + sum(SMALL_CPUS.values()) <= 2.0 and p.torch_threads == 1
    with pytest.raises(ConfigError, match="service.learner_gpus"):
        plan(make_config(service=ServiceConfig(learner_gpus=0.5)), laptop)
    with pytest.raises(ConfigError, match="service.learner_cpus"):
        plan(make_config(service=ServiceConfig(learner_cpus=1.0)), laptop)
    with pytest.raises(ConfigError, match="no node has 4"):
        plan(make_config(service=ServiceConfig(learner_cpus=4.0)), [{"CPU": 3.0}] * 4)
    gpu = plan(make_config(device="cuda", service=ServiceConfig(learner_gpus=1.0)), [{"CPU": 8.0, "GPU": 2.0}])
    assert gpu.learner_gpus == 1.0 and gpu.torch_threads == 3


def _packs(p, nodes) -> bool:
    """Whether p's learners and small actors can be placed on nodes (first fit, largest free first)."""
    free = sorted((nd["CPU"] for nd in nodes), reverse=True)
    for need in [p.learner_cpus] * p.learners + sorted(p.small.values(), reverse=True):
        j = max(range(len(free)), key=lambda i: free[i])
        if free[j] < need - 1e-9:
            return False
        free[j] -= need
    return True


@pytest.mark.parametrize("nodes,per_learner,n,cpus", [
    ([{"CPU": 8.0}] * 4, 5, 1, 8.0),     # One fused learner: a whole node, not the cluster's 31.4 CPUs.
    ([{"CPU": 16.0}] * 2, 1, 5, 5.33),   # Five learners: three on one node, two on the other.
    ([{"CPU": 2.0}], 1, 5, 0.28),        # A laptop: the CPUs less the small actors', split evenly.
    ([{"CPU": 64.0}], 1, 5, 12.68),
])
def test_an_automatic_learner_share_fits_on_the_nodes(make_config, nodes, per_learner, n, cpus):
    config = make_config(agents=("ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01"),
                         service=ServiceConfig(agents_per_learner=per_learner))
    p = plan(config, nodes)
    assert (p.learners, p.learner_cpus) == (n, cpus) and _packs(p, nodes)
    assert not _packs(dataclasses.replace(p, learner_cpus=round(cpus + 0.01, 2)), nodes)  # The largest share.


def test_an_explicit_learner_share_that_cannot_be_packed_is_refused(make_config):
    five = make_config(agents=("ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01"),
                       service=ServiceConfig(learner_cpus=6.0))
    # 30 of 32 CPUs, but a 16-CPU node holds two 6-CPU learners: the fifth would wait forever.
    with pytest.raises(ConfigError, match=r"service.learner_cpus: 5 learners × 6 CPUs .* nodes of 16, 16 CPUs"):
        plan(five, [{"CPU": 16.0}] * 2)
    assert plan(five, [{"CPU": 18.0}, {"CPU": 13.0}]).learner_cpus == 6.0
    gpus = make_config(agents=("ln", "wd0.01", "sn"), device="cuda", service=ServiceConfig(learner_gpus=1.0))
    # Three 1-GPU learners on nodes of 2 and 1 GPUs: the CPU share is set by the 2-GPU node.
    p = plan(gpus, [{"CPU": 8.0, "GPU": 2.0}, {"CPU": 8.0, "GPU": 1.0}])
    assert p.learner_cpus == 4.0


def test_a_first_sigint_asks_for_a_graceful_stop_and_a_second_interrupts(make_config, tmp_path) -> None:  # noqa: ANN001
    """The driver's handler, with real signals: run_service holds it from the actors' start to the final stop."""
    import os
    import signal
    import time

    from avtd_dist.service.driver import Service

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for first, second in ((signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT)):  # SIGTERM: ray job stop.
        service = Service(make_config(), tmp_path)  # No actor starts: only the handler is exercised.
        with service.sigint_stops():
            os.kill(os.getpid(), first)
            time.sleep(0.05)  # The handler runs between bytecodes of the main thread.
            assert service.stop_requested
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), second)
                time.sleep(0.5)
    assert {sig: signal.getsignal(sig) for sig in before} == before
