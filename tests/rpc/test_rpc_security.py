"""Loopback by default; TLS + bearer token over loopback; refusal of an unprotected non-loopback bind."""

from __future__ import annotations

import datetime
import ipaddress

import grpc
import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from grpc_health.v1 import health_pb2, health_pb2_grpc

from avtd_dist import cli
from avtd_dist.config import ConfigError
from avtd_dist.rpc.client import Client
from avtd_dist.rpc.gen import avtd_pb2 as pb
from avtd_dist.rpc.security import Security
from avtd_dist.rpc.server import build_server

TOKEN = "s3cret-token-0123456789"


@pytest.fixture(scope="module")
def cert(tmp_path_factory):  # noqa: ANN001, ANN201
    """A self-signed certificate for localhost and 127.0.0.1: (cert path, key path, PEM bytes)."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.UTC)
    certificate = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                    x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
        .sign(key, hashes.SHA256()))
    d = tmp_path_factory.mktemp("tls")
    pem = certificate.public_bytes(serialization.Encoding.PEM)
    (d / "cert.pem").write_bytes(pem)
    (d / "key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                  serialization.NoEncryption()))
    return str(d / "cert.pem"), str(d / "key.pem"), pem


def code_of(call) -> grpc.StatusCode:  # noqa: ANN001
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code()


def test_tls_and_token_over_loopback(serve, cert):
    cert_path, key_path, pem = cert
    served = serve(security=Security(bind="127.0.0.1:0", tls_cert=cert_path, tls_key=key_path, token=TOKEN))
    with served.client(root_cert=pem, token=TOKEN) as ok:
        assert ok.spec().env == "Pendulum-v1"
        assert ok.status().env_steps == 0
        episode = ok.begin_episode()
        action, _ = ok.act(episode.episode_id, 0, np.zeros(3, np.float32))
        assert action.shape == (1,)
    with served.client(root_cert=pem) as anonymous:
        assert code_of(anonymous.status) == grpc.StatusCode.UNAUTHENTICATED
        assert code_of(lambda: anonymous.act_eval(np.zeros(3))) == grpc.StatusCode.UNAUTHENTICATED
        assert code_of(lambda: anonymous.send([pb.Transition()])) == grpc.StatusCode.UNAUTHENTICATED
        assert code_of(anonymous.stop) == grpc.StatusCode.UNAUTHENTICATED
        # The health service stays open to probes that carry no token.
        health = health_pb2_grpc.HealthStub(anonymous.channel)
        reply = health.Check(health_pb2.HealthCheckRequest(service="avtd.v1.Avtd"), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
    with served.client(root_cert=pem, token=TOKEN[:-1] + "x") as wrong:
        assert code_of(wrong.status) == grpc.StatusCode.UNAUTHENTICATED
    with Client(f"127.0.0.1:{served.running.port}", token=TOKEN, timeout=3) as plaintext:
        assert code_of(plaintext.status) == grpc.StatusCode.UNAVAILABLE  # No TLS handshake, no service.
    assert served.bridge.env_steps == 0 and served.bridge.runner.selector.counts.sum() == 1  # Only the good Act.


def test_token_without_tls_on_loopback(serve):
    served = serve(security=Security(bind="127.0.0.1:0", token=TOKEN))
    with served.client(token=TOKEN) as ok, served.client() as anonymous:
        assert ok.status().env_steps == 0
        assert code_of(anonymous.spec) == grpc.StatusCode.UNAUTHENTICATED


@pytest.mark.parametrize("host", ["0.0.0.0", "[::]", "192.0.2.7", "example.org"])
def test_non_loopback_bind_refuses_without_tls_and_token(host, cert):
    cert_path, key_path, _ = cert
    with pytest.raises(ConfigError, match="not a loopback address") as e:
        Security(bind=f"{host}:0").check()
    assert e.value.field == "bind"
    for partial in (Security(bind=f"{host}:0", token=TOKEN),
                    Security(bind=f"{host}:0", tls_cert=cert_path, tls_key=key_path)):
        with pytest.raises(ConfigError, match="not a loopback address"):
            partial.check()
    # Both configured: allowed (checked only; the test never listens beyond loopback).
    Security(bind=f"{host}:0", tls_cert=cert_path, tls_key=key_path, token=TOKEN).check()


def test_insecure_flag_allows_with_a_warning(capsys):
    Security(bind="0.0.0.0:0", insecure=True).check()
    assert "WARNING" in capsys.readouterr().err


def test_build_server_refuses_before_listening(serve):
    served = serve()  # A bridge to hand over; the refused server never gets a port.
    with pytest.raises(ConfigError, match="bind"):
        build_server(served.bridge, Security(bind="0.0.0.0:0"))


def test_cli_serve_refuses_before_creating_the_run(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("AVTD_TOKEN", raising=False)
    run = tmp_path / "run"
    assert cli.main(["serve", "--bind", "0.0.0.0:50999", "--run-dir", str(run)]) == 2
    assert "bind: 0.0.0.0 is not a loopback address" in capsys.readouterr().err
    assert not run.exists()
    token_file = tmp_path / "token"
    token_file.write_text("short\n")
    assert cli.main(["serve", "--token-file", str(token_file), "--run-dir", str(run)]) == 2
    assert "token: must be at least 16" in capsys.readouterr().err
    assert cli.main(["serve", "--tls-cert", str(token_file), "--run-dir", str(run)]) == 2
    assert "tls_cert" in capsys.readouterr().err
    assert cli.main(["serve", "--bind", "nonsense", "--run-dir", str(run)]) == 2
    assert cli.main(["serve", "--backend", "ray", "--run-dir", str(run)]) == 2
    assert "backend: serve runs its learners in-process" in capsys.readouterr().err
    assert not run.exists()
