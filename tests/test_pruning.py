"""Pruning (avtd.prune halving): the rule's cases, the selector's and the fused group's side of a
retirement, and a real serial run that retires agents, resumes after it, and shows it in its records,
its log and its Prometheus endpoint."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import checkpoint, rundir, telemetry
from avtd_dist.config import AVTDConfig, ConfigError, ExperimentConfig, SACConfig, ServiceConfig
from avtd_dist.learner import Learner
from avtd_dist.pruning import Pruner, halving, prune_steps, split_blocks
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.selection import Selector


def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def noisy(mean: float, n: int = 20, sd: float = 0.1, seed: int = 0) -> np.ndarray:
    return mean + sd * np.random.default_rng(seed).standard_normal(n)


# ----------------------------------------------------------------- the rule
def test_clearly_worse_agents_go_at_most_half_at_a_time_worst_first() -> None:
    shared = noisy(0.0, seed=9)  # Block difficulty every agent shares: the comparison is paired.
    blocks = {0: 1.0 + shared, 1: 1.02 + shared + noisy(0, sd=0.01, seed=1), 2: 5.0 + shared, 3: 9.0 + shared,
              4: 7.0 + shared}
    d = halving(1000, blocks, protected=[], min_agents=1, confidence=0.95, rng=rng())
    assert d.best == 0 and d.reason == "retired"
    assert d.retired == [3, 4]  # Three are worse with confidence; halving retires 5 // 2 = 2, the worst.
    by_agent = {c.agent: c for c in d.comparisons}
    assert by_agent[2].worse and by_agent[3].low > 7.5 and by_agent[1].low < 0.05


def test_ties_and_noise_retire_nobody() -> None:
    same = noisy(3.0)
    d = halving(10, {0: same, 1: same.copy(), 2: same.copy()}, [], 1, 0.95, rng())
    assert d.retired == [] and all(not c.worse for c in d.comparisons)
    # Independent noise around the same mean: nobody is worse with 95% confidence.
    d = halving(10, {a: noisy(3.0, sd=1.0, seed=a) for a in range(4)}, [], 1, 0.95, rng())
    assert d.retired == [], d.comparisons


def test_min_agents_and_the_protected_agent_are_kept() -> None:
    blocks = {0: noisy(1.0), 1: noisy(5.0, seed=1), 2: noisy(9.0, seed=2), 3: noisy(6.0, seed=3)}
    d = halving(10, blocks, [], min_agents=3, confidence=0.95, rng=rng())
    assert d.retired == [2]  # Only one may go with three to keep: the worst.
    d = halving(10, blocks, protected=[2], min_agents=1, confidence=0.95, rng=rng())
    assert d.retired == [1, 3]  # The greedy agent stays even though it is the worst.
    d = halving(10, {0: noisy(1.0), 1: noisy(9.0)}, [], min_agents=2, confidence=0.95, rng=rng())
    assert d.retired == [] and "min_agents" in d.reason


def test_too_few_blocks_or_a_non_finite_score_decide_nothing() -> None:
    assert halving(1, {0: np.array([1.0]), 1: np.array([9.0]), 2: np.array([9.0])}, [], 1, 0.95, rng()).retired == []
    d = halving(1, {0: noisy(1.0), 1: np.full(20, np.nan), 2: noisy(9.0)}, [], 1, 0.95, rng())
    assert d.retired == [] and "finite" in d.reason


def test_blocks_and_points() -> None:
    errors = np.arange(10.0).reshape(1, 10)
    np.testing.assert_allclose(split_blocks(errors, 4), [[1.0, 4.0, 6.5, 8.5]])  # Contiguous, sizes 3,3,2,2.
    assert split_blocks(errors, 40).shape == (1, 10)
    assert prune_steps((0.4, 0.1, 0.2, 0.1), 1000) == [100, 200, 400]
    assert prune_steps((0.33, 0.01, 0.66), 1000, every=100) == [100, 300, 700]  # On the scores' steps.
    p = Pruner(1000, (0.1, 0.2), 0.95, 2, 20, seed=0)
    assert p.due(100) and not p.due(150)
    p.decide(100, {0: noisy(1.0), 1: noisy(9.0), 2: noisy(9.5)}, [])
    assert not p.due(100)  # Each point once (a resumed run does not decide it again).
    q = Pruner(1000, (0.1, 0.2), 0.95, 2, 20, seed=0)
    q.load_state_dict(json.loads(json.dumps(p.state_dict())))
    assert q.decisions == p.decisions


@pytest.mark.parametrize("field,value,message", [
    ("prune", "sometimes", "none or halving"), ("prune_at", (0.0, 0.5), "(0, 1)"),
    ("prune_confidence", 0.5, "(0.5, 1)"), ("min_agents", 0, "≥ 1"), ("prune_blocks", 1, "≥ 2")])
def test_bad_pruning_settings_are_refused(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=f"avtd.{field}") as e:
        AVTDConfig(**{field: value})  # type: ignore[arg-type]
    assert message in str(e.value)
    with pytest.raises(ConfigError, match="avtd.min_agents"):
        ExperimentConfig(agents=("ln", "wd0.01"), avtd=AVTDConfig(prune="halving", min_agents=3))
    with pytest.raises(ConfigError, match="selection by scores"):
        ExperimentConfig(agents=("ln", "wd0.01"), avtd=AVTDConfig(prune="halving", selection="random"))


# ----------------------------------------------------------------- the selector and the fused group
def test_a_retired_agent_is_never_chosen() -> None:
    s = Selector(["a", "b", "c"], "valid_td", 0.5, np.random.default_rng(1))
    s.retire(0)
    assert {s.choose() for _ in range(200)} == {1, 2}  # Before any score: uniform over the active ones.
    s.update_scores(np.array([0.1, 2.0, 3.0]))  # A score for the retired agent is ignored.
    assert s.greedy == 1 and {s.choose() for _ in range(200)} == {1, 2}
    fixed = Selector(["a", "b"], "fixed:b", 0.0, np.random.default_rng(1))
    with pytest.raises(ValueError, match="fixed"):
        fixed.retire(1)


def test_a_fused_group_without_its_retired_member_trains_as_the_rest_did() -> None:
    torch.manual_seed(0)
    cfg = ExperimentConfig(env="Pendulum-v1", agents=("ln", "do0.5", "sn"), seed=2, torch_threads=1,
                           sac=SACConfig(hidden_dims=(16, 16), batch_size=8),
                           service=ServiceConfig(agents_per_learner=3))
    from avtd_dist.replay import ReplayBuffer

    buf = ReplayBuffer(3, 1, 200)
    g = np.random.default_rng(0)
    for t in range(200):
        buf.add(g.standard_normal(3), g.uniform(-1, 1, 1), float(g.standard_normal()), g.standard_normal(3), False,
                False, t // 50)
    fused = Learner(cfg, [0, 1, 2], 3, 1)
    fused.update(buf, 7)
    part = fused.subset([0, 2])  # ln and sn: the dropout member (and its noise) leaves the stack.
    assert part.names == ["ln", "sn"] and part.group.k == 2 and part.updates == 7
    alone = fused.subset([1])  # The other members' regularizers' parameters and buffers leave with them.
    assert not any("_ln_" in k or "_sn_" in k for k in alone.group.critic.state_dict()), alone.group.critic.state_dict()
    fused.update(buf, 5)
    part.update(buf, 5)
    full, kept = fused.group.actor.state_dict(), part.group.actor.state_dict()
    for key in kept:
        torch.testing.assert_close(kept[key], full[key][[0, 2]], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(part.td_error(buf, None), fused.td_error(buf, None)[[0, 2]], rtol=1e-4)


# ----------------------------------------------------------------- a real serial run
def pruned_config(run_dir: Path, **kw: object) -> ExperimentConfig:
    base = dict(env="Pendulum-v1", agents=("ln", "wd30", "do0.9"), utd=2, steps=1000, warmup=200, eval_every=250,
                eval_episodes=1, mc_trajectories=1, checkpoint_every=200, progress=False, torch_threads=1, seed=0,
                sac=SACConfig(hidden_dims=(32, 32), batch_size=64),
                avtd=AVTDConfig(validate_every=50, heldout_every=1, train_td_samples=256, prune="halving",
                                prune_at=(0.1, 0.7), min_agents=1, prune_confidence=0.9),
                run_dir=str(run_dir))
    base.update(kw)
    return ExperimentConfig(**base)  # type: ignore[arg-type]


def run(cfg: ExperimentConfig, metrics: bool = False) -> tuple[SerialRunner, list[dict], dict[str, float]]:
    torch.set_num_threads(1)
    path = rundir.create(cfg)
    cfg = dataclasses.replace(cfg, run_dir=str(path), service=dataclasses.replace(
        cfg.service, metrics_port=0 if metrics else None))
    runner = SerialRunner(cfg, path)
    exporter = telemetry.attach(runner.log, cfg) if metrics else None
    gauges = {}
    try:
        runner.run()
        if exporter is not None:
            with urllib.request.urlopen(f"http://127.0.0.1:{exporter.port}/metrics", timeout=5) as r:
                for line in r.read().decode().splitlines():
                    if line.startswith("avtd_agent_active{"):
                        gauges[line.split('"')[1]] = float(line.rsplit(" ", 1)[1])
    finally:
        if exporter is not None:
            exporter.close()
    return runner, rundir.MetricsLog(path).read(), gauges


@pytest.mark.slow
def test_a_pruned_run_retires_records_and_exports_it(tmp_path: Path) -> None:
    runner, records, gauges = run(pruned_config(tmp_path / "run"), metrics=True)
    decisions = rundir.read_pruning_log(runner.run_dir)
    assert [d["env_steps"] for d in decisions] == [100, 700]
    assert decisions[0]["retired"] == [] and "no updates yet" in decisions[0]["reason"]  # Inside the warm-up.
    retired = decisions[1]["retired"]
    assert retired, decisions[1]  # The broken agents are worse than ln with confidence by step 700.
    assert "ln" not in retired and decisions[1]["best"] not in retired
    last = records[-1]
    full_updates = 2 * (last["train_transitions"] - 200)
    for name, agent in last["agents"].items():
        if name in retired:
            assert agent["active"] is False and agent["valid_td"] is None and agent["eval_return"] is None
            assert agent["retired"]["env_steps"] == 700 and agent["retired"]["best"] == decisions[1]["best"]
            assert agent["retired"]["delta_low"] > 0  # Why: worse than the best with confidence.
            assert agent["updates"] == agent["retired"]["updates"] < full_updates  # It stopped updating.
            assert gauges[name] == 0.0
            kept = checkpoint.load(rundir.retired_checkpoint(runner.run_dir / "checkpoints",
                                                             runner.config.agents.index(name)))
            assert kept["names"] == [name] and kept["learner"]["group"]["critic_updates"] == agent["updates"]
        else:
            assert agent["active"] is True and agent["retired"] is None and agent["updates"] == full_updates
            assert gauges[name] == 1.0
    # The retired agents act no more: their share of the steps stops growing after step 700.
    before = next(r for r in records if r["env_steps"] == 500)["agents"]
    steps = {r["env_steps"]: r for r in records}
    for name in retired:
        acted_500 = before[name]["selected_frac"] * 500
        acted_1000 = steps[1000]["agents"][name]["selected_frac"] * 1000
        acted_750 = steps[750]["agents"][name]["selected_frac"] * 750
        assert acted_1000 == pytest.approx(acted_750, abs=0.5) and acted_750 >= acted_500 - 0.5
    assert last["greedy_agent"] not in retired


@pytest.mark.slow
def test_a_run_resumed_after_a_prune_restores_the_same_active_set(tmp_path: Path) -> None:
    _, full, _ = run(pruned_config(tmp_path / "full"))
    cfg = pruned_config(tmp_path / "stopped")
    path = rundir.create(cfg)
    cfg = dataclasses.replace(cfg, run_dir=str(path))
    torch.set_num_threads(1)
    first = SerialRunner(cfg, path)

    def stop_after_750(record: dict) -> None:
        if record["env_steps"] == 750:
            os.kill(os.getpid(), signal.SIGINT)

    first.log.sinks.append(stop_after_750)
    with pytest.raises(rundir.Interrupted):
        first.run()
    assert first.retired  # The stop came after the prune at 700.
    second = SerialRunner(cfg, path)
    assert second.load_checkpoint()
    assert sorted(second.retired) == sorted(first.retired)
    assert second.selector.active.tolist() == first.selector.active.tolist()
    assert [i for lr in second.learners for i in lr.indices] == [i for lr in first.learners for i in lr.indices]
    second.run()
    records = rundir.MetricsLog(path).read()
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]
    assert json.dumps(strip) == json.dumps([{k: v for k, v in r.items() if k != "wall_time_s"} for r in full])
    assert [d["env_steps"] for d in rundir.read_pruning_log(path)] == [100, 700]


@pytest.mark.slow
def test_pruning_in_a_fused_group_decides_as_separate_learners_do(tmp_path: Path) -> None:
    _, separate, _ = run(pruned_config(tmp_path / "sep", steps=800))
    _, fused, _ = run(pruned_config(tmp_path / "fused", steps=800,
                                    service=ServiceConfig(agents_per_learner=3)))
    a, b = separate[-1]["agents"], fused[-1]["agents"]
    assert {n: v["active"] for n, v in a.items()} == {n: v["active"] for n, v in b.items()}
    for name in a:
        assert a[name]["updates"] == b[name]["updates"]
        if a[name]["active"]:
            assert a[name]["valid_td"] == pytest.approx(b[name]["valid_td"], rel=1e-3)
