"""Without Ray: the service's components, stepped in lockstep, compute exactly what SerialRunner computes."""

from __future__ import annotations

import dataclasses

import pytest

from avtd_dist import rundir
from avtd_dist.algorithm import Schedule
from avtd_dist.learner import learner_groups
from avtd_dist.runners.serial import SerialRunner
from avtd_dist.service.env_core import EnvCore
from avtd_dist.service.evaluator import EvaluatorCore
from avtd_dist.service.learner_core import LearnerCore
from avtd_dist.service.rate_limiter import RateLimiter
from avtd_dist.service.replay_store import ReplayStore
from avtd_dist.service.scoreboard import ScoreBoard

KEYS = ("env_steps", "greedy_agent", "eval_return", "train_episodes", "heldout_episodes", "train_transitions",
        "heldout_transitions", "nan_rejections")
AGENT_KEYS = ("valid_td", "train_td", "q_gap", "mc_bias", "eval_return", "updates", "selected_frac", "resets")


def run_components(config, block_size: int) -> list[dict]:  # noqa: ANN001
    """The service's data flow in one process: env core → replay store → learner cores → scoreboard → env core."""
    env = EnvCore(config, ReplayStore(1, 1, 1, None, 1).worker_state())
    store = ReplayStore(env.obs_dim, env.act_dim, config.steps, None, block_size)
    groups = learner_groups(config)
    cores = [LearnerCore(config, j, g, env.obs_dim, env.act_dim, block_size, None) for j, g in enumerate(groups)]
    board = ScoreBoard(groups, stale_steps=2 * config.avtd.validate_every)
    evaluator = EvaluatorCore(config, env.obs_dim, env.act_dim)
    out = []
    for j, core in enumerate(cores):
        env.bank.load(j, core.learner.group.actor_state(), 0)
    while env.env_steps < config.steps:
        env.step()
        s = env.env_steps
        seq, chunk, events = env.chunk()
        env.resend.ack(store.insert(seq, chunk, events))
        for j, core in enumerate(cores):
            data = store.since(*core.cursors())
            core.receive(data, data["train"][0], data["heldout"][0])  # Handles are the arrays off Ray.
            while core.steps_done < s:
                core.step_once()
            env.bank.load(j, core.learner.group.actor_state(), core.updates)
        if Schedule(config).scores_due(s, env.train_inserted, env.heldout_inserted):
            for j, core in enumerate(cores):
                board.offer(j, core.report)
            assert board.tag() == s
            env.set_scores(board.tag(), board.vector())
        if Schedule(config).eval_due(s):
            out.append(evaluator.record(env.eval_point(), [c.snapshots.pop(s) for c in cores], 0.0))
    limiter = RateLimiter.from_config(config)
    assert all(c.updates == limiter.target(store.train.available) for c in cores)
    return out


@pytest.mark.parametrize("agents_per_learner,block_size", [(1, 64), (2, 100_000)])
def test_components_reproduce_the_serial_runner(tmp_path, make_config, agents_per_learner, block_size):
    config = make_config(steps=300, eval_every=150, warmup=60)
    config = dataclasses.replace(config, service=dataclasses.replace(config.service,
                                                                     agents_per_learner=agents_per_learner))
    run = rundir.create(dataclasses.replace(config, run_dir=str(tmp_path / "serial")))
    SerialRunner(config, run).run()
    serial = rundir.MetricsLog(run).read()
    ours = [rundir._clean(r) for r in run_components(config, block_size)]
    assert [r["env_steps"] for r in ours] == [150, 300]
    assert ours[-1]["greedy_agent"] is not None  # Selection did happen, so the comparison means something.
    for a, b in zip(serial, ours, strict=True):
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
        for name in config.agents:
            assert {k: a["agents"][name][k] for k in AGENT_KEYS} == {k: b["agents"][name][k] for k in AGENT_KEYS}
