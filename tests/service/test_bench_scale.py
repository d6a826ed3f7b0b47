"""`avtd-dist bench scale` end to end at a tiny size: both learner counts run, the numbers are sane.

The figures it prints on the default (Hopper, UTD 20, 256 units) are in the README; this checks the
harness itself: the window, the per-learner fraction on the learner's own clock, the medians.
"""

from __future__ import annotations

import re

import pytest

from avtd_dist.bench import scale


def _sample(t: float, *updates: int) -> scale.Sample:
    return (t, [{"updates": u} for u in updates])


def test_the_window_leaves_out_start_up_and_every_idle_tail() -> None:
    # Learner 0 finishes (1,000 updates) at t = 6 and idles; learner 1 finishes at t = 8; the run ends at 9.
    samples = [_sample(0, 0, 0), _sample(1, 50, 40), _sample(2, 200, 150), _sample(3, 400, 300),
               _sample(4, 600, 450), _sample(5, 800, 600), _sample(6, 1000, 750), _sample(7, 1000, 900),
               _sample(8, 1000, 1000), _sample(9, 1000, 1000)]
    (t0, _), (t1, last) = scale.steady_window(samples, skip_s=2.0)
    assert (t0, t1) == (3, 5)  # From 2 s after the first busy sample to the last before a learner finished.
    assert [x["updates"] for x in last] == [800, 600]
    with pytest.raises(RuntimeError, match="too short"):
        scale.steady_window(samples[:2] + samples[-1:])


@pytest.mark.ray
@pytest.mark.slow
def test_bench_scale_runs_both_learner_counts_and_prints_medians(ray_local, capsys):
    # 4,000 updates per run: the window after the 2 s start-up skip holds several stats samples even on
    # a faster machine (with too few the bench refuses to measure).
    argv = ["--env", "Pendulum-v1", "--steps", "600", "--warmup", "100", "--utd", "8", "--batch", "32",
            "--hidden", "32", "32", "--repeats", "2", "--memory-k", "2", "--memory-transitions", "4000"]
    assert scale.main(argv) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"^\s+([12])\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)%\s+([0-9.]+)%\s+([0-9.]+)s\s+(-?[0-9.]+)%$",
                      out, re.M)
    assert [r[0] for r in rows] == ["1", "2", "1", "2"], out  # Interleaved repetitions.
    for learners, total, per, frac, polls, window, off_cpu in rows:
        assert float(total) > 0 and abs(float(per) * int(learners) - float(total)) < 0.2 * int(learners)
        assert 0 < float(frac) <= 100 and 0 <= float(polls) < 100 and float(frac) + float(polls) <= 100.5
        assert float(window) > 0
        assert -1 <= float(off_cpu) < 100  # Descheduled time (inside an update or not).
    m = re.search(r"scaling 2 vs 1: ([0-9.]+)x .* update-math fraction ([0-9.]+)%", out)
    assert m and float(m.group(1)) > 0 and 0 < float(m.group(2)) <= 100, out
    assert re.search(r"memory: 2 learners replicating 4000 Hopper transitions", out), out
