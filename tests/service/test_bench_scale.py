"""`avtd-dist bench scale` end to end at a tiny size: both learner counts run, the numbers are sane.

The figures it prints on the default (Hopper, UTD 20, 256 units) are in the README; this checks the
harness itself: the window, the per-learner fraction on the learner's own clock, the medians.
"""

from __future__ import annotations

import re

import pytest

from avtd_dist.bench import scale

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_bench_scale_runs_both_learner_counts_and_prints_medians(ray_local, capsys):
    # 4,000 updates per run: the window after the 2 s start-up skip holds several stats samples even on
    # a faster machine (with too few the bench refuses to measure).
    argv = ["--env", "Pendulum-v1", "--steps", "600", "--warmup", "100", "--utd", "8", "--batch", "32",
            "--hidden", "32", "32", "--repeats", "2", "--memory-k", "2", "--memory-transitions", "4000"]
    assert scale.main(argv) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"^\s+([12])\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)%\s+([0-9.]+)s\s+(-?[0-9.]+)%$", out, re.M)
    assert [r[0] for r in rows] == ["1", "2", "1", "2"], out  # Interleaved repetitions.
    for learners, total, per, frac, window, off_cpu in rows:
        assert float(total) > 0 and abs(float(per) * int(learners) - float(total)) < 0.2 * int(learners)
        assert 0 < float(frac) <= 100 and float(window) > 0
        assert -1 <= float(off_cpu) < 100  # Descheduled time (inside an update or not).
    m = re.search(r"scaling 2 vs 1: ([0-9.]+)x .* update-math fraction ([0-9.]+)%", out)
    assert m and float(m.group(1)) > 0 and 0 < float(m.group(2)) <= 100, out
    assert re.search(r"memory: 2 learners replicating 4000 Hopper transitions", out), out
