"""`avtd-dist analyze prune`: the pruning rule replayed over recorded runs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from avtd_dist import rundir
from avtd_dist.analysis import prune

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_pruning import pruned_config, run  # noqa: E402


def full_config(run_dir: Path, **kw: object):  # noqa: ANN201
    cfg = pruned_config(run_dir, eval_every=100, **kw)
    return dataclasses.replace(cfg, avtd=dataclasses.replace(cfg.avtd, prune="none"))


@pytest.mark.slow
def test_replaying_a_recorded_run_retires_and_counts_the_updates_it_saves(tmp_path: Path) -> None:
    _, records, _ = run(full_config(tmp_path / "runs" / "a"))
    assert all(len(a["valid_td_blocks"]) == 20 for a in records[-1]["agents"].values())
    out = tmp_path / "prune.json"
    done = subprocess.run([sys.executable, "-m", "avtd_dist.cli", "analyze", "prune", str(tmp_path / "runs"),
                           "--prune-at", "0.1,0.7", "--min-agents", "1", "--confidence", "0.9", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert json.loads(done.stdout.splitlines()[0]) == result["summary"] and result["summary"]["runs"] == 1
    r = result["runs"][0]
    assert r["decisions"][0] == {"point": 100, "record": 100, "reason": "no updates yet"}
    assert r["retired"], r["decisions"]  # The broken agents are ruled out by step 700 (as online: test_pruning).
    by_step = {rec["env_steps"]: rec for rec in records}
    saved = sum(records[-1]["agents"][n]["updates"] - by_step[700]["agents"][n]["updates"] for n in r["retired"])
    total = sum(a["updates"] for a in records[-1]["agents"].values())
    assert (r["updates_saved"], r["updates_total"]) == (saved, total) and r["saved_fraction"] == saved / total
    assert r["retired_final_greedy"] == (records[-1]["greedy_agent"] in r["retired"])


@pytest.mark.slow
def test_the_replay_decides_as_the_online_rule_where_their_points_meet(tmp_path: Path) -> None:
    """At a prune point that is an evaluation step, the record holds the blocks, the greedy agent and the
    seed the online rule used: the offline replay of a full run retires what a pruned run retired."""
    run(full_config(tmp_path / "full"))
    runner, _, _ = run(dataclasses.replace(full_config(tmp_path / "pruned"), avtd=pruned_config(tmp_path).avtd))
    online = rundir.read_pruning_log(runner.run_dir)
    offline = prune.replay_run(tmp_path / "full", (0.1, 0.7), 0.9, 1)
    assert online[1]["retired"] and offline["decisions"][1]["retired"] == online[1]["retired"]
    assert offline["decisions"][1]["best"] == online[1]["best"]


def test_runs_it_cannot_replay_are_named(tmp_path: Path) -> None:
    runner, _, _ = run(pruned_config(tmp_path / "pruned", steps=300, eval_every=100))
    r = prune.analyze(tmp_path, (0.5,), 0.95, 2)
    assert r["summary"] == {"runs": 0, "skipped": 1, "prune_at": [0.5], "confidence": 0.95, "min_agents": 2}
    assert "pruned online" in r["runs"][0]["skipped"]
