"""Tables from run directories (CLI), the reproduction grid, and the end-to-end suite (slow)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest

from avtd_dist import cli, rundir
from avtd_dist.analysis import report, repro
from avtd_dist.config import AVTDConfig, ExperimentConfig
from avtd_dist.specs import PAPER_AGENTS


def _fake_run(root: Path, selection: str, seed: int, returns: list[float]) -> Path:
    """A run directory whose metrics.jsonl holds hand-made evaluations (every 100 steps)."""
    agents = ("ln", "wd0.01")
    d = root / selection.replace(":", "_") / f"s{seed}"
    rundir.create(ExperimentConfig(env="Pendulum-v1", agents=agents, seed=seed, run_dir=str(d),
                                   avtd=AVTDConfig(selection=selection)))
    log = rundir.MetricsLog(d)
    for i, r in enumerate(returns):
        log.write({"env_steps": 100 * (i + 1), "greedy_agent": "ln", "eval_return": r, "agents": {}})
    return d


def test_tables_cli_from_run_directories(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for seed in (0, 1):
        _fake_run(tmp_path / "runs", "valid_td", seed, [-10, -5])
        _fake_run(tmp_path / "runs", "fixed:ln", seed, [-20, -5 if seed == 0 else -1])
    records = report.load_runs([tmp_path / "runs"])
    assert {r["method"] for r in records} == {"AVTD", "ln"} and len(records) == 8
    out = tmp_path / "tables"
    assert cli.main(["analyze", "tables", "--runs", str(tmp_path / "runs"), "--out", str(out),
                     "--normalize", "minmax"]) == 0
    rows = list(csv.DictReader((out / "table1_method_rank.csv").open()))
    # Seed 0: AVTD ranks 1 then 1.5 (tie); seed 1: 1 then 2 → mean 1.375; ln: 1.625.
    assert [(r["method"], float(r["avg_rank"])) for r in rows] == [("AVTD", 1.375), ("ln", 1.625)]
    md = (out / "table1_method_rank.md").read_text()
    assert "| AVTD | 1.375 ± 0.125 | 2 |" in md
    assert (out / "aggregate_score.csv").exists() and (out / "learning_curves.png").stat().st_size > 0
    # The paper's max-normalization refuses all-negative returns with a clear message.
    assert cli.main(["analyze", "tables", "--runs", str(tmp_path / "runs"), "--out", str(out)]) == 2
    assert "normalize minmax" in capsys.readouterr().err


def test_repro_grid_has_every_method(tmp_path: Path) -> None:
    scale = dataclasses.replace(repro.SCALES["smoke"], envs=("Pendulum-v1",), seeds=(0, 1))
    dirs = repro.plan(scale, tmp_path)
    assert len(dirs) == 2 * (len(PAPER_AGENTS) + 4)
    configs = [rundir.open_existing(d) for d in dirs]
    labels = sorted({report.method_label(c) for c in configs})
    assert labels == sorted([*PAPER_AGENTS, "AVTD", "AVTD (train TD)", "Q-gap", "uniform ensemble"])
    single = [c for c in configs if c.avtd.selection.startswith("fixed:")]
    assert all(len(c.agents) == 1 and c.epsilon == 0.0 for c in single)
    uniform = [c for c in configs if c.avtd.selection == "random"]
    assert all(c.epsilon == 1.0 and c.agents == PAPER_AGENTS for c in uniform)
    assert all(c.steps == 800 and c.utd == 1 and c.sac.hidden_dims == (32, 32) for c in configs)
    assert repro.plan(scale, tmp_path) == dirs  # Idempotent: an interrupted grid resumes.
    assert json.loads((tmp_path / "grid.json").read_text())["scale"]["name"] == "smoke"


def test_paper_scale_uses_the_paper_presets(tmp_path: Path) -> None:
    scale = repro.SCALES["paper"]
    assert len(scale.envs) == 13 and len(scale.seeds) == 8
    gym = repro.base_config(scale, "Hopper-v5", 0)
    dmc = repro.base_config(scale, "dm_control/fish-swim-v0", 0)
    assert (gym.utd, gym.actor_update_period, gym.steps, gym.warmup) == (20, 20, 300_000, 5_000)
    assert (dmc.utd, dmc.actor_update_period, dmc.steps, dmc.warmup) == (9, 1, 1_000_000, 10_000)
    assert gym.avtd.heldout_every == 10 and gym.sac.hidden_dims == (256, 256)


def test_repro_unknown_scale_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["analyze", "repro", "--scale", "huge", "--out", str(tmp_path)]) == 2
    assert "unknown scale 'huge'" in capsys.readouterr().err


MICRO = repro.Scale(name="micro", envs=("Pendulum-v1",), seeds=(0,), steps=450, warmup=200, utd=1,
                    hidden_dims=(8,), eval_every=225, eval_episodes=1, mc_trajectories=1, validate_every=50,
                    heldout_every=1, tandem_utds=(1, 2), tandem_seeds=(0,), tandem_modes=("shuffled",),
                    normalize="minmax")


@pytest.mark.slow
def test_repro_end_to_end_micro(tmp_path: Path) -> None:
    from avtd_dist.analysis import tables

    dirs = repro.plan(MICRO, tmp_path)
    assert len(repro.run_grid(dirs, workers=2)) == len(dirs)
    assert all(repro.finished(d) for d in dirs) and repro.run_grid(dirs) == []
    jobs = repro.tandem_configs(MICRO, tmp_path)
    repro.run_tandem(jobs, workers=1)
    texts = tables.build([tmp_path / "runs"], [d for _, d in jobs], tmp_path / "report", "minmax", plots=False)
    assert set(texts) == {"table1", "table1_paper", "aggregate", "returns", "table2", "critic_scale"}
    t2 = list(csv.DictReader((tmp_path / "report" / "table2_selection_rank.csv").open()))
    assert 1.0 <= float(t2[-1]["valid_td"]) <= 2.0  # Ranks among two UTDs.


@pytest.mark.slow
@pytest.mark.ray
def test_tandem_on_ray_matches_serial(tiny_dataset: Path, tmp_path: Path) -> None:
    from avtd_dist.analysis import tandem
    from avtd_dist.config import SACConfig

    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode="shuffled", utds=(1, 2), warmup=300,
                                 eval_every=200, eval_episodes=1, mc_trajectories=1,
                                 sac=SACConfig(hidden_dims=(8,), batch_size=8, backup="deterministic"))
    on_ray = tandem.run(config, tmp_path / "ray", backend="ray", num_cpus=2)
    serial = tandem.run(config, tmp_path / "serial")
    assert [r["utd"] for r in on_ray] == [1, 1, 2, 2]
    for a, b in zip(on_ray, serial, strict=True):
        assert a["train_td"] == pytest.approx(b["train_td"], rel=1e-5) and a["eval_return"] == b["eval_return"]


@pytest.mark.slow
@pytest.mark.ray
def test_repro_runs_on_ray(tmp_path: Path) -> None:
    dirs = [d for d in repro.plan(MICRO, tmp_path) if d.parent.name in ("single-ln", "select-random")]
    assert len(repro.run_grid(dirs, backend="ray", workers=2)) == 2
    assert all(repro.finished(d) for d in dirs)
    assert len(rundir.MetricsLog(dirs[0]).read()) == 2  # Evaluations at 225 and 450 steps.


def test_tables_missing_or_empty_inputs_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "tables"
    (tmp_path / "empty").mkdir()
    for flag, path, message in (("--runs", tmp_path / "nope", "no such file or directory"),
                                ("--tandem", tmp_path / "nope", "no such file or directory"),
                                ("--runs", tmp_path / "empty", "holds no run directory"),
                                ("--tandem", tmp_path / "empty", "holds no tandem.jsonl")):
        assert cli.main(["analyze", "tables", flag, str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"avtd-dist: error: {flag[2:]}: {path}: {message}"]
    assert not out.exists()


def test_max_normalization_refuses_before_writing_anything(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for seed in (0, 1):
        _fake_run(tmp_path / "runs", "valid_td", seed, [-10, -5])
        _fake_run(tmp_path / "runs", "fixed:ln", seed, [-20, -5])
    out = tmp_path / "tables"
    assert cli.main(["analyze", "tables", "--runs", str(tmp_path / "runs"), "--out", str(out), "--no-plots"]) == 2
    assert "normalize minmax" in capsys.readouterr().err
    assert not out.exists()


def test_table2_ranks_only_the_chosen_modes(tmp_path: Path) -> None:
    from avtd_dist.analysis import tables

    for mode in ("shuffled", "streaming"):
        d = tmp_path / mode
        d.mkdir()
        rows = [{"env": "E", "seed": 0, "agent": "fn", "mode": mode, "step": 100, "utd": u, "updates": 1,
                 "eval_return": float(u if mode == "shuffled" else -u), "valid_td": float(u), "train_td": 1.0,
                 "q_gap": 1.0, "mc_bias": 1.0} for u in (1, 3)]
        (d / "tandem.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    both = tables.build([], [tmp_path], tmp_path / "both", plots=False)
    assert "| all tasks | 1.500 ± 0.500" in both["table2"]  # Valid TD picks UTD 1: rank 2, then rank 1.
    shuffled = tables.build([], [tmp_path], tmp_path / "shuffled_only", plots=False, table2_modes=("shuffled",))
    t2 = list(csv.DictReader((tmp_path / "shuffled_only" / "table2_selection_rank.csv").open()))
    assert float(t2[-1]["valid_td"]) == 2.0 and t2[-1]["n"] == "1" and "table2" in shuffled


def test_paper_scale_table2_is_shuffled_on_seven_dmc_tasks(tmp_path: Path) -> None:
    scale = repro.SCALES["paper"]
    assert scale.table2_modes == ("shuffled",) and len(scale.tandem_envs or ()) == 7
    assert set(repro.tandem_envs(scale)) <= set(repro.DMC_TASKS) and "dm_control/fish-swim-v0" in scale.tandem_envs
    # Only the tandem tasks get a data run (the resetting SAC agent whose data Table 2 replays).
    small = dataclasses.replace(scale, envs=("Hopper-v5", "dm_control/fish-swim-v0"), seeds=(0,))
    dirs = repro.plan(small, tmp_path)
    assert [d for d in dirs if "data" in d.parts] == [tmp_path / "data" / "dm_control_fish-swim-v0" / "reset" / "seed0"]
    assert len(dirs) == 2 * (len(PAPER_AGENTS) + 4) + 1
