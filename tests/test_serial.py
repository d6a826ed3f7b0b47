"""The serial runner (Algorithm 1): same seed → same metrics; a stopped run resumes to its exact budget."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import checkpoint, rundir
from avtd_dist.config import AVTDConfig, ConfigError, ExperimentConfig, SACConfig
from avtd_dist.runners.serial import SerialRunner


def small_config(run_dir: Path, **kw: object) -> ExperimentConfig:
    base = dict(env="Pendulum-v1", agents=("ln", "droq0.01"), utd=1, steps=600, warmup=200, eval_every=200,
                eval_episodes=1, mc_trajectories=1, checkpoint_every=200, progress=False, torch_threads=1, seed=3,
                sac=SACConfig(hidden_dims=(32, 32), batch_size=32),
                avtd=AVTDConfig(validate_every=100, heldout_every=1, train_td_samples=256),
                run_dir=str(run_dir))
    base.update(kw)
    return ExperimentConfig(**base)  # type: ignore[arg-type]


def run(cfg: ExperimentConfig) -> tuple[SerialRunner, list[dict]]:
    torch.set_num_threads(1)
    path = rundir.create(cfg)
    runner = SerialRunner(dataclasses.replace(cfg, run_dir=str(path)), path)
    runner.run()
    return runner, rundir.MetricsLog(path).read()


def without_time(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]


def test_same_seed_gives_identical_metrics(tmp_path: Path) -> None:
    a, ra = run(small_config(tmp_path / "a"))
    _, rb = run(small_config(tmp_path / "b"))
    assert [r["env_steps"] for r in ra] == [200, 400, 600]
    assert json.dumps(without_time(ra)) == json.dumps(without_time(rb))
    _, rc = run(small_config(tmp_path / "c", seed=4))
    assert json.dumps(without_time(rc)) != json.dumps(without_time(ra))
    # Algorithm 1's bookkeeping: every agent did UTD updates per training transition past the warm-up,
    # and episodes alternate train / held-out (heldout_every 1), all counting toward the budget.
    last = ra[-1]
    assert last["train_transitions"] + last["heldout_transitions"] == 600
    assert (last["train_episodes"], last["heldout_episodes"]) == (2, 1)
    for agent in last["agents"].values():
        assert agent["updates"] == last["train_transitions"] - 200 == 200
        assert agent["valid_td"] is not None and np.isfinite(agent["valid_td"])
    assert sum(agent["selected_frac"] for agent in last["agents"].values()) == pytest.approx(1.0)
    assert last["greedy_agent"] in ("ln", "droq0.01")
    # The held-out buffer holds exactly episode 1 (the second), and D holds episodes 0 and 2.
    assert set(a.heldout.episode[: len(a.heldout)].tolist()) == {1}
    assert set(a.train.episode[: len(a.train)].tolist()) == {0, 2}


def test_stopped_run_resumes_to_the_exact_budget_and_replays_exactly(tmp_path: Path) -> None:
    _, full = run(small_config(tmp_path / "full"))
    cfg = small_config(tmp_path / "stopped")
    path = rundir.create(cfg)
    cfg = dataclasses.replace(cfg, run_dir=str(path))
    torch.set_num_threads(1)
    first = SerialRunner(cfg, path)

    def stop_after_400(record: dict) -> None:
        if record["env_steps"] == 400:  # As Ctrl-C would: the runner checkpoints and says where it stopped.
            os.kill(os.getpid(), signal.SIGINT)

    first.log.sinks.append(stop_after_400)
    with pytest.raises(rundir.Interrupted) as stop:
        first.run()
    assert first.env_steps < 600 and stop.value.env_steps == first.env_steps and stop.value.exit_code == 130
    stopped_at = first.env_steps
    assert checkpoint.load(path / "checkpoints" / "state.pt")["env_steps"] == stopped_at

    second = SerialRunner(cfg, path)
    assert second.load_checkpoint()
    assert second.env_steps == stopped_at
    second.run()
    assert second.env_steps == 600
    records = rundir.MetricsLog(path).read()
    assert [r["env_steps"] for r in records] == [200, 400, 600]
    walls = [r["wall_time_s"] for r in records]
    assert walls == sorted(walls), walls  # Wall time goes on across the resume.
    # Stopped at an episode boundary, the resumed run is the uninterrupted one.
    assert json.dumps(without_time(records)) == json.dumps(without_time(full))
    # Resuming a finished run does nothing more.
    third = SerialRunner(cfg, path)
    third.load_checkpoint()
    third.run()
    assert third.env_steps == 600 and len(rundir.MetricsLog(path).read()) == 3


def test_checkpoint_restores_buffers_and_learners_and_resets_run_on_schedule(tmp_path: Path) -> None:
    runner, records = run(small_config(tmp_path / "r", steps=300, eval_every=300, agents=("ln+reset100", "ln")))
    # Resets at env steps 100, 200, 300 for the reset agent only; the buffer kept everything.
    assert [a["resets"] for a in records[-1]["agents"].values()] == [3, 0]
    assert runner.train.inserted + runner.heldout.inserted == 300
    other = SerialRunner(runner.config, runner.run_dir)
    assert other.load_checkpoint()
    for a, b in ((runner.train, other.train), (runner.heldout, other.heldout)):
        assert a.inserted == b.inserted
        for k, v in a.state_dict().items():
            assert np.array_equal(np.asarray(v), np.asarray(b.state_dict()[k])), k
    for la, lb in zip(runner.learners, other.learners, strict=True):
        for (n, x), y in zip(la.group.critic.state_dict().items(), lb.group.critic.state_dict().values(), strict=True):
            assert torch.equal(x, y), n
        assert la.updates == lb.updates


def test_run_dir_refuses_to_hold_two_runs(tmp_path: Path) -> None:
    cfg = small_config(tmp_path / "x")
    rundir.create(cfg)
    with pytest.raises(rundir.ConfigError) as e:
        rundir.create(cfg)
    assert e.value.field == "run_dir"
    assert rundir.open_existing(tmp_path / "x").agents == cfg.agents
    with pytest.raises(rundir.ConfigError):
        rundir.open_existing(tmp_path / "nothing")


def test_with_no_agent_selected_the_reported_return_is_that_of_a_uniform_choice(tmp_path: Path) -> None:
    # The uniform ensemble (paper: "a randomly selected agent is used to act ... for any given rollout")
    # never selects one: every agent is evaluated and the reported return is their mean, the expected
    # return of a uniformly chosen agent. With valid_td, the same holds until the first scores.
    _, records = run(small_config(tmp_path / "random", steps=400, avtd=AVTDConfig(selection="random")))
    for r in records:
        returns = [a["eval_return"] for a in r["agents"].values()]
        assert r["greedy_agent"] is None and None not in returns
        assert r["eval_return"] == pytest.approx(float(np.mean(returns)), rel=1e-9)
    assert len({a["eval_return"] for a in records[-1]["agents"].values()}) == 2  # Two different agents.
    _, records = run(small_config(tmp_path / "avtd", steps=400))
    selected = [r for r in records if r["greedy_agent"] is not None]
    assert selected, records  # Scores exist by the end (held-out episodes every other episode).
    for r in selected:  # Selected: that agent's return alone, the others not evaluated (eval_all_agents off).
        assert r["eval_return"] == r["agents"][r["greedy_agent"]]["eval_return"]
        assert sum(a["eval_return"] is not None for a in r["agents"].values()) == 1


def test_matmul_precision_is_validated_and_set_for_the_run(tmp_path: Path, bf16_matmuls: bool) -> None:
    with pytest.raises(ConfigError, match="matmul_precision: must be one of highest, high, medium; got 'low'"):
        ExperimentConfig.from_dict({"matmul_precision": "low"})
    _, low = run(small_config(tmp_path / "low", matmul_precision="medium"))
    assert torch.get_float32_matmul_precision() == "medium"
    _, exact = run(small_config(tmp_path / "exact"))
    assert torch.get_float32_matmul_precision() == "highest"
    assert {a["updates"] for r in (low[-1], exact[-1]) for a in r["agents"].values()} == {200}
    td = [[r["agents"][a]["valid_td"] for a in ("ln", "droq0.01")] for r in (low[-1], exact[-1])]
    # 200 updates with bfloat16 products: close to the float32 run, not equal. Without them, `medium`
    # may still send a product to another float32 kernel (oneDNN's), whose sums round differently.
    assert np.allclose(td[0], td[1], rtol=0.05), td
    if bf16_matmuls:
        assert td[0] != td[1], td


def test_a_run_stopped_mid_episode_resumes_that_episode_exactly(tmp_path: Path) -> None:
    full_runner, full = run(small_config(tmp_path / "full", eval_every=100))
    cfg = small_config(tmp_path / "stopped", eval_every=100)
    path = rundir.create(cfg)
    cfg = dataclasses.replace(cfg, run_dir=str(path))
    torch.set_num_threads(1)
    first = SerialRunner(cfg, path)

    def stop_at_300(record: dict) -> None:
        if record["env_steps"] == 300:  # Pendulum's episodes are 200 steps: 300 is inside episode 1.
            os.kill(os.getpid(), signal.SIGINT)

    first.log.sinks.append(stop_at_300)
    with pytest.raises(rundir.Interrupted):
        first.run()
    assert first.env_steps == 300 and not first.collector.at_boundary
    second = SerialRunner(cfg, path)
    assert second.load_checkpoint()
    assert second.collector.open_episode() == first.collector.open_episode()  # The same episode, at its step.
    second.run()
    records = rundir.MetricsLog(path).read()
    assert json.dumps(without_time(records)) == json.dumps(without_time(full))
    for name in ("train", "heldout"):  # Row by row: the data of the uninterrupted run.
        a, b = getattr(full_runner, name), getattr(second, name)
        assert len(a) == len(b)
        for field in ("obs", "action", "reward", "next_obs", "episode"):
            np.testing.assert_array_equal(getattr(a, field)[: len(a)], getattr(b, field)[: len(b)])
