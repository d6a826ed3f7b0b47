"""Edges an outside client finds: deep shapes, long echoed strings, a TLS key that is not the cert's,
and the open-episode limit (refused, never evicting a live episode)."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from rpc_helpers import small_config

from avtd_dist.config import ConfigError
from avtd_dist.rpc import codecs
from avtd_dist.rpc.bridge import Bridge
from avtd_dist.rpc.codecs import BadMessage
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.security import Security

OBS = np.array([1.0, 0.0, 0.5], np.float32)


def test_a_tensor_of_too_many_dimensions_is_invalid_by_name():
    t = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[1] * 65, floats=pb.FloatArray(values=[0.0]))
    with pytest.raises(BadMessage, match=r"^observation.shape: has 65 dimensions, more than 32"):
        codecs.decode(t, "observation")


def test_deep_shapes_and_long_agent_names_over_the_wire(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run")))
    with served.client() as c:
        ep = c.begin_episode().episode_id
        deep = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[1] * 65, floats=pb.FloatArray(values=[0.0]))
        with pytest.raises(grpc.RpcError) as e:
            c.stub.Act(pb.ActRequest(episode_id=ep, step=0, observation=deep), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "observation.shape" in e.value.details()
        name = "x" * 20_000  # Quoted in full, it would overflow the client's metadata limit.
        with pytest.raises(grpc.RpcError) as e:
            c.act_eval(OBS, agent=name)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "(20000 characters)" in e.value.details() and len(e.value.details()) < 400
        assert c.act_eval(OBS).shape == (1,)  # Still serving.


def test_a_tls_key_that_is_not_the_certificates_is_named(tmp_path):
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    def pair(d):  # noqa: ANN001, ANN202
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
        now = datetime.datetime.now(datetime.UTC)
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
                .serial_number(1).not_valid_before(now).not_valid_after(now + datetime.timedelta(days=1))
                .sign(key, hashes.SHA256()))
        d.mkdir()
        (d / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (d / "key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()))
        return str(d / "cert.pem"), str(d / "key.pem")

    cert_a, _ = pair(tmp_path / "a")
    _, key_b = pair(tmp_path / "b")
    with pytest.raises(ConfigError, match="^tls_key: .* are not a certificate and its private key"):
        Security("127.0.0.1:0", cert_a, key_b, None, False).check()


def test_the_open_episode_limit_refuses_and_never_evicts_a_live_episode(serve, tmp_path):
    served = serve(small_config(str(tmp_path / "run")))
    served.bridge.max_open_episodes = 3
    with served.client() as c:
        live = [c.begin_episode().episode_id for _ in range(3)]
        with pytest.raises(grpc.RpcError) as e:
            c.begin_episode()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_open_episodes" in e.value.details()
        a, _ = c.act(live[0], 0, OBS)  # Every live episode is still open.
        assert a.shape == (1,) and set(served.bridge.episodes) == set(live)
        served.bridge.episode_idle_s = 0.0  # Now they all count as abandoned: the oldest makes room.
        fresh = c.begin_episode().episode_id
        assert live[0] not in served.bridge.episodes and fresh in served.bridge.episodes


def test_bridge_default_limit_is_a_flag():
    import inspect

    from avtd_dist.rpc import server

    assert inspect.signature(Bridge).parameters["max_open_episodes"].default == 256
    assert "--max-open-episodes" in server._parser().format_help()
