"""Bad requests get INVALID_ARGUMENT / FAILED_PRECONDITION naming the field; nothing is inserted; serving goes on."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from rpc_helpers import small_config

from avtd_dist.rpc import codecs
from avtd_dist.rpc.client import transition
from avtd_dist.rpc.gen import avtd_pb2 as pb

INVALID, PRECONDITION = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION
OBS = np.array([1.0, 0.0, 0.5], np.float32)


def refused(call) -> grpc.RpcError:  # noqa: ANN001
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value


def good(episode: int, step: int, done: bool = False) -> pb.Transition:
    return transition(episode, step, OBS, np.array([0.25], np.float32), -1.0, OBS, False, done)


def mutated(t: pb.Transition, **fields: object) -> pb.Transition:
    out = pb.Transition()
    out.CopyFrom(t)
    for name, value in fields.items():
        if isinstance(value, pb.Tensor):
            getattr(out, name).CopyFrom(value)
        else:
            setattr(out, name, value)
    return out


def test_bad_transitions_are_refused_by_name_and_never_inserted(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run"), warmup=10_000, steps=10_000),
                   max_transitions_per_batch=8)
    train = served.bridge.runner.train
    with served.client() as c:
        ep = c.begin_episode().episode_id
        assert c.send([good(ep, 0), good(ep, 1)]).accepted == 2
        cases = [
            ([mutated(good(ep, 2), reward=float("nan"))], INVALID, "transitions[0].reward"),
            ([mutated(good(ep, 2), reward=float("inf"))], INVALID, "transitions[0].reward"),
            ([mutated(good(ep, 2), next_observation=codecs.encode(np.array([0, np.nan, 0], np.float32)))],
             INVALID, "transitions[0].next_observation"),
            ([mutated(good(ep, 2), observation=codecs.encode(np.zeros(4, np.float32)))],
             INVALID, "transitions[0].observation.shape"),
            ([mutated(good(ep, 2), observation=codecs.encode(np.zeros(3, np.int64)))],
             INVALID, "transitions[0].observation.dtype"),
            ([mutated(good(ep, 2), action=codecs.encode(np.array([1.5], np.float32)))],
             INVALID, "transitions[0].action"),
            ([mutated(good(ep, 2), action=pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[1], raw=b"\0\0"))],
             INVALID, "transitions[0].action.raw"),
            ([good(ep, 2), mutated(good(ep, 3), step=-1)], INVALID, "transitions[1].step"),
            ([good(ep, 3)], PRECONDITION, "transitions[0].step"),  # A gap: step 2 is missing.
            ([good(ep, 1)], PRECONDITION, "transitions[0].step"),  # A repeat.
            ([good(ep, 2), good(ep, 2)], PRECONDITION, "transitions[1].step"),
            ([good(ep + 7, 0)], PRECONDITION, "transitions[0].episode_id"),  # Never begun.
            ([good(ep, 2, done=True), good(ep, 3)], PRECONDITION, "transitions[1].episode_id"),
            ([], INVALID, "transitions"),
            ([good(ep, 2 + i) for i in range(9)], INVALID, "transitions"),  # Over the batch limit.
        ]
        for batch, code, field in cases:
            err = refused(lambda: c.send(batch))  # noqa: B023 - called at once
            assert err.code() == code and err.details().startswith(field + ":"), (field, err.details())
            assert train.inserted == 2  # All or nothing: not even the valid head of a batch went in.
        # One stream: a good batch is acknowledged, the bad one ends the stream, the good one stays.
        stream = c.stream(timeout=10)
        assert stream.send([good(ep, 2)]).accepted == 1
        with pytest.raises(grpc.RpcError) as e:
            stream.send([good(ep, 9)])
        assert e.value.code() == PRECONDITION
        assert c.send([good(ep, 3, done=True)]).accepted == 1
        err = refused(lambda: c.send([good(ep, 4)]))  # The episode ended.
        assert err.code() == PRECONDITION and "not an open episode" in err.details()
        assert train.inserted == 4 and c.status().train_episodes == 1


def test_bad_act_requests(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run"), warmup=0))
    with served.client() as c:
        ep = c.begin_episode().episode_id
        cases = [
            (pb.ActRequest(episode_id=ep, observation=codecs.encode(np.zeros(2, np.float32))), INVALID,
             "observation.shape"),
            (pb.ActRequest(episode_id=ep, observation=codecs.encode(np.array([0, 0, np.inf], np.float32))),
             INVALID, "observation"),
            (pb.ActRequest(episode_id=ep, observation=pb.Tensor(dtype=pb.DTYPE_FLOAT64, shape=[3])), INVALID,
             "observation.payload"),
            (pb.ActRequest(evaluation=True, agent="droq9", observation=codecs.encode(OBS)), INVALID, "agent"),
            (pb.ActRequest(episode_id=ep, agent="ln", observation=codecs.encode(OBS)), INVALID, "agent"),
            (pb.ActRequest(episode_id=ep + 1, observation=codecs.encode(OBS)), PRECONDITION, "episode_id"),
            (pb.ActRequest(episode_id=ep, step=1, observation=codecs.encode(OBS)), PRECONDITION, "step"),
        ]
        for request, code, field in cases:
            err = refused(lambda: c.stub.Act(request, timeout=5))  # noqa: B023
            assert err.code() == code and err.details().startswith(field + ":"), (field, err.details())
        assert served.bridge.runner.selector.counts.sum() == 0  # No refused call drew an agent.
        # A retried Act for the same step gets the same answer; the ε-rule drew once.
        a1, r1 = c.act(ep, 0, OBS)
        a2, r2 = c.act(ep, 0, OBS)
        assert np.array_equal(a1, a2) and r1.agent == r2.agent and served.bridge.runner.selector.counts.sum() == 1
        assert c.act_eval(OBS, "wd0.01").shape == (1,)
        # Once step 0's transition is in, Act for step 0 is out of order.
        c.send([transition(ep, 0, OBS, a1, -1.0, OBS, False, False)])
        assert refused(lambda: c.act(ep, 0, OBS)).code() == PRECONDITION
        assert c.act(ep, 1, OBS)[1].split == pb.SPLIT_TRAIN


def test_oversized_messages_and_deadlines(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run")), max_message_bytes=64 << 10)
    with served.client() as c:
        big = pb.ActRequest(evaluation=True, observation=codecs.encode(np.zeros(40_000, np.float32)))
        err = refused(lambda: c.stub.Act(big, timeout=5))
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # gRPC's own limit, before any handler runs.
        # Under the transport limit but not the env's shape: named by the codec.
        mid = pb.ActRequest(evaluation=True, observation=codecs.encode(np.zeros(4_000, np.float32)))
        assert refused(lambda: c.stub.Act(mid, timeout=5)).details().startswith("observation.shape:")
        # A policy that cannot answer in time (its lock held, as by a long update): the deadline ends the call.
        with served.bridge.model_lock:
            err = refused(lambda: c.stub.Act(pb.ActRequest(evaluation=True, observation=codecs.encode(OBS)),
                                             timeout=0.3))
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert c.act_eval(OBS).shape == (1,) and c.status().env_steps == 0  # Still serving.


def test_budget_and_stop(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run"), steps=3, warmup=1, eval_every=10_000))
    with served.client() as c:
        ep = c.begin_episode().episode_id
        assert c.send([good(ep, 0), good(ep, 1), good(ep, 2)]).accepted == 3
        err = refused(lambda: c.send([good(ep, 3)]))
        assert err.code() == PRECONDITION and err.details().startswith("steps:")
        assert refused(c.begin_episode).code() == PRECONDITION
        reply = c.stop()
        assert reply.env_steps == 3 and reply.checkpoint_path.endswith("state.pt")
        assert refused(c.begin_episode).code() == grpc.StatusCode.UNAVAILABLE
    # Stop let the learners finish: UTD × (train transitions − warm-up) updates each.
    assert [lr.updates for lr in served.bridge.runner.learners] == [2 * (3 - 1)] * 2
