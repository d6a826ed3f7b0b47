"""The night scale (offline only: a SAC data run per DMC task, shuffled tandem at UTD 1, 3, 9), tandem
resume by UTD, and the critics' scale figures (is a critic scale-starved?)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import rundir
from avtd_dist.analysis import repro, tables, tandem
from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig
from avtd_dist.learner import Learner
from avtd_dist.replay import ReplayBuffer


def test_night_scale_is_offline_on_two_dmc_tasks(tmp_path: Path) -> None:
    scale = repro.SCALES["night"]
    assert len(scale.envs) >= 2 and all(e.startswith("dm_control/") for e in scale.envs)
    dirs = repro.plan(scale, tmp_path)
    # No online grid: one data run per task, a plain SAC agent holding out 1 episode after every 10.
    assert dirs == [tmp_path / "data" / e.replace("/", "_") / "sac" / "seed0" for e in scale.envs]
    for d, env in zip(dirs, scale.envs, strict=True):
        c = rundir.open_existing(d)
        assert (c.env, c.agents, c.avtd.selection, c.avtd.heldout_every) == (env, ("none",), "fixed:none", 10)
        assert (c.utd, c.steps, c.warmup, c.sac.hidden_dims, c.checkpoint_every) == (1, 25_000, 2_500, (256, 256),
                                                                                     5_000)
    # Shuffled streaming at UTD 1, 3, 9 (tandem_configs needs the data: the micro test below runs it).
    assert scale.tandem_utds == (1, 3, 9) and scale.tandem_modes == ("shuffled",)
    assert scale.table2_modes == ("shuffled",) and len(scale.tandem_seeds) >= 2


@pytest.mark.slow
def test_a_resumed_tandem_experiment_keeps_the_utds_that_finished(tiny_dataset: Path, tmp_path: Path) -> None:
    config = tandem.TandemConfig(dataset=str(tiny_dataset), mode="shuffled", utds=(1, 2), warmup=300,
                                 eval_every=200, eval_episodes=1, mc_trajectories=1,
                                 sac=SACConfig(hidden_dims=(8,), batch_size=8, backup="deterministic"))
    out = tmp_path / "t"
    full = tandem.run(config, out)
    assert all(tandem.utd_done(out, u).exists() for u in (1, 2))
    # Mark UTD 1's records (kept as they are on resume) and leave UTD 2 half-done (no marker).
    marked = [dict(r, eval_return=-1e6) if r["utd"] == 1 else r for r in full]
    (out / tandem.LOG).write_text("".join(json.dumps(r) + "\n" for r in marked if r["utd"] == 1 or r["step"] < 300))
    tandem.utd_done(out, 2).unlink()
    resumed = tandem.run(config, out, resume=True)
    assert [r for r in resumed if r["utd"] == 1] == [r for r in marked if r["utd"] == 1]  # Not rerun.
    again = [r for r in resumed if r["utd"] == 2]
    assert [r["step"] for r in again] == [r["step"] for r in full if r["utd"] == 2]  # Rerun whole, once.
    assert again == [r for r in full if r["utd"] == 2]  # … reproducing the first run.
    # Another config (or no resume) starts over.
    other = dataclasses.replace(config, utds=(1,))
    assert [r["eval_return"] for r in tandem.run(other, out, resume=True)] == \
        [r["eval_return"] for r in full if r["utd"] == 1]


def _buffer(rewards: np.ndarray, obs_dim: int = 3, act_dim: int = 1) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    n = len(rewards)
    buf = ReplayBuffer(obs_dim, act_dim, n)
    buf.add_many({"obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
                  "action": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
                  "reward": rewards.astype(np.float32), "next_obs": rng.normal(size=(n, obs_dim)).astype(np.float32),
                  "terminated": np.zeros(n, np.float32), "truncated": np.zeros(n, np.float32),
                  "episode": np.zeros(n, np.int64)})
    return buf


def test_scale_stats_by_hand() -> None:
    config = ExperimentConfig(env="Pendulum-v1", agents=("none", "ln"), progress=False,
                              sac=SACConfig(hidden_dims=(8, 8), gamma=0.5),
                              avtd=AVTDConfig(valid_backup="deterministic"))
    learner = Learner(config, [0, 1], 3, 1)
    rewards = np.array([1.0, -2.0, 0.5, 3.0, 0.0])
    buf = _buffer(rewards)
    empty = learner.scale_stats(ReplayBuffer(3, 1, 4))
    assert all(np.isnan(v).all() for v in empty.values())
    with torch.no_grad():  # Agent 0's critics and targets output 0: Q ≡ 0, so y = r.
        for net in (learner.group.critic, learner.group.target_critic):
            net.out.weight[:2].zero_()
            net.out.bias[:2].zero_()
    stats = learner.scale_stats(buf)
    assert stats["zero_td"] == pytest.approx([np.mean(rewards**2)] * 2)
    assert stats["target_var"][0] == pytest.approx(np.var(rewards), rel=1e-6)
    assert stats["target_abs"][0] == pytest.approx(np.mean(np.abs(rewards)), rel=1e-6)
    assert stats["q_abs"][0] == 0.0
    # Q ≡ 0: the TD error is E[y²] = Var[y] + E[y]², here E[r²].
    assert float(learner.td_error(buf, None)[0]) == pytest.approx(np.mean(rewards**2), rel=1e-6)
    # Agent 1 (untouched): its own targets y = r + γ·Q̄(s′, tanh μ(s′)), computed here by hand.
    batch = buf.batch(np.arange(len(rewards)), learner.group.device)
    q, y = learner.group.td_parts(batch, backup="deterministic")
    assert stats["target_var"][1] == pytest.approx(float(y[1].double().var(unbiased=False)), rel=1e-5)
    assert stats["q_abs"][1] == pytest.approx(float(q[1].mean(0).abs().mean()), rel=1e-5)


def test_the_critic_scale_table() -> None:
    rows = [{"env": "E", "mode": "shuffled", "utd": u, "agent": "fn", "seed": s, "step": step,
             "valid_td": 2.0 * u + s, "target_var": 4.0, "zero_td": 9.0, "q_abs": 1.0, "target_abs": 3.0}
            for u in (1, 3) for s in (0, 1) for step in (100, 200)]
    rows[0]["step"] = 300  # Seed 0 of UTD 1 ends later: its last record is the one kept.
    rows.append({"env": "E", "mode": "shuffled", "utd": 9, "agent": "fn", "seed": 0, "step": 100, "valid_td": 1.0})
    out = tables.critic_scale(rows)  # A log without the scale figures (made earlier) is left out.
    assert [(r["utd"], r["n"]) for r in out] == [(1, 2), (3, 2)]
    assert out[0]["step"] == 300 and out[0]["valid_td"] == pytest.approx(2.5)  # (2 + 3) / 2
    assert out[1]["valid_over_var"] == pytest.approx((6.0 / 4 + 7.0 / 4) / 2)
    assert out[0]["zero_td"] == 9.0 and out[0]["target_abs"] == 3.0


MICRO_NIGHT = repro.Scale(name="micro-night", envs=("Pendulum-v1",), seeds=(), steps=500, warmup=200, utd=1,
                          hidden_dims=(8,), eval_every=250, eval_episodes=1, mc_trajectories=1, validate_every=50,
                          heldout_every=1, tandem_utds=(1, 3), tandem_seeds=(0,), tandem_modes=("shuffled",),
                          table2_modes=("shuffled",), tandem_source="sac", tandem_eval_every=100, normalize="minmax")


@pytest.mark.slow
def test_night_shape_end_to_end_micro(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The night scale's shape on Pendulum in seconds: data run, tandem, Table 2 and the scale table."""
    dirs = repro.plan(MICRO_NIGHT, tmp_path)
    assert [d.parts[-4:] for d in dirs] == [("data", "Pendulum-v1", "sac", "seed0")]
    assert repro.run_grid(dirs, workers=1) == dirs and repro.finished(dirs[0])
    jobs = repro.tandem_configs(MICRO_NIGHT, tmp_path)
    assert [c.utds for c, _ in jobs] == [(1, 3)]
    repro.run_tandem(jobs, workers=1)
    texts = tables.build([], [d for _, d in jobs], tmp_path / "report", "minmax", plots=False,
                         table2_modes=MICRO_NIGHT.table2_modes)
    assert set(texts) == {"table2", "critic_scale"}
    scale = list(csv.DictReader((tmp_path / "report" / "critic_scale.csv").open()))
    assert [int(r["utd"]) for r in scale] == [1, 3]
    assert all(float(r["zero_td"]) > 0 and float(r["target_var"]) > 0 and float(r["q_abs"]) > 0 for r in scale)
