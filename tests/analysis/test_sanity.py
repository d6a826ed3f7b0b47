"""The selection sanity study: validation TD must tell agents broken on purpose from sound ones."""

from __future__ import annotations

import pytest

from avtd_dist.analysis import sanity
from avtd_dist.config import ConfigError


def test_verdict_checks_each_claim() -> None:
    agents = {"ln": (1.0, -300.0), "ln+wd0.01": (1.2, -400.0), "wd30": (15.0, -1500.0), "do0.9": (16.0, -1600.0)}
    record = {"greedy_agent": "ln", "eval_return": -300.0,
              "agents": {a: {"valid_td": v, "eval_return": r} for a, (v, r) in agents.items()}}
    v = sanity.verdict(record)
    assert v["broken_rank_higher"] and v["sound_selected"] and v["not_below_median"] and v["broken_learn_worse"]
    record["agents"]["do0.9"]["valid_td"] = 1.1  # A broken agent ranked between the sound ones.
    record["greedy_agent"], record["eval_return"] = "do0.9", -1600.0
    v = sanity.verdict(record)
    assert not v["broken_rank_higher"] and not v["sound_selected"] and not v["not_below_median"]


def test_the_overfit_candidates_and_their_verdict(tmp_path) -> None:  # noqa: ANN001
    c = sanity.study_config(0, 3000, "train_td", tmp_path, candidates="overfit")
    assert c.agents == (*sanity.SOUND, *sanity.OVERFIT) and c.utd == sanity.OVERFIT_UTD
    assert c.avtd.selection == "train_td"
    with pytest.raises(ConfigError, match="candidates"):
        sanity.study_config(0, 3000, "valid_td", tmp_path, candidates="mild")
    agents = {"ln": (2.0, 3.0, -200.0), "ln+wd0.01": (2.5, 3.5, -250.0), "none": (0.5, 6.0, -900.0)}
    record = {"greedy_agent": "none", "eval_return": -900.0,
              "agents": {a: {"train_td": t, "valid_td": v, "eval_return": r} for a, (t, v, r) in agents.items()}}
    v = sanity.overfit_verdict(record)
    assert v["overfit_lowest_train_td"] and v["overfit_largest_gap"] and v["overfit_highest_valid_td"]
    assert v["overfit_learns_worse"] and v["overfit_selected"] and v["valid_over_train"]["none"] == 12.0
    record["agents"]["none"]["train_td"] = 2.2  # Above ln's training TD; its gap (6 / 2.2) is still the largest.
    record["greedy_agent"] = "ln"
    v = sanity.overfit_verdict(record)
    assert not v["overfit_lowest_train_td"] and v["overfit_largest_gap"] and not v["overfit_selected"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):  # noqa: ANN201
    """The study over seeds 0, 1, 2 at 3,000 steps, full and pruned (one sitting for both tests)."""
    return sanity.run_study(tmp_path_factory.mktemp("sanity"), seeds=(0, 1, 2), steps=3000,
                            selections=("valid_td", sanity.PRUNED))


@pytest.mark.slow
def test_validation_td_selection_passes_the_sanity_study(study) -> None:
    for name, v in study["runs"].items():
        if not name.startswith("valid_td/"):
            continue
        assert v["broken_learn_worse"], (name, v["returns"])  # The construction holds: they are broken.
        assert v["broken_rank_higher"], (name, v["valid_td"])  # (a)
        assert v["sound_selected"], (name, v["greedy"])  # (b)
        assert v["not_below_median"], (name, v["eval_return"], v["median_return"])  # (c)


@pytest.mark.slow
def test_pruning_saves_updates_and_keeps_the_greedy_agent_in_the_sanity_study(study) -> None:
    """At least 40% of the agent-updates saved, with the full run's greedy agent."""
    results = study
    comparisons = results["pruning"]
    for seed, c in comparisons.items():
        assert c["updates_saved"] >= 0.4, (seed, c)
        assert set(c["retired"]) <= set(sanity.BROKEN), (seed, c)  # Only broken agents are ruled out.
        assert results["runs"][f"{sanity.PRUNED}/{seed}"]["sound_selected"], (seed, c)
    # Which of the two sound agents ends up selected is a close call that the data after a prune can tip:
    # measured, it was the same in all three seeds (docs/reproduction.md); two of three are required.
    assert sum(c["same_greedy"] for c in comparisons.values()) >= 2, comparisons
