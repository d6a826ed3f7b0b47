"""Rank tables and aggregate scores against hand-made inputs with hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avtd_dist.analysis import aggregate, ranks


def _t(seed: int, step: int, utd: int, ret: float, valid: float, train: float, gap: float,
       bias: float | None) -> dict:
    return {"env": "E", "seed": seed, "agent": "fn", "mode": "shuffled", "step": step, "utd": utd,
            "eval_return": ret, "valid_td": valid, "train_td": train, "q_gap": gap, "mc_bias": bias}


TANDEM = [
    # seed 0, step 100: returns rank UTD 1, 3, 9 as 1, 2, 3.
    _t(0, 100, 1, 10, 1, 3, 0.5, -5), _t(0, 100, 3, 5, 2, 2, 0.1, 1), _t(0, 100, 9, 1, 3, 1, 0.2, -0.5),
    # seed 0, step 200: returns 2, 8, 8 → ranks 3, 1.5, 1.5 (a tie).
    _t(0, 200, 1, 2, 3, 1, 0.1, 2), _t(0, 200, 3, 8, 1, 2, 0.3, -3), _t(0, 200, 9, 8, 2, 3, 0.2, 0.1),
    # seed 1, one step: returns rank 3, 2, 1; UTD 3 has no MC bias, so that metric skips the step.
    _t(1, 100, 1, 1, 3, 1, 1, 0.0), _t(1, 100, 3, 2, 2, 2, 1, None), _t(1, 100, 9, 3, 1, 3, 0, 0.0),
]


def test_return_ranks_best_is_one_and_ties_share() -> None:
    assert ranks.return_ranks([2, 8, 8]).tolist() == [3, 1.5, 1.5]


def test_selection_ranks_by_hand() -> None:
    raw = ranks.selection_ranks(TANDEM)
    u0, u1 = ("E", 0, "fn", "shuffled"), ("E", 1, "fn", "shuffled")
    assert raw["valid_td"] == {u0: 1.25, u1: 1.0}  # Picks UTD 1 (rank 1), then UTD 3 (1.5); seed 1: UTD 9.
    assert raw["train_td"] == {u0: 3.0, u1: 3.0}
    assert raw["q_gap"] == {u0: 2.5, u1: 1.0}
    assert raw["mc_bias"] == {u0: 2.25}  # Smallest |bias|: UTD 9 (rank 3), UTD 9 (1.5).


def test_steps_before_any_update_are_skipped() -> None:
    untrained = [{**r, "step": 50, "updates": 0, "eval_return": 100.0 * r["utd"]} for r in TANDEM[:3]]
    assert ranks.selection_ranks(TANDEM + untrained) == ranks.selection_ranks(TANDEM)


def test_selection_table_mean_and_se_over_units() -> None:
    rows = ranks.selection_table(TANDEM)
    assert [r["tasks"] for r in rows] == ["E", "all tasks"]
    total = rows[-1]
    assert total["valid_td"] == pytest.approx(1.125) and total["valid_td_se"] == pytest.approx(0.125)
    assert total["mc_bias"] == 2.25 and math.isnan(total["mc_bias_se"])


def _m(method: str, seed: int, step: int, ret: float, env: str = "E1") -> dict:
    return {"env": env, "method": method, "seed": seed, "step": step, "eval_return": ret}


RUNS = [
    _m("A", 0, 1, 3), _m("B", 0, 1, 2), _m("C", 0, 1, 1),
    _m("A", 0, 2, 1), _m("B", 0, 2, 1), _m("C", 0, 2, 5),
    _m("A", 1, 1, 0), _m("B", 1, 1, 1), _m("C", 1, 1, 2),
    _m("A", 1, 2, 9), _m("B", 1, 2, 9),  # C missing at this step: the step is skipped.
    _m("A", 0, 3, 100), _m("B", 0, 3, 0), _m("C", 0, 3, 0),  # Past max_step.
]


def test_method_table_by_hand() -> None:
    raw = ranks.method_ranks(RUNS, max_step=2)
    assert raw == {"A": {0: 1.75, 1: 3.0}, "B": {0: 2.25, 1: 2.0}, "C": {0: 2.0, 1: 1.0}}
    rows = ranks.method_table(RUNS, max_step=2)
    assert [r["method"] for r in rows] == ["C", "B", "A"]
    a = rows[-1]
    assert a["avg_rank"] == pytest.approx(2.375) and a["avg_rank_se"] == pytest.approx(0.625) and a["seeds"] == 2


def test_iqm_and_stratified_bootstrap() -> None:
    assert aggregate.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean(3, 4, 5, 6).
    # Resampling within each task keeps three 0s and three 10s in every replicate: IQM is always 5.
    assert aggregate.stratified_bootstrap_ci([np.zeros(3), np.full(3, 10.0)]) == (5.0, 5.0)
    rng = np.random.default_rng(0)
    cols = [rng.normal(size=8), rng.normal(2, 1, size=8)]
    lo, hi = aggregate.stratified_bootstrap_ci(cols, reps=500)
    assert lo < aggregate.iqm(np.concatenate(cols)) < hi
    assert aggregate.stratified_bootstrap_ci(cols, reps=500) == (lo, hi)  # Seeded.


SCORES = [_m("M", 0, 1, 2, "E"), _m("M", 0, 2, 4, "E"), _m("M", 1, 1, 6, "E"), _m("M", 1, 2, 8, "E"),
          *(_m("N", s, t, 1, "E") for s in (0, 1) for t in (1, 2))]


def test_normalized_scores_by_hand() -> None:
    assert aggregate.normalizers(SCORES, "max") == {"E": (0.0, 6.0)}  # Best seed-mean: M at step 2.
    by_max = aggregate.normalized_scores(SCORES, "max")
    assert by_max["M"]["E"] == pytest.approx({0: 0.5, 1: 7 / 6})
    by_minmax = aggregate.normalized_scores(SCORES, "minmax")
    assert by_minmax["M"]["E"][0] == pytest.approx(0.4) and by_minmax["N"]["E"] == {0: 0.0, 1: 0.0}
    rows = aggregate.aggregate_table(SCORES, "max", reps=200)
    assert [r["method"] for r in rows] == ["M", "N"] and rows[0]["runs"] == 2
    with pytest.raises(ValueError, match="use --normalize minmax"):
        aggregate.normalizers([_m("M", 0, 1, -3, "E")], "max")


def test_a_step_counts_only_if_every_utd_has_a_record() -> None:
    partial = [_t(0, 300, 1, 10, 1, 3, 0.5, -5), _t(0, 300, 3, 5, 2, 2, 0.1, 1)]  # UTD 9 has no record.
    assert ranks.selection_ranks(TANDEM + partial) == ranks.selection_ranks(TANDEM)


def test_method_ranks_rank_among_the_methods_each_task_has() -> None:
    # E2 ran only A and B: its steps rank A and B among themselves instead of being dropped.
    raw = ranks.method_ranks([*RUNS, _m("A", 0, 1, 5, "E2"), _m("B", 0, 1, 1, "E2")], max_step=2)
    assert raw["A"][0] == pytest.approx((1 + 2.5 + 1) / 3) and raw["B"][0] == pytest.approx((2 + 2.5 + 2) / 3)
    assert raw["C"] == {0: 2.0, 1: 1.0}  # C's ranks are E1's only.
    single = ranks.method_ranks([*RUNS, _m("A", 0, 1, 5, "E3")], max_step=2)
    assert single == ranks.method_ranks(RUNS, max_step=2)  # One method alone ranks nothing.


def test_score_curve_uses_the_max_step_normalizers() -> None:
    curve = aggregate.score_curve(SCORES, "max", max_step=1, reps=50)
    assert [(r["method"], r["step"]) for r in curve] == [("M", 1), ("N", 1)]  # Stops at max_step.
    # Normalized by the best seed mean up to step 1 (M: (2 + 6) / 2 = 4), as aggregate_table is.
    assert aggregate.normalizers(SCORES, "max", max_step=1) == {"E": (0.0, 4.0)}
    assert curve[0]["iqm"] == pytest.approx(np.mean([2 / 4, 6 / 4]))
    assert curve[1]["iqm"] == pytest.approx(1 / 4)
