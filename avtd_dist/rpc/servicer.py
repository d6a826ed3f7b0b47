"""The avtd.v1.Avtd service: decodes and validates requests, calls the bridge, maps errors to status codes."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Iterator
from typing import Any

import grpc
import numpy as np
from google.protobuf.message import DecodeError

from avtd_dist.rpc import codecs
from avtd_dist.rpc.bridge import Bridge, Exhausted, Precondition, StepData, Unavailable
from avtd_dist.rpc.codecs import BadMessage
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.gen import avtd_pb2_grpc as pb_grpc

SPLITS = {"train": pb.SPLIT_TRAIN, "heldout": pb.SPLIT_HELDOUT}
MAX_WAIT_S = 60.0  # The longest a call waits on lagging learners, whatever the client's deadline.
log = logging.getLogger(__name__)


class Undecodable:
    """What the deserializer hands over for bytes that are not the method's request message.

    gRPC's own deserializer would answer INTERNAL; the API answers INVALID_ARGUMENT instead.
    """

    def __init__(self, message: str, error: str) -> None:
        self.detail = f"request: not a valid {message} ({error})"


def _parser(cls: Any) -> Callable[[bytes], object]:
    def parse(data: bytes) -> object:
        try:
            return cls.FromString(data)
        except (DecodeError, ValueError, RuntimeError) as e:
            return Undecodable(cls.DESCRIPTOR.full_name, str(e) or type(e).__name__)

    return parse


def _timeout(context: grpc.ServicerContext) -> float:
    remaining = context.time_remaining()
    return MAX_WAIT_S if remaining is None else max(0.0, min(MAX_WAIT_S, remaining))


def _internal(context: grpc.ServicerContext, e: Exception, method: str) -> None:
    """An exception no refusal maps: INTERNAL with its type and message (the traceback goes to the log).

    Re-raises a gRPC error (a client that cancelled or whose deadline passed: gRPC ends the call
    itself, without logging it) and anything raised once the call was aborted or is no longer active.
    """
    if isinstance(e, grpc.RpcError) or context.code() is not None or not context.is_active():
        raise e
    log.exception("%s failed", method)
    context.abort(grpc.StatusCode.INTERNAL, f"{method}: {type(e).__name__}: {str(e)[:300]}")


def _errors(fn: Callable) -> Callable:
    """Every refusal leaves state untouched and ends only this call: the server keeps serving.

    A failure that is no refusal (a bug, a policy call that raised) ends the call with INTERNAL.
    """

    @functools.wraps(fn)
    def wrapper(self: AvtdServicer, request: object, context: grpc.ServicerContext) -> Any:
        try:
            if isinstance(request, Undecodable):
                raise BadMessage("request", request.detail[len("request: "):])
            return fn(self, request, context)
        except BadMessage as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except Precondition as e:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(e))
        except Exhausted as e:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e))
        except Unavailable as e:
            context.abort(grpc.StatusCode.UNAVAILABLE, str(e))
        except TimeoutError:
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "the policy did not answer before the deadline")
        except Exception as e:  # noqa: BLE001 - mapped to INTERNAL, not gRPC's bare UNKNOWN.
            _internal(context, e, fn.__name__)
        return None  # context.abort raised: not reached.

    return wrapper


class AvtdServicer(pb_grpc.AvtdServicer):
    """Args: bridge: the experiment; max_batch: transitions per TransitionBatch; on_stop: called after Stop."""

    def __init__(self, bridge: Bridge, max_batch: int = 1024, on_stop: Callable[[], None] | None = None) -> None:
        self.bridge, self.max_batch, self.on_stop = bridge, max_batch, on_stop
        runner = bridge.runner
        self.obs_dim, self.act_dim = runner.obs_dim, runner.act_dim
        space: Any = runner.env.observation_space
        self.obs_low = np.broadcast_to(np.asarray(space.low, np.float32), (self.obs_dim,))
        self.obs_high = np.broadcast_to(np.asarray(space.high, np.float32), (self.obs_dim,))

    @_errors
    def GetSpec(self, request: pb.GetSpecRequest, context: grpc.ServicerContext) -> pb.Spec:
        cfg = self.bridge.config
        ones = np.ones(self.act_dim, np.float32)
        return pb.Spec(
            env=cfg.env,
            observation=pb.BoxSpec(shape=[self.obs_dim], low=codecs.encode(self.obs_low.copy()),
                                   high=codecs.encode(self.obs_high.copy())),
            action=pb.BoxSpec(shape=[self.act_dim], low=codecs.encode(-ones), high=codecs.encode(ones)),
            agents=[pb.AgentSpec(index=i, name=n) for i, n in enumerate(cfg.agents)],
            seed=cfg.seed, steps=cfg.steps, warmup=cfg.warmup, utd=cfg.utd, heldout_every=cfg.avtd.heldout_every,
            epsilon=cfg.epsilon, selection=cfg.avtd.selection, tolerance=self.bridge.tolerance,
            max_transitions_per_batch=self.max_batch, env_steps=self.bridge.env_steps)

    @_errors
    def BeginEpisode(self, request: pb.BeginEpisodeRequest, context: grpc.ServicerContext) -> pb.Episode:
        episode, split, seed = self.bridge.begin_episode(_timeout(context))
        return pb.Episode(episode_id=episode, split=SPLITS[split], reset_seed=seed)

    @_errors
    def Act(self, request: pb.ActRequest, context: grpc.ServicerContext) -> pb.ActResponse:
        if request.evaluation:
            # Announced to the batcher at once, so a forming batch waits for it. (A data-stream Act may
            # first wait on the learners, or need no forward pass in the warm-up: it is not announced.)
            with self.bridge.batcher.caller():
                obs = codecs.decode_vector(request.observation, "observation", self.obs_dim)
                action, agent = self.bridge.act_eval(obs, request.agent, _timeout(context))
            split, random = pb.SPLIT_UNSPECIFIED, False
        else:
            obs = codecs.decode_vector(request.observation, "observation", self.obs_dim)
            if request.agent:
                raise BadMessage("agent", "is only for evaluation requests; the ε-rule picks the acting agent")
            action, agent, name, random = self.bridge.act(request.episode_id, request.step, obs, _timeout(context))
            split = SPLITS[name]
        return pb.ActResponse(action=codecs.encode(action), agent=self.bridge.config.agents[agent],
                              agent_index=agent, split=split, random=random, env_steps=self.bridge.env_steps)

    def decode_batch(self, batch: pb.TransitionBatch) -> list[StepData]:
        n = len(batch.transitions)
        if n == 0:
            raise BadMessage("transitions", "is empty")
        if n > self.max_batch:
            raise BadMessage("transitions", f"holds {n} transitions, more than {self.max_batch}")
        out = []
        for i, t in enumerate(batch.transitions):
            f = f"transitions[{i}]"
            with np.errstate(over="ignore"):
                finite = np.isfinite(np.float32(t.reward))  # The buffer stores float32: 1e300 would be inf.
            if not finite:
                raise BadMessage(f"{f}.reward", f"must be finite in float32; got {t.reward}")
            if t.step < 0:
                raise BadMessage(f"{f}.step", f"must be ≥ 0; got {t.step}")
            out.append(StepData(
                t.episode_id, t.step, codecs.decode_vector(t.observation, f"{f}.observation", self.obs_dim),
                codecs.decode_vector(t.action, f"{f}.action", self.act_dim, bound=1.0), float(t.reward),
                codecs.decode_vector(t.next_observation, f"{f}.next_observation", self.obs_dim),
                bool(t.terminated), bool(t.truncated)))
        return out

    def SendTransitions(self, request_iterator: Iterator[pb.TransitionBatch],
                        context: grpc.ServicerContext) -> Iterator[pb.TransitionAck]:
        try:
            for batch in request_iterator:
                if isinstance(batch, Undecodable):
                    raise BadMessage("request", batch.detail[len("request: "):])
                accepted = self.bridge.add(self.decode_batch(batch), _timeout(context))
                s = self.bridge.runner
                yield pb.TransitionAck(accepted=accepted, env_steps=self.bridge.env_steps,
                                       train_transitions=s.train.inserted, heldout_transitions=s.heldout.inserted)
        except BadMessage as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except Precondition as e:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(e))
        except Unavailable as e:
            context.abort(grpc.StatusCode.UNAVAILABLE, str(e))
        except Exception as e:  # noqa: BLE001 - mapped to INTERNAL, not gRPC's bare UNKNOWN.
            _internal(context, e, "SendTransitions")

    @_errors
    def Status(self, request: pb.StatusRequest, context: grpc.ServicerContext) -> pb.StatusResponse:
        s = self.bridge.status()
        return pb.StatusResponse(
            **{k: v for k, v in s.items() if k not in ("agents", "learner")},
            agents=[pb.AgentStatus(**a) for a in s["agents"]], learner=pb.LearnerHealth(**s["learner"]))

    @_errors
    def Checkpoint(self, request: pb.CheckpointRequest, context: grpc.ServicerContext) -> pb.CheckpointResponse:
        path, steps = self.bridge.checkpoint(_timeout(context))
        return pb.CheckpointResponse(path=path, env_steps=steps)

    @_errors
    def Stop(self, request: pb.StopRequest, context: grpc.ServicerContext) -> pb.StopResponse:
        path, steps = self.bridge.stop(checkpoint=not request.skip_checkpoint, timeout=_timeout(context))
        if self.on_stop is not None:
            self.on_stop()
        return pb.StopResponse(checkpoint_path=path, env_steps=steps)


UNARY: dict[str, tuple[Any, Any]] = {
    "GetSpec": (pb.GetSpecRequest, pb.Spec), "BeginEpisode": (pb.BeginEpisodeRequest, pb.Episode),
    "Act": (pb.ActRequest, pb.ActResponse), "Status": (pb.StatusRequest, pb.StatusResponse),
    "Checkpoint": (pb.CheckpointRequest, pb.CheckpointResponse), "Stop": (pb.StopRequest, pb.StopResponse),
}


def register(servicer: AvtdServicer, server: grpc.Server) -> None:
    """Adds the service as the generated add_AvtdServicer_to_server would, with lenient deserializers."""
    handlers = {name: grpc.unary_unary_rpc_method_handler(getattr(servicer, name), request_deserializer=_parser(req),
                                                          response_serializer=resp.SerializeToString)
                for name, (req, resp) in UNARY.items()}
    handlers["SendTransitions"] = grpc.stream_stream_rpc_method_handler(
        servicer.SendTransitions, request_deserializer=_parser(pb.TransitionBatch),
        response_serializer=pb.TransitionAck.SerializeToString)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("avtd.v1.Avtd", handlers),))
