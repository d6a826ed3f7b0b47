"""The selection sanity study: validation TD must tell agents broken on purpose from sound ones."""

from __future__ import annotations

import pytest

from avtd_dist.analysis import sanity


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
