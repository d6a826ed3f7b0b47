"""Tensors on the wire: numpy arrays ⇄ avtd.v1.Tensor (dtype + shape + packed payload), validated."""

from __future__ import annotations

import numpy as np

from avtd_dist.rpc.gen import avtd_pb2 as pb

_NUMPY: dict[int, np.dtype] = {pb.DTYPE_FLOAT32: np.dtype("<f4"), pb.DTYPE_FLOAT64: np.dtype("<f8"),
                               pb.DTYPE_INT64: np.dtype("<i8")}
_PACKED = {pb.DTYPE_FLOAT32: "floats", pb.DTYPE_FLOAT64: "doubles", pb.DTYPE_INT64: "int64s"}
MAX_ELEMENTS = 1 << 20  # No observation or action of a control task comes near this.


class BadMessage(ValueError):
    """A request field that is not allowed: gRPC INVALID_ARGUMENT, with the field named."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def dtype_name(dtype: int) -> str:
    return pb.DType.Name(dtype) if dtype in pb.DType.values() else str(dtype)


def encode(array: np.ndarray, packed: bool = True) -> pb.Tensor:
    """A float32 / float64 / int64 array as a Tensor (packed repeated field, or raw bytes)."""
    a = np.asarray(array)
    kinds = {np.dtype(np.float32): pb.DTYPE_FLOAT32, np.dtype(np.float64): pb.DTYPE_FLOAT64,
             np.dtype(np.int64): pb.DTYPE_INT64}
    if a.dtype not in kinds:
        raise BadMessage("tensor.dtype", f"cannot encode {a.dtype}; use float32, float64 or int64")
    dtype = kinds[a.dtype]
    t = pb.Tensor(dtype=dtype, shape=list(a.shape))
    if packed:
        getattr(t, _PACKED[dtype]).values.extend(a.reshape(-1).tolist())
    else:
        t.raw = np.ascontiguousarray(a, _NUMPY[dtype]).tobytes()
    return t


MAX_DIMS = 32  # numpy's own limit is 64; no tensor of the API has more than 2.
ECHO_CHARS = 64  # A client's string quoted back in an error is cut to this many characters.


def echo(text: str) -> str:
    """`text` as an error message quotes it: repr'd, and cut so a long one cannot overflow the client's
    metadata limit (gRPC sends the message as a header)."""
    if len(text) <= ECHO_CHARS:
        return repr(text)
    return f"{text[:ECHO_CHARS]!r}… ({len(text)} characters)"


def decode(t: pb.Tensor, field: str) -> np.ndarray:
    """The array a Tensor holds; BadMessage naming `field` if dtype, shape and payload disagree."""
    if t.dtype not in _NUMPY:
        raise BadMessage(f"{field}.dtype",
                         f"must be DTYPE_FLOAT32, DTYPE_FLOAT64 or DTYPE_INT64; got {dtype_name(t.dtype)}")
    if len(t.shape) > MAX_DIMS:
        raise BadMessage(f"{field}.shape", f"has {len(t.shape)} dimensions, more than {MAX_DIMS}")
    shape = tuple(int(d) for d in t.shape)
    if any(d < 0 for d in shape):
        raise BadMessage(f"{field}.shape", f"dimensions must be ≥ 0; got {list(shape)}")
    count = int(np.prod(shape, dtype=np.float64))  # float: a product of huge dims must not wrap.
    if count > MAX_ELEMENTS:
        raise BadMessage(f"{field}.shape", f"{list(shape)} holds {count} elements, more than {MAX_ELEMENTS}")
    which = t.WhichOneof("payload")
    if which is None:
        raise BadMessage(f"{field}.payload", "is empty; set floats, doubles, int64s or raw")
    if which == "raw":
        itemsize = _NUMPY[t.dtype].itemsize
        if len(t.raw) != count * itemsize:
            raise BadMessage(f"{field}.raw", f"holds {len(t.raw)} bytes; shape {list(shape)} of "
                                             f"{dtype_name(t.dtype)} needs {count * itemsize}")
        return np.frombuffer(t.raw, _NUMPY[t.dtype]).reshape(shape)
    if which != _PACKED[t.dtype]:
        raise BadMessage(f"{field}.payload",
                         f"dtype {dtype_name(t.dtype)} needs the {_PACKED[t.dtype]} field; got {which}")
    values = getattr(t, which).values
    if len(values) != count:
        raise BadMessage(f"{field}.{which}", f"holds {len(values)} values; shape {list(shape)} needs {count}")
    return np.asarray(values, _NUMPY[t.dtype]).reshape(shape)


def decode_vector(t: pb.Tensor, field: str, dim: int, bound: float | None = None) -> np.ndarray:
    """A finite real vector of length `dim` as float32 (float64 input must fit float32).

    Args:
        bound: if set, every element must lie in [−bound, bound] (actions: 1).
    """
    if t.dtype == pb.DTYPE_INT64:
        raise BadMessage(f"{field}.dtype", "must be DTYPE_FLOAT32 or DTYPE_FLOAT64; got DTYPE_INT64")
    a = decode(t, field)
    if a.shape != (dim,):
        raise BadMessage(f"{field}.shape", f"must be [{dim}]; got {list(a.shape)}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = a.astype(np.float32)
    if not np.all(np.isfinite(out)):
        bad = int(np.flatnonzero(~np.isfinite(out))[0])
        raise BadMessage(field, f"element {bad} is {a[bad]!r}; values must be finite (in float32)")
    if bound is not None and np.any(np.abs(out) > bound):
        bad = int(np.flatnonzero(np.abs(out) > bound)[0])
        raise BadMessage(field, f"element {bad} is {out[bad]}; values must lie in [-{bound}, {bound}]")
    return out
