"""The control logic without Ray: rate-limiter arithmetic, stale reports, resource plans."""

from __future__ import annotations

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


def test_a_first_sigint_asks_for_a_graceful_stop_and_a_second_interrupts(make_config, tmp_path) -> None:  # noqa: ANN001
    """The driver's handler, with real signals: run_service holds it from the actors' start to the final stop."""
    import os
    import signal
    import time

    from avtd_dist.service.driver import Service

    service = Service(make_config(), tmp_path)  # No actor starts: only the handler is exercised.
    before = signal.getsignal(signal.SIGINT)
    with service.sigint_stops():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # The handler runs between bytecodes of the main thread.
        assert service.stop_requested
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGINT) is before
