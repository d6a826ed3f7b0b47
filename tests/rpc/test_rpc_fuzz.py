"""Property-based fuzzing over a real loopback channel: random and mutated messages never corrupt the replay.

An oracle, written apart from the server's codecs, predicts the status of each message; the server
must answer exactly that, keep serving, and in the end hold exactly the transitions the oracle
accepted, in order, in the right buffer.
"""

from __future__ import annotations

import dataclasses

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rpc_helpers import small_config

from avtd_dist.rpc.client import transition
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.schedule import EpisodeSchedule

OBS_DIM, ACT_DIM, MAX_BATCH = 3, 1, 8
OK, INVALID, PRECONDITION = grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION
FLOATS = st.floats(width=32, allow_nan=False, allow_infinity=False, min_value=-10, max_value=10)
SPLITS = {"train": pb.SPLIT_TRAIN, "heldout": pb.SPLIT_HELDOUT}
ODD = st.sampled_from([float("nan"), float("inf"), -float("inf"), 3.5e38, 1e300])


@dataclasses.dataclass
class Oracle:
    """The server's expected state: open episodes and every transition it should hold."""

    schedule: EpisodeSchedule = dataclasses.field(default_factory=lambda: EpisodeSchedule(heldout_every=2))
    open: dict[int, int] = dataclasses.field(default_factory=dict)  # episode → next step.
    kept: dict[str, list[tuple]] = dataclasses.field(default_factory=lambda: {"train": [], "heldout": []})


def vector(t: pb.Tensor, dim: int, bound: float | None) -> np.ndarray | None:
    """The float32 vector a Tensor holds if it is a valid one, else None (independent of avtd_dist.rpc.codecs)."""
    kinds = {pb.DTYPE_FLOAT32: ("floats", "<f4"), pb.DTYPE_FLOAT64: ("doubles", "<f8")}
    if t.dtype not in kinds or list(t.shape) != [dim]:
        return None
    field, np_type = kinds[t.dtype]
    which = t.WhichOneof("payload")
    if which == "raw":
        if len(t.raw) != dim * np.dtype(np_type).itemsize:
            return None
        values = np.frombuffer(t.raw, np_type)
    elif which == field and len(getattr(t, field).values) == dim:
        values = np.asarray(getattr(t, field).values, np_type)
    else:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        v = values.astype(np.float32)
    if not np.all(np.isfinite(v)) or (bound is not None and np.any(np.abs(v) > bound)):
        return None
    return v


def expected(oracle: Oracle, batch: pb.TransitionBatch) -> tuple[grpc.StatusCode, list[tuple]]:
    """The status the server must give `batch`, and the rows it inserts if OK."""
    ts = batch.transitions
    if not 1 <= len(ts) <= MAX_BATCH:
        return INVALID, []
    rows = []
    for t in ts:
        obs, act, nxt = vector(t.observation, OBS_DIM, None), vector(t.action, ACT_DIM, 1.0), \
            vector(t.next_observation, OBS_DIM, None)
        with np.errstate(over="ignore"):
            reward = np.float32(t.reward)
        if obs is None or act is None or nxt is None or not np.isfinite(reward) or t.step < 0:
            return INVALID, []
        rows.append((t.episode_id, t.step, obs, act, reward, nxt, t.terminated, t.truncated))
    nxt_step, ended = dict(oracle.open), set()
    for episode, step, *_, term, trunc in rows:
        if episode in ended or episode not in nxt_step or step != nxt_step[episode]:
            return PRECONDITION, []
        nxt_step[episode] = step + 1
        if term or trunc:
            ended.add(episode)
    return OK, rows


