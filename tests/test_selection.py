"""The ε-rule: frequencies (binomial bounds), NaN never chosen, uniform before scores, fixed agents."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avtd_dist.config import AVTDConfig, ExperimentConfig
from avtd_dist.selection import Selector

NAMES = ["ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01"]
DRAWS = 20_000


def _within_5_sigma(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 5 * math.sqrt(n * p * (1 - p)) + 1


def _counts(sel: Selector, n: int = DRAWS) -> np.ndarray:
    return np.bincount([sel.choose() for _ in range(n)], minlength=len(sel.names))


@pytest.mark.parametrize("eps", [0.1, 0.5, 0.0, 1.0])
def test_greedy_chosen_with_prob_one_minus_eps_plus_eps_over_k(eps: float) -> None:
    sel = Selector(NAMES, "valid_td", eps, np.random.default_rng(0))
    sel.update_scores(np.array([3.0, 2.0, 0.5, 4.0, 1.0]))  # Agent 2 has the lowest score.
    assert sel.greedy == 2
    counts = _counts(sel)
    k = len(NAMES)
    for a in range(k):
        p = 1 - eps + eps / k if a == 2 else eps / k
        if p in (0.0, 1.0):
            assert counts[a] == (DRAWS if p == 1.0 else 0)
        else:
            assert _within_5_sigma(int(counts[a]), DRAWS, p), (a, counts)
    assert sel.selected_fractions()["wd0.01"] == pytest.approx(counts[2] / DRAWS)


def test_nan_scores_are_never_chosen() -> None:
    sel = Selector(NAMES, "valid_td", 0.5, np.random.default_rng(1))
    sel.update_scores(np.array([np.nan, 2.0, np.inf, 0.1, np.nan]))
    counts = _counts(sel)
    assert counts[0] == counts[2] == counts[4] == 0
    # Available: agents 1 and 3; greedy 3 with 1 − ε + ε/2.
    assert _within_5_sigma(int(counts[3]), DRAWS, 0.75) and _within_5_sigma(int(counts[1]), DRAWS, 0.25)
    sel.update_scores(np.full(5, np.nan))
    assert sel.greedy is None
    assert all(_within_5_sigma(int(c), DRAWS, 0.2) for c in _counts(sel))


def test_uniform_before_any_score() -> None:
    sel = Selector(NAMES, "valid_td", 0.1, np.random.default_rng(2))
    assert sel.greedy is None
    counts = _counts(sel)
    assert all(_within_5_sigma(int(c), DRAWS, 0.2) for c in counts), counts


def test_fixed_is_always_that_agent() -> None:
    cfg = ExperimentConfig(agents=tuple(NAMES), avtd=AVTDConfig(selection="fixed:droq0.03"))
    assert cfg.epsilon == 0.0
    sel = Selector.from_config(cfg, np.random.default_rng(3))
    assert sel.greedy == 3
    assert _counts(sel, 2000).tolist() == [0, 0, 0, 2000, 0]
    sel.update_scores(np.array([0.0, 1.0, 1.0, 9.0, 1.0]))  # Scores do not matter for fixed:.
    assert _counts(sel, 500)[3] == 500


def test_random_selection_is_the_uniform_ensemble() -> None:
    cfg = ExperimentConfig(agents=tuple(NAMES), avtd=AVTDConfig(selection="random"))
    assert cfg.epsilon == 1.0
    sel = Selector.from_config(cfg, np.random.default_rng(4))
    sel.update_scores(np.array([0.0, 1.0, 2.0, 3.0, 4.0]))
    assert all(_within_5_sigma(int(c), DRAWS, 0.2) for c in _counts(sel))


def test_same_seed_same_choices_and_state_round_trip() -> None:
    a = Selector(NAMES, "valid_td", 0.1, np.random.default_rng(9))
    b = Selector(NAMES, "valid_td", 0.1, np.random.default_rng(9))
    for s in (a, b):
        s.update_scores(np.arange(5.0))
    assert [a.choose() for _ in range(200)] == [b.choose() for _ in range(200)]
    c = Selector(NAMES, "valid_td", 0.1, np.random.default_rng(123))
    c.load_state_dict(a.state_dict())
    assert [a.choose() for _ in range(200)] == [c.choose() for _ in range(200)]


def test_wrong_number_of_scores_is_refused() -> None:
    with pytest.raises(ValueError):
        Selector(NAMES, "valid_td", 0.1, np.random.default_rng(0)).update_scores(np.zeros(3))
