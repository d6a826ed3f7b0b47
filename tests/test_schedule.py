"""The held-out schedule: ten training episodes, then one held-out episode (paper, Appendix "AVTD")."""

from __future__ import annotations

import pytest

from avtd_dist.schedule import EpisodeSchedule


@pytest.mark.parametrize(("every", "heldout"), [
    (10, [10, 21, 32, 43]),
    (1, [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31, 33, 35, 37, 39, 41, 43]),
    (3, [3, 7, 11, 15, 19, 23, 27, 31, 35, 39, 43]),
])
def test_which_episodes_are_held_out(every: int, heldout: list[int]) -> None:
    sched = EpisodeSchedule(every)
    assert [e for e in range(44) if sched.split_of(e) == "heldout"] == heldout


def test_ten_train_episodes_precede_each_heldout_one() -> None:
    sched = EpisodeSchedule(10)
    splits = [sched.next_episode() for _ in range(33)]
    assert [e for e, _ in splits] == list(range(33))
    text = "".join("H" if s == "heldout" else "T" for _, s in splits)
    assert text == ("T" * 10 + "H") * 3


def test_schedule_continues_from_the_episode_counter() -> None:
    full = EpisodeSchedule(10)
    first = [full.next_episode() for _ in range(25)]
    resumed = EpisodeSchedule(10, episodes_started=12)
    assert [resumed.next_episode() for _ in range(13)] == first[12:]