@st.composite
def tensors(draw, dim: int, bound: float = 1.0) -> pb.Tensor:  # noqa: ANN001
    """Mostly valid vectors; sometimes the wrong dtype, shape, payload field, byte count or a non-finite value."""
    values = draw(st.lists(st.floats(-bound, bound, width=32), min_size=dim, max_size=dim))
    kind = draw(st.sampled_from(["floats", "floats", "floats", "doubles", "raw32", "raw64", "bad"]))
    if kind == "bad":
        how = draw(st.sampled_from(["dtype", "shape", "count", "field", "raw", "odd", "bound", "empty"]))
        if how == "odd":
            values[draw(st.integers(0, dim - 1))] = draw(ODD)
        elif how == "bound":
            values[0] = draw(st.sampled_from([1.0001, -2.0, 1e6]))
        elif how == "empty":
            return pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[dim])
        t = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[dim], floats=pb.FloatArray(values=values))
        if how == "dtype":
            t.dtype = draw(st.sampled_from([pb.DTYPE_UNSPECIFIED, pb.DTYPE_INT64, 7]))
        elif how == "shape":
            t.ClearField("shape")
            t.shape.extend(draw(st.sampled_from([[], [dim + 1], [1, dim], [-dim], [dim, 1]])))
        elif how == "count":
            t.floats.values.append(0.0)
        elif how == "field":
            t.doubles.values.extend(values)
        elif how == "raw":
            t.raw = np.asarray(values, "<f4").tobytes()[: -draw(st.integers(1, 3))]
        return t
    if kind == "floats":
        return pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[dim], floats=pb.FloatArray(values=values))
    if kind == "doubles":
        return pb.Tensor(dtype=pb.DTYPE_FLOAT64, shape=[dim], doubles=pb.DoubleArray(values=values))
    np_type, dtype = ("<f4", pb.DTYPE_FLOAT32) if kind == "raw32" else ("<f8", pb.DTYPE_FLOAT64)
    return pb.Tensor(dtype=dtype, shape=[dim], raw=np.asarray(values, np_type).tobytes())


def transitions(draw, oracle: Oracle, n: int) -> list[pb.Transition]:  # noqa: ANN001
    """n transitions, mostly continuing an open episode in order, sometimes out of order or unknown."""
    # Every draw happens whatever the oracle's state, with fixed bounds: Hypothesis requires the shape of
    # the choices not to depend on state outside the test case.
    episodes = list(oracle.open)
    pick, index, unknown = draw(st.integers(0, 9)), draw(st.integers(0, 1 << 16)), draw(st.integers(-3, 500))
    episode = episodes[index % len(episodes)] if episodes and pick else unknown
    step = oracle.open.get(episode, 0)
    out = []
    for _ in range(n):
        jump = draw(st.sampled_from([0] * 12 + [-1, 1, 2, -step - 1]))
        end = draw(st.integers(0, 7)) == 0
        reward = draw(FLOATS) if draw(st.integers(0, 14)) else draw(ODD)
        out.append(pb.Transition(episode_id=episode, step=step + jump, observation=draw(tensors(OBS_DIM, 10.0)),
                                 action=draw(tensors(ACT_DIM)), reward=reward,
                                 next_observation=draw(tensors(OBS_DIM, 10.0)),
                                 terminated=end and draw(st.booleans()), truncated=end and draw(st.booleans())))
        step += 1
    return out


def flip_bytes(draw, data: bytes) -> bytes:  # noqa: ANN001
    """Random bytes, or a serialized message with bytes changed, cut or added."""
    how = draw(st.sampled_from(["random", "flip", "cut", "append"]))
    if how == "random" or not data:
        return draw(st.binary(max_size=64))
    if how == "flip":
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            b[draw(st.integers(0, 1 << 16)) % len(b)] = draw(st.integers(0, 255))
        return bytes(b)
    if how == "cut":
        return data[: draw(st.integers(0, 1 << 16)) % len(data)]
    return data + draw(st.binary(min_size=1, max_size=16))


