"""SAC learns on a real environment: Pendulum-v1 swings up within a small budget (slow)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import rundir
from avtd_dist.config import AVTDConfig, ExperimentConfig
from avtd_dist.runners.serial import SerialRunner

STEPS = 5_000
THRESHOLD = -250.0  # A random policy scores about −1200; a swung-up, balanced pendulum about −150.


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_single_sac_agent_learns_pendulum(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = ExperimentConfig(env="Pendulum-v1", agents=("ln",), utd=1, steps=STEPS, warmup=500, seed=0,
                           eval_every=1_000, eval_episodes=10, mc_trajectories=2, checkpoint_every=0,
                           progress=False, torch_threads=1, avtd=AVTDConfig(validate_every=1_000),
                           run_dir=str(tmp_path / "run"))
    path = rundir.create(cfg)
    runner = SerialRunner(dataclasses.replace(cfg, run_dir=str(path)), path)
    final = runner.run()
    records = rundir.MetricsLog(path).read()
    returns = [r["eval_return"] for r in records]
    assert [r["env_steps"] for r in records] == [1000, 2000, 3000, 4000, 5000]
    assert returns[0] < -700, returns  # Right after the warm-up it has not learned yet...
    # ...and by the end it swings up and balances. Single evaluations of a still-learning policy dip now
    # and then (seed 4 on this machine: −208, −433, −133 at 3k, 4k, 5k), so the test asks that one of
    # the last two reaches the threshold; seeds 0–6 all do (4k or 5k), seed 0 at both.
    assert max(returns[-2:]) >= THRESHOLD, returns
    agent = final["agents"]["ln"]
    assert agent["updates"] == final["train_transitions"] - 500
    # The critic of a policy that works is not wildly off its own returns (Section 3.2's MC bias).
    assert agent["mc_bias"] is not None and np.isfinite(agent["mc_bias"]) and abs(agent["mc_bias"]) < 50
