from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]
    DTYPE_INT64: _ClassVar[DType]

class Split(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SPLIT_UNSPECIFIED: _ClassVar[Split]
    SPLIT_TRAIN: _ClassVar[Split]
    SPLIT_HELDOUT: _ClassVar[Split]
DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
DTYPE_INT64: DType
SPLIT_UNSPECIFIED: Split
SPLIT_TRAIN: Split
SPLIT_HELDOUT: Split

class FloatArray(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class DoubleArray(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class Int64Array(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, values: _Optional[_Iterable[int]] = ...) -> None: ...

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "floats", "doubles", "int64s", "raw")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    FLOATS_FIELD_NUMBER: _ClassVar[int]
    DOUBLES_FIELD_NUMBER: _ClassVar[int]
    INT64S_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    dtype: DType
    shape: _containers.RepeatedScalarFieldContainer[int]
    floats: FloatArray
    doubles: DoubleArray
    int64s: Int64Array
    raw: bytes
    def __init__(self, dtype: _Optional[_Union[DType, str]] = ..., shape: _Optional[_Iterable[int]] = ..., floats: _Optional[_Union[FloatArray, _Mapping]] = ..., doubles: _Optional[_Union[DoubleArray, _Mapping]] = ..., int64s: _Optional[_Union[Int64Array, _Mapping]] = ..., raw: _Optional[bytes] = ...) -> None: ...

class BoxSpec(_message.Message):
    __slots__ = ("shape", "low", "high")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    low: Tensor
    high: Tensor
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., low: _Optional[_Union[Tensor, _Mapping]] = ..., high: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class AgentSpec(_message.Message):
    __slots__ = ("index", "name")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    index: int
    name: str
    def __init__(self, index: _Optional[int] = ..., name: _Optional[str] = ...) -> None: ...

class GetSpecRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Spec(_message.Message):
    __slots__ = ("env", "observation", "action", "agents", "seed", "steps", "warmup", "utd", "heldout_every", "epsilon", "selection", "tolerance", "max_transitions_per_batch", "env_steps")
    ENV_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    WARMUP_FIELD_NUMBER: _ClassVar[int]
    UTD_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_EVERY_FIELD_NUMBER: _ClassVar[int]
    EPSILON_FIELD_NUMBER: _ClassVar[int]
    SELECTION_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    MAX_TRANSITIONS_PER_BATCH_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    env: str
    observation: BoxSpec
    action: BoxSpec
    agents: _containers.RepeatedCompositeFieldContainer[AgentSpec]
    seed: int
    steps: int
    warmup: int
    utd: int
    heldout_every: int
    epsilon: float
    selection: str
    tolerance: int
    max_transitions_per_batch: int
    env_steps: int
    def __init__(self, env: _Optional[str] = ..., observation: _Optional[_Union[BoxSpec, _Mapping]] = ..., action: _Optional[_Union[BoxSpec, _Mapping]] = ..., agents: _Optional[_Iterable[_Union[AgentSpec, _Mapping]]] = ..., seed: _Optional[int] = ..., steps: _Optional[int] = ..., warmup: _Optional[int] = ..., utd: _Optional[int] = ..., heldout_every: _Optional[int] = ..., epsilon: _Optional[float] = ..., selection: _Optional[str] = ..., tolerance: _Optional[int] = ..., max_transitions_per_batch: _Optional[int] = ..., env_steps: _Optional[int] = ...) -> None: ...

class BeginEpisodeRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Episode(_message.Message):
    __slots__ = ("episode_id", "split", "reset_seed")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SPLIT_FIELD_NUMBER: _ClassVar[int]
    RESET_SEED_FIELD_NUMBER: _ClassVar[int]
    episode_id: int
    split: Split
    reset_seed: int
    def __init__(self, episode_id: _Optional[int] = ..., split: _Optional[_Union[Split, str]] = ..., reset_seed: _Optional[int] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("episode_id", "step", "observation", "evaluation", "agent")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    EVALUATION_FIELD_NUMBER: _ClassVar[int]
    AGENT_FIELD_NUMBER: _ClassVar[int]
    episode_id: int
    step: int
    observation: Tensor
    evaluation: bool
    agent: str
    def __init__(self, episode_id: _Optional[int] = ..., step: _Optional[int] = ..., observation: _Optional[_Union[Tensor, _Mapping]] = ..., evaluation: _Optional[bool] = ..., agent: _Optional[str] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("action", "agent", "agent_index", "split", "random", "env_steps")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    AGENT_FIELD_NUMBER: _ClassVar[int]
    AGENT_INDEX_FIELD_NUMBER: _ClassVar[int]
    SPLIT_FIELD_NUMBER: _ClassVar[int]
    RANDOM_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    action: Tensor
    agent: str
    agent_index: int
    split: Split
    random: bool
    env_steps: int
    def __init__(self, action: _Optional[_Union[Tensor, _Mapping]] = ..., agent: _Optional[str] = ..., agent_index: _Optional[int] = ..., split: _Optional[_Union[Split, str]] = ..., random: _Optional[bool] = ..., env_steps: _Optional[int] = ...) -> None: ...

class Transition(_message.Message):
    __slots__ = ("episode_id", "step", "observation", "action", "reward", "next_observation", "terminated", "truncated")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    episode_id: int
    step: int
    observation: Tensor
    action: Tensor
    reward: float
    next_observation: Tensor
    terminated: bool
    truncated: bool
    def __init__(self, episode_id: _Optional[int] = ..., step: _Optional[int] = ..., observation: _Optional[_Union[Tensor, _Mapping]] = ..., action: _Optional[_Union[Tensor, _Mapping]] = ..., reward: _Optional[float] = ..., next_observation: _Optional[_Union[Tensor, _Mapping]] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ...) -> None: ...

class TransitionBatch(_message.Message):
    __slots__ = ("transitions",)
    TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    transitions: _containers.RepeatedCompositeFieldContainer[Transition]
    def __init__(self, transitions: _Optional[_Iterable[_Union[Transition, _Mapping]]] = ...) -> None: ...

class TransitionAck(_message.Message):
    __slots__ = ("accepted", "env_steps", "train_transitions", "heldout_transitions")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    TRAIN_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    env_steps: int
    train_transitions: int
    heldout_transitions: int
    def __init__(self, accepted: _Optional[int] = ..., env_steps: _Optional[int] = ..., train_transitions: _Optional[int] = ..., heldout_transitions: _Optional[int] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class AgentStatus(_message.Message):
    __slots__ = ("name", "valid_td", "updates", "selected_frac", "greedy")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VALID_TD_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    SELECTED_FRAC_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    name: str
    valid_td: float
    updates: int
    selected_frac: float
    greedy: bool
    def __init__(self, name: _Optional[str] = ..., valid_td: _Optional[float] = ..., updates: _Optional[int] = ..., selected_frac: _Optional[float] = ..., greedy: _Optional[bool] = ...) -> None: ...

class LearnerHealth(_message.Message):
    __slots__ = ("alive", "updates_due", "min_updates", "pending_steps", "error")
    ALIVE_FIELD_NUMBER: _ClassVar[int]
    UPDATES_DUE_FIELD_NUMBER: _ClassVar[int]
    MIN_UPDATES_FIELD_NUMBER: _ClassVar[int]
    PENDING_STEPS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    alive: bool
    updates_due: int
    min_updates: int
    pending_steps: int
    error: str
    def __init__(self, alive: _Optional[bool] = ..., updates_due: _Optional[int] = ..., min_updates: _Optional[int] = ..., pending_steps: _Optional[int] = ..., error: _Optional[str] = ...) -> None: ...

class StatusResponse(_message.Message):
    __slots__ = ("env_steps", "train_transitions", "heldout_transitions", "train_episodes", "heldout_episodes", "greedy_agent", "agents", "learner", "done", "open_episodes", "last_eval_return", "run_dir", "act_requests", "act_batches")
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    TRAIN_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    TRAIN_EPISODES_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_EPISODES_FIELD_NUMBER: _ClassVar[int]
    GREEDY_AGENT_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    LEARNER_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    OPEN_EPISODES_FIELD_NUMBER: _ClassVar[int]
    LAST_EVAL_RETURN_FIELD_NUMBER: _ClassVar[int]
    RUN_DIR_FIELD_NUMBER: _ClassVar[int]
    ACT_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    ACT_BATCHES_FIELD_NUMBER: _ClassVar[int]
    env_steps: int
    train_transitions: int
    heldout_transitions: int
    train_episodes: int
    heldout_episodes: int
    greedy_agent: str
    agents: _containers.RepeatedCompositeFieldContainer[AgentStatus]
    learner: LearnerHealth
    done: bool
    open_episodes: int
    last_eval_return: float
    run_dir: str
    act_requests: int
    act_batches: int
    def __init__(self, env_steps: _Optional[int] = ..., train_transitions: _Optional[int] = ..., heldout_transitions: _Optional[int] = ..., train_episodes: _Optional[int] = ..., heldout_episodes: _Optional[int] = ..., greedy_agent: _Optional[str] = ..., agents: _Optional[_Iterable[_Union[AgentStatus, _Mapping]]] = ..., learner: _Optional[_Union[LearnerHealth, _Mapping]] = ..., done: _Optional[bool] = ..., open_episodes: _Optional[int] = ..., last_eval_return: _Optional[float] = ..., run_dir: _Optional[str] = ..., act_requests: _Optional[int] = ..., act_batches: _Optional[int] = ...) -> None: ...

class CheckpointRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CheckpointResponse(_message.Message):
    __slots__ = ("path", "env_steps")
    PATH_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    path: str
    env_steps: int
    def __init__(self, path: _Optional[str] = ..., env_steps: _Optional[int] = ...) -> None: ...

class StopRequest(_message.Message):
    __slots__ = ("skip_checkpoint",)
    SKIP_CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    skip_checkpoint: bool
    def __init__(self, skip_checkpoint: _Optional[bool] = ...) -> None: ...

class StopResponse(_message.Message):
    __slots__ = ("checkpoint_path", "env_steps")
    CHECKPOINT_PATH_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    checkpoint_path: str
    env_steps: int
    def __init__(self, checkpoint_path: _Optional[str] = ..., env_steps: _Optional[int] = ...) -> None: ...