@pytest.mark.slow
def test_fuzzed_messages_never_corrupt_the_replay(serve, tmp_path):
    cfg = small_config(str(tmp_path / "run"), steps=100_000, warmup=100_000, eval_every=100_000)
    served = serve(cfg, max_transitions_per_batch=MAX_BATCH)
    oracle = Oracle()
    sent = {"messages": 0, "accepted": 0, "refused": 0}
    client = served.client(timeout=5)
    raw_send = client.channel.stream_stream("/avtd.v1.Avtd/SendTransitions")  # Bytes in, bytes out.

    def status_of(call) -> grpc.StatusCode:  # noqa: ANN001
        try:
            call()
            return OK
        except grpc.RpcError as e:
            assert e.code() in (INVALID, PRECONDITION), (e.code(), e.details())
            assert e.details().split(":")[0], e.details()  # Every refusal names a field first.
            return e.code()

    @settings(max_examples=1_000, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def one_message(data: st.DataObject) -> None:
        def begin() -> None:
            sent["messages"] += 1
            episode = client.begin_episode()
            number, split = oracle.schedule.next_episode()
            assert (episode.episode_id, episode.split) == (number, SPLITS[split])
            oracle.open[episode.episode_id] = 0

        while len(oracle.open) < 2:  # Keep episodes to continue (Hypothesis favours the first choices).
            begin()
        kind = data.draw(st.sampled_from(["batch"] * 7 + ["bytes"] * 2 + ["act", "begin"]))
        if kind == "begin":
            begin()
            return
        sent["messages"] += 1
        if kind == "act":
            obs = data.draw(tensors(OBS_DIM, 10.0))
            agent = data.draw(st.sampled_from(["", "ln", "wd0.01", "droq0.5", "LN", "ln "]))
            request = pb.ActRequest(evaluation=True, agent=agent, observation=obs)
            want = OK if vector(obs, OBS_DIM, None) is not None and agent in ("", "ln", "wd0.01") else INVALID
            assert status_of(lambda: client.stub.Act(request, timeout=5)) == want
            return
        n = data.draw(st.sampled_from([1, 1, 1, 2, 3, 0, MAX_BATCH + 1]))
        batch = pb.TransitionBatch(transitions=transitions(data.draw, oracle, n))
        payload = batch.SerializeToString()
        if kind == "bytes":
            payload = flip_bytes(data.draw, payload)
            try:
                batch = pb.TransitionBatch.FromString(payload)
                want, rows = expected(oracle, batch)
            except Exception:  # noqa: BLE001 - not a TransitionBatch at all
                want, rows = INVALID, []
        else:
            want, rows = expected(oracle, batch)
        got = status_of(lambda: list(raw_send(iter([payload]), timeout=5)))
        assert got == want, (want, got, batch)
        sent["accepted" if got == OK else "refused"] += 1
        for episode, step, obs, act, reward, nxt, term, trunc in rows:
            split = oracle.schedule.split_of(episode)
            oracle.kept[split].append((obs, act, reward, nxt, term, trunc, episode))
            oracle.open[episode] = step + 1
            if term or trunc:
                del oracle.open[episode]

    one_message()
    print("fuzz:", sent)
    assert sent["messages"] >= 1_000 and sent["accepted"] > 50 and sent["refused"] > 300, sent
    # The walk need not end a held-out episode (how often it begins and ends episodes varies from
    # run to run): end one now with a valid message, beginning episodes until one is held out, so
    # the checks below always cover a finished held-out episode beside the fuzzed ones.
    while not (held := [e for e in oracle.open if oracle.schedule.split_of(e) == "heldout"]):
        episode = client.begin_episode()
        number, split = oracle.schedule.next_episode()
        assert (episode.episode_id, episode.split) == (number, SPLITS[split])
        oracle.open[episode.episode_id] = 0
    obs, act = np.full(OBS_DIM, 0.5, np.float32), np.full(ACT_DIM, 0.25, np.float32)
    client.send([transition(held[0], oracle.open[held[0]], obs, act, 1.0, obs, False, True)])
    oracle.kept["heldout"].append((obs, act, 1.0, obs, False, True, held[0]))
    del oracle.open[held[0]]
    # Still serving, and the replay holds exactly the accepted transitions, in order.
    status = client.status()
    assert status.train_transitions == len(oracle.kept["train"]) and status.open_episodes == len(oracle.open)
    runner = served.bridge.runner
    for split, buffer in (("train", runner.train), ("heldout", runner.heldout)):
        rows = oracle.kept[split]
        assert buffer.inserted == len(rows)
        for i, name in enumerate(("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")):
            held = getattr(buffer, name)[: len(rows)]
            want = np.asarray([r[i] for r in rows], held.dtype).reshape(held.shape)
            np.testing.assert_array_equal(held, want, err_msg=f"{split}.{name}")
    assert runner.heldout.inserted > 0 and status.heldout_episodes > 0, (sent, oracle.schedule, len(oracle.open))
    client.close()
