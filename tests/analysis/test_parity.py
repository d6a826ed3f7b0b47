"""The SAC parity study: its runs' configs, its table, and (slow) a real run through the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from avtd_dist import cli, rundir
from avtd_dist.analysis import parity
from avtd_dist.analysis.repro import NO_HELDOUT
from avtd_dist.config import ConfigError

FISH = "dm_control/fish-swim-v0"


def test_each_run_is_plain_sac_at_utd_1_holding_nothing_out(tmp_path: Path) -> None:
    c = parity.run_config(FISH, "tanh", 2, 100_000, tmp_path / "r")
    assert (c.agents, c.utd, c.seed, c.steps, c.warmup) == (("none",), 1, 2, 100_000, 10_000)
    assert (c.avtd.selection, c.avtd.heldout_every, c.epsilon) == ("fixed:none", NO_HELDOUT, 0.0)
    assert (c.sac.log_std, c.sac.hidden_dims, c.sac.batch_size) == ("tanh", (256, 256), 256)
    assert (c.eval_every, c.eval_episodes) == (5_000, 10)  # As rl_with_resets evaluates.
    assert c.checkpoint_every > 0  # An interrupted study resumes its runs.
    assert parity.env_id("quadruped-run") == "dm_control/quadruped-run-v0" and parity.env_id(FISH) == FISH
    with pytest.raises(ConfigError, match="forms.*softplus"):
        parity.run_config(FISH, "softplus", 0, 100_000, tmp_path / "x")


def test_the_table_gives_mean_and_standard_error_beside_the_reference(tmp_path: Path) -> None:
    dirs = parity.plan(tmp_path, [FISH], ["clip", "tanh"], [0, 1, 2], 100_000)
    assert parity.plan(tmp_path, [FISH], ["clip", "tanh"], [0, 1, 2], 100_000) == dirs  # Resumable.
    finals = {"clip": [70.0, 80.0, 90.0], "tanh": [50.0, 60.0, None]}  # tanh seed 2 has not finished.
    for form, values in finals.items():
        for seed, value in enumerate(values):
            log = rundir.MetricsLog(parity.run_dir(tmp_path, FISH, form, seed))
            log.write({"env_steps": 50_000, "eval_return": 10.0 * (seed + 1), "agents": {}})
            if value is not None:
                log.write({"env_steps": 100_000, "eval_return": value, "agents": {}})
    rows = parity.table(tmp_path, [FISH], ["clip", "tanh"], [0, 1, 2], 100_000)
    clip, tanh = rows[FISH]["clip"], rows[FISH]["tanh"]
    assert clip["mean"] == pytest.approx(80.0) and clip["se"] == pytest.approx(10.0 / math.sqrt(3))
    assert tanh["seeds"] == 2 and tanh["mean"] == pytest.approx(55.0)
    assert clip["curve"] == {50_000: pytest.approx(20.0), 100_000: pytest.approx(80.0)}
    assert rows[FISH]["reference"] == parity.REFERENCE[FISH]
    md = parity.markdown(rows, ["clip", "tanh"], 100_000)
    assert f"| {FISH} | 80.0 ± 5.8 (n=3) | 55.0 ± 5.0 (n=2) | 81.5 ± 9.1 |" in md
    parity.write(tmp_path, rows, ["clip", "tanh"], 100_000)
    assert json.loads((tmp_path / "parity.json").read_text())[FISH]["clip"]["mean"] == pytest.approx(80.0)


def test_a_folder_holding_other_runs_is_refused(tmp_path: Path) -> None:
    parity.plan(tmp_path, [FISH], ["clip"], [0], 100_000)
    with pytest.raises(ConfigError, match="another config"):
        parity.plan(tmp_path, [FISH], ["clip"], [0], 50_000)


@pytest.mark.slow
def test_parity_cli_runs_a_short_study(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    argv = ["analyze", "parity", "--out", str(tmp_path), "--envs", "cartpole-balance", "--seeds", "0",
            "--steps", "1000", "--workers", "2"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "dm_control/cartpole-balance-v0" in out and "(1 seed)" in out
    rows = json.loads((tmp_path / "parity.json").read_text())["dm_control/cartpole-balance-v0"]
    assert rows["clip"]["seeds"] == 1 and rows["tanh"]["seeds"] == 1 and rows["reference"] is None
    for form in ("clip", "tanh"):
        config = rundir.open_existing(parity.run_dir(tmp_path, "dm_control/cartpole-balance-v0", form, 0))
        assert config.sac.log_std == form
    logs = [rundir.MetricsLog(parity.run_dir(tmp_path, "dm_control/cartpole-balance-v0", f, 0)).path
            for f in ("clip", "tanh")]
    stamps = [p.stat().st_mtime_ns for p in logs]
    assert cli.main(argv) == 0
    assert [p.stat().st_mtime_ns for p in logs] == stamps  # Finished runs are not run again.
    assert cli.main(["analyze", "parity", "--out", str(tmp_path), "--steps", "10"]) == 2
