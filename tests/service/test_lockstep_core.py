"""Without Ray: the service's components, stepped in lockstep, compute exactly what SerialRunner computes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avtd_dist import rundir
from avtd_dist.algorithm import Schedule
from avtd_dist.config import learner_groups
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


def step_components(env, store, cores) -> None:  # noqa: ANN001
    """One env step into the replay store, then every learner core caught up to it."""
    env.step()
    seq, chunk, events = env.chunk()
    env.resend.ack(store.insert(seq, chunk, events, streams=env.streams()))
    for core in cores:
        data = store.since(*core.cursors())
        core.receive(data, data["train"][0], data["heldout"][0])  # Handles are the arrays off Ray.
        while core.steps_done < env.env_steps:
            core.step_once()


def run_components(config, block_size: int, checkpoints=None, restart_learner_at: int = 0,  # noqa: ANN001
                   restart_env_at: int = 0, store_out: list | None = None) -> list[dict]:
    """The service's data flow in one process: env core → replay store → learner cores → scoreboard → env core.

    restart_learner_at: after that step, learner 0 is rebuilt from its last checkpoint (in `checkpoints`)
    with an empty replica and catches up, as a restarted learner actor does; restart_env_at: after
    that step, the env core is rebuilt from the replay's worker_state(), as a restarted env worker is,
    and gets the weights and the scores the others have (as the selector pushes them again).
    """
    env = EnvCore(config, ReplayStore(1, 1, 1, None, 1).worker_state())
    store = ReplayStore(env.obs_dim, env.act_dim, config.steps, None, block_size)
    groups = learner_groups(config)
    cores = [LearnerCore(config, j, g, env.obs_dim, env.act_dim, block_size, checkpoints) for j, g in enumerate(groups)]
    board = ScoreBoard(groups, stale_steps=2 * config.avtd.validate_every, lockstep=True)
    evaluator = EvaluatorCore(config, env.obs_dim, env.act_dim)
    out = []
    for j, core in enumerate(cores):
        env.bank.load(j, core.learner.group.actor_state(), 0)
    while env.env_steps < config.steps:
        if env.env_steps and env.env_steps == restart_learner_at:
            cores[0] = LearnerCore(config, 0, groups[0], env.obs_dim, env.act_dim, block_size, checkpoints)
            assert cores[0].restored and cores[0].steps_done < env.env_steps  # Behind: it redoes steps.
            board.offer(0, cores[0].report)  # The report of its checkpoint: the tag is held there.
            assert board.tag() < env.env_steps
        if env.env_steps and env.env_steps == restart_env_at:
            tag, vector = env.score_tag, [float(x) for x in env.selector.scores]
            env = EnvCore(config, store.worker_state())
            assert env.restored_score_tag == tag
            env.set_scores(tag, vector)
            for j, core in enumerate(cores):
                env.bank.load(j, core.learner.group.actor_state(), core.updates)
        step_components(env, store, cores)
        s = env.env_steps
        for j, core in enumerate(cores):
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
    if store_out is not None:
        store_out.append(store)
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


def test_a_learner_checkpointed_at_a_stop_keeps_its_scores(tmp_path, make_config):
    """A learner stopped (and checkpointed) right after a validation step measures again only at the
    next one, after the env worker's next steps; a lockstep env worker resumed there waits for the
    scores of the step it stopped at. So the checkpoint keeps the learner's last report: without it
    the resumed run's scoreboard would hold its tag at 0 and the run would wait for ever."""
    config = make_config(steps=400, warmup=60, eval_every=400)
    env = EnvCore(config, ReplayStore(1, 1, 1, None, 1).worker_state())
    store = ReplayStore(env.obs_dim, env.act_dim, config.steps, None, 64)
    groups = learner_groups(config)
    cores = [LearnerCore(config, j, g, env.obs_dim, env.act_dim, 64, tmp_path) for j, g in enumerate(groups)]
    while env.env_steps < 300:  # The held-out episode starts at 200; validations at 250 and 300.
        step_components(env, store, cores)
    for core in cores:  # The stop: every learner writes its checkpoint where it is.
        assert core.report is not None and core.report["env_steps"] == 300
        core.save_checkpoint()
    again = [LearnerCore(config, j, g, env.obs_dim, env.act_dim, 64, tmp_path) for j, g in enumerate(groups)]
    board = ScoreBoard(groups, stale_steps=2 * config.avtd.validate_every, lockstep=True)
    for j, (old, new) in enumerate(zip(cores, again, strict=True)):
        assert new.restored and new.steps_done == 300 and new.report == old.report
        board.offer(j, new.report)
    assert board.tag() == 300 and board.vector() == [s for c in cores for s in c.report["scores"]]


@pytest.mark.slow
def test_restarted_learner_and_env_worker_keep_the_run_exactly(tmp_path, make_config):
    """A learner rebuilt from its checkpoint redoes the steps since then on the replay's timeline, and an
    env worker rebuilt from the replay continues its random streams and the open episode: the run's
    records and every row of its replay are those of the uninterrupted run."""
    config = make_config(steps=400, eval_every=200, warmup=60, agents=("ln", "wd0.01", "droq0.01"))
    config = dataclasses.replace(config, service=dataclasses.replace(config.service, agents_per_learner=2,
                                                                     learner_checkpoint_every=50))
    full_store: list = []
    full = [rundir._clean(r) for r in run_components(config, 64, store_out=full_store)]
    again_store: list = []
    # The learner restarts at 230 from its checkpoint of about 100 steps earlier; the env worker at 333,
    # inside an episode (Pendulum's are 200 steps) and between two score steps.
    again = [rundir._clean(r) for r in run_components(config, 64, checkpoints=tmp_path / "ckpt", restart_learner_at=230,
                                                      restart_env_at=333, store_out=again_store)]
    assert [r["env_steps"] for r in again] == [200, 400] and again[-1]["greedy_agent"] is not None
    for a, b in zip(full, again, strict=True):
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
        for name in config.agents:
            assert {k: a["agents"][name][k] for k in AGENT_KEYS} == {k: b["agents"][name][k] for k in AGENT_KEYS}
    x, y = full_store[0], again_store[0]
    for k, v in x.timeline.items():
        np.testing.assert_array_equal(v, y.timeline[k], err_msg=k)
    for buf in ("train", "heldout"):
        a, b = getattr(x, buf), getattr(y, buf)
        assert a.available == b.available
        for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode"):
            np.testing.assert_array_equal(a.field(name, np.arange(a.available)), b.field(name, np.arange(b.available)),
                                          err_msg=f"{buf}.{name}")
