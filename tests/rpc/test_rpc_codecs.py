"""Tensor codecs: round trips in every payload form, and refusals that name the field."""

from __future__ import annotations

import numpy as np
import pytest

from avtd_dist.rpc import codecs
from avtd_dist.rpc.codecs import BadMessage
from avtd_dist.rpc.gen import avtd_pb2 as pb


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
@pytest.mark.parametrize("packed", [True, False])
def test_round_trip(dtype, packed):
    a = (np.arange(12).reshape(3, 4) - 5).astype(dtype)
    t = codecs.encode(a, packed=packed)
    assert t.WhichOneof("payload") == ("raw" if not packed else {np.float32: "floats", np.float64: "doubles",
                                                                   np.int64: "int64s"}[dtype])
    out = codecs.decode(pb.Tensor.FromString(t.SerializeToString()), "x")
    assert out.dtype == a.dtype and out.shape == (3, 4)
    np.testing.assert_array_equal(out, a)


def tensor(**kw) -> pb.Tensor:  # noqa: ANN003
    return pb.Tensor(**kw)


@pytest.mark.parametrize("t, field, words", [
    (tensor(dtype=0, shape=[3], floats=pb.FloatArray(values=[1, 2, 3])), "obs.dtype", "DTYPE_UNSPECIFIED"),
    (tensor(dtype=1, shape=[3]), "obs.payload", "empty"),
    (tensor(dtype=1, shape=[3], doubles=pb.DoubleArray(values=[1, 2, 3])), "obs.payload", "floats"),
    (tensor(dtype=1, shape=[4], floats=pb.FloatArray(values=[1, 2, 3])), "obs.floats", "needs 4"),
    (tensor(dtype=1, shape=[3], raw=b"\0" * 11), "obs.raw", "needs 12"),
    (tensor(dtype=1, shape=[-1], floats=pb.FloatArray(values=[])), "obs.shape", "≥ 0"),
    (tensor(dtype=1, shape=[1 << 40, 1 << 40], floats=pb.FloatArray(values=[])), "obs.shape", "more than"),
])
def test_malformed_tensors_name_the_field(t, field, words):
    with pytest.raises(BadMessage, match=words) as e:
        codecs.decode(t, "obs")
    assert e.value.field == field


def test_vectors_must_have_the_shape_be_finite_and_in_bounds():
    good = codecs.decode_vector(codecs.encode(np.array([0.5, -1.0], np.float64)), "action", 2, bound=1.0)
    assert good.dtype == np.float32 and good.tolist() == [0.5, -1.0]
    cases = [
        (codecs.encode(np.zeros(3, np.float32)), "action.shape"),
        (codecs.encode(np.zeros((1, 2), np.float32)), "action.shape"),
        (codecs.encode(np.array([np.nan, 0], np.float32)), "action"),
        (codecs.encode(np.array([0, np.inf], np.float32)), "action"),
        (codecs.encode(np.array([1e300, 0], np.float64)), "action"),  # Overflows float32.
        (codecs.encode(np.array([1.5, 0], np.float32)), "action"),
        (codecs.encode(np.array([1, 0], np.int64)), "action.dtype"),
    ]
    for t, field in cases:
        with pytest.raises(BadMessage) as e:
            codecs.decode_vector(t, "action", 2, bound=1.0)
        assert e.value.field == field, (t, str(e.value))
