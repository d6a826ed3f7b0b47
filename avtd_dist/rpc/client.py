"""A small Python client of avtd.v1: channel setup (TLS, bearer token, deadlines) and numpy in/out."""

from __future__ import annotations

import queue
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from avtd_dist.rpc import codecs
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.gen import avtd_pb2_grpc as pb_grpc

DEFAULT_TIMEOUT_S = 30.0  # Per call; Act may wait while the learners catch up.


def transition(episode: int, step: int, obs: np.ndarray, action: np.ndarray, reward: float,
               next_obs: np.ndarray, terminated: bool, truncated: bool) -> pb.Transition:
    return pb.Transition(episode_id=episode, step=step, observation=codecs.encode(np.asarray(obs, np.float32)),
                         action=codecs.encode(np.asarray(action, np.float32)), reward=float(reward),
                         next_observation=codecs.encode(np.asarray(next_obs, np.float32)),
                         terminated=bool(terminated), truncated=bool(truncated))


class TransitionStream:
    """One long-lived SendTransitions stream: send() a batch, get its ack (raises grpc.RpcError on refusal)."""

    def __init__(self, stub: pb_grpc.AvtdStub, metadata: Sequence[tuple[str, str]], timeout: float | None) -> None:
        self._requests: queue.SimpleQueue[pb.TransitionBatch | None] = queue.SimpleQueue()
        self._acks = stub.SendTransitions(self._iterate(), metadata=metadata, timeout=timeout)

    def _iterate(self) -> Iterator[pb.TransitionBatch]:
        while (batch := self._requests.get()) is not None:
            yield batch

    def send(self, transitions: Sequence[pb.Transition]) -> pb.TransitionAck:
        self._requests.put(pb.TransitionBatch(transitions=list(transitions)))
        return next(self._acks)

    def close(self) -> None:
        self._requests.put(None)
        for _ in self._acks:  # Drains to the end of the stream.
            pass


class Client:
    """Args:
        target: HOST:PORT of `avtd-dist serve`.
        token: the bearer token, if the server has one.
        root_cert: PEM bytes or a path: use TLS and trust this certificate.
        timeout: the deadline of every call, in seconds.
    """

    def __init__(self, target: str, token: str | None = None, root_cert: bytes | str | Path | None = None,
                 timeout: float = DEFAULT_TIMEOUT_S, max_message_bytes: int = 4 << 20) -> None:
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes)]
        if root_cert is not None:
            pem = root_cert if isinstance(root_cert, bytes) else Path(root_cert).read_bytes()
            self.channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(pem), options)
        else:
            self.channel = grpc.insecure_channel(target, options)
        self.stub = pb_grpc.AvtdStub(self.channel)
        self.metadata = [("authorization", f"Bearer {token}")] if token else []
        self.timeout = timeout

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def _call(self, method: str, request: object) -> Any:
        return getattr(self.stub, method)(request, metadata=self.metadata, timeout=self.timeout)

    def wait_ready(self, timeout: float = 30.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout)

    def spec(self) -> pb.Spec:
        return self._call("GetSpec", pb.GetSpecRequest())

    def begin_episode(self) -> pb.Episode:
        return self._call("BeginEpisode", pb.BeginEpisodeRequest())

    def act(self, episode: int, step: int, obs: np.ndarray) -> tuple[np.ndarray, pb.ActResponse]:
        r = self._call("Act", pb.ActRequest(episode_id=episode, step=step,
                                            observation=codecs.encode(np.asarray(obs, np.float32))))
        return codecs.decode(r.action, "action"), r

    def act_eval(self, obs: np.ndarray, agent: str = "") -> np.ndarray:
        r = self._call("Act", pb.ActRequest(evaluation=True, agent=agent,
                                            observation=codecs.encode(np.asarray(obs, np.float32))))
        return codecs.decode(r.action, "action")

    def stream(self, timeout: float | None = None) -> TransitionStream:
        """A transition stream; its deadline covers the whole stream (None: no deadline)."""
        return TransitionStream(self.stub, self.metadata, timeout)

    def send(self, transitions: Sequence[pb.Transition]) -> pb.TransitionAck:
        """One batch on its own short stream."""
        acks = list(self.stub.SendTransitions(iter([pb.TransitionBatch(transitions=list(transitions))]),
                                              metadata=self.metadata, timeout=self.timeout))
        return acks[0]

    def status(self) -> pb.StatusResponse:
        return self._call("Status", pb.StatusRequest())

    def checkpoint(self) -> pb.CheckpointResponse:
        return self._call("Checkpoint", pb.CheckpointRequest())

    def stop(self, skip_checkpoint: bool = False) -> pb.StopResponse:
        return self._call("Stop", pb.StopRequest(skip_checkpoint=skip_checkpoint))
