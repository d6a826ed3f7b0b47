"""External mode reproduces Algorithm 1: the same data, updates, selections and metrics as the serial runner."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
from rpc_helpers import example_client, small_config, wait_done

from avtd_dist import rundir
from avtd_dist.config import AVTDConfig
from avtd_dist.replay import FIELDS
from avtd_dist.runners.serial import SerialRunner


def test_grpc_client_reproduces_serial_runner(serve, tmp_path):
    # Episode 0 trains, episode 1 is held out (Pendulum's 200-step episodes); selection starts at step 250.
    cfg = small_config(str(tmp_path / "serial"), steps=400, eval_every=200,
                       avtd=AVTDConfig(heldout_every=1, validate_every=50, train_td_samples=64))
    serial = SerialRunner(cfg, rundir.create(cfg))
    serial.run()

    served = serve(dataclasses.replace(cfg, run_dir=str(tmp_path / "grpc")))
    with served.client() as client:
        result = example_client().drive(client)
        status = wait_done(client)
    bridge = served.bridge
    runner = bridge.runner
    assert result["steps"] == cfg.steps and status.done
    # Rate limiting with tolerance 0: every agent did exactly UTD × (train transitions − warm-up) updates.
    due = cfg.utd * (runner.train.inserted - cfg.warmup)
    assert [lr.updates for lr in runner.learners] == [lr.updates for lr in serial.learners]
    assert [lr.updates for lr in runner.learners] == [due] * len(runner.learners)
    assert runner.heldout.inserted == serial.heldout.inserted > 0
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(runner.train, name)[: len(runner.train)],
                                      getattr(serial.train, name)[: len(serial.train)], err_msg=name)
        np.testing.assert_array_equal(getattr(runner.heldout, name)[: len(runner.heldout)],
                                      getattr(serial.heldout, name)[: len(serial.heldout)], err_msg=name)
    np.testing.assert_array_equal(runner.selector.counts, serial.selector.counts)
    # Status reports what the serial runner ends with: the greedy agent and each agent's validation TD.
    assert serial.selector.greedy is not None and status.greedy_agent == cfg.agents[serial.selector.greedy]
    np.testing.assert_array_equal([a.valid_td for a in status.agents], serial.selector.scores)
    assert [a.updates for a in status.agents] == [due] * len(cfg.agents)

    def strip(records: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]

    grpc_log = strip(runner.log.read())
    assert len(grpc_log) == 2 and grpc_log == strip(serial.log.read()), json.dumps(grpc_log)[:500]
    for a, b in zip(runner.learners, serial.learners, strict=True):
        for (k, v), w in zip(a.group.actor_state().items(), b.group.actor_state().values(), strict=True):
            assert torch_equal(v, w), k


def torch_equal(a, b) -> bool:  # noqa: ANN001
    return bool((a == b).all())
