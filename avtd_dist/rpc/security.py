"""Who may talk to the server: loopback by default; TLS and a bearer token before anything wider."""

from __future__ import annotations

import dataclasses
import hmac
import ipaddress
import sys
from pathlib import Path

import grpc

from avtd_dist.config import ConfigError

# Probes (load balancers, Kubernetes) call the health service without credentials; it reveals only
# SERVING / NOT_SERVING, so it stays open. Every avtd.v1 method needs the token when one is set.
OPEN_METHODS = ("/grpc.health.v1.Health/",)


def split_address(bind: str) -> tuple[str, int]:
    """'host:port' (IPv6 as '[::1]:port') → (host, port); ConfigError('bind', …) if malformed."""
    host, sep, port = bind.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError("bind", f"must be HOST:PORT (port 0 picks a free one); got {bind!r}")
    return host.strip("[]"), int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # A name other than localhost may resolve anywhere.


@dataclasses.dataclass(frozen=True)
class Security:
    """The server's transport and authentication settings.

    Args:
        bind: HOST:PORT to listen on; 127.0.0.1 unless TLS and a token are set (or insecure).
        tls_cert, tls_key: PEM files; both or neither.
        token: the bearer token every avtd.v1 call must carry (`authorization: Bearer <token>`).
        insecure: allow a non-loopback bind without TLS or token (prints a warning).
    """

    bind: str = "127.0.0.1:50051"
    tls_cert: str | None = None
    tls_key: str | None = None
    token: str | None = None
    insecure: bool = False

    def check(self) -> None:
        """Refuses, before any server starts, a setting that would expose the API unprotected."""
        host, _ = split_address(self.bind)
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("tls_cert", "--tls-cert and --tls-key go together")
        for name in ("tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ConfigError(name, f"{path} is not a file")
        if self.tls_cert is not None and self.tls_key is not None:
            import ssl

            try:  # The pair is checked here: gRPC's own failure would read as "the port is in use".
                ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(self.tls_cert, self.tls_key)
            except ssl.SSLError as e:
                raise ConfigError("tls_key", f"{self.tls_key} and --tls-cert {self.tls_cert} are not a certificate "
                                             f"and its private key: {e.reason or e}") from None
        if self.token is not None and len(self.token) < 16:
            raise ConfigError("token", "must be at least 16 characters")
        if not is_loopback(host):
            protected = self.tls_cert is not None and self.token is not None
            if not protected and not self.insecure:
                raise ConfigError("bind", f"{host} is not a loopback address: serving beyond this machine needs "
                                          "--tls-cert, --tls-key and a token (--token-file or AVTD_TOKEN), "
                                          "or --insecure")
            if not protected:
                print(f"avtd-dist: WARNING: serving on {host} without TLS and a bearer token (--insecure): "
                      "anyone who can reach this port can feed data to and stop the service", file=sys.stderr)

    def credentials(self) -> grpc.ServerCredentials | None:
        if self.tls_cert is None or self.tls_key is None:
            return None
        return grpc.ssl_server_credentials([(Path(self.tls_key).read_bytes(), Path(self.tls_cert).read_bytes())])

    def interceptors(self) -> list[grpc.ServerInterceptor]:
        return [] if self.token is None else [TokenInterceptor(self.token)]


class TokenInterceptor(grpc.ServerInterceptor):
    """UNAUTHENTICATED for every call (outside OPEN_METHODS) without `authorization: Bearer <token>`."""

    def __init__(self, token: str) -> None:
        self._expected = f"Bearer {token}".encode()

        def deny(request: object, context: grpc.ServicerContext) -> None:
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "authorization: missing or wrong bearer token")

        self._deny_unary = grpc.unary_unary_rpc_method_handler(deny)
        self._deny_stream = grpc.stream_stream_rpc_method_handler(lambda it, ctx: deny(None, ctx))

    def intercept_service(self, continuation, handler_call_details):  # noqa: ANN001, ANN201
        method = handler_call_details.method
        if method.startswith(OPEN_METHODS):
            return continuation(handler_call_details)
        sent = [v for k, v in handler_call_details.invocation_metadata or () if k == "authorization"]
        if len(sent) == 1 and hmac.compare_digest(str(sent[0]).encode(), self._expected):
            return continuation(handler_call_details)
        return self._deny_stream if method.endswith("/SendTransitions") else self._deny_unary


def read_token(token_file: str | None, environ: dict[str, str]) -> str | None:
    """The token from --token-file (first line) or the AVTD_TOKEN variable; never from argv (ps shows it)."""
    if token_file is not None:
        path = Path(token_file)
        if not path.is_file():
            raise ConfigError("token_file", f"{token_file} is not a file")
        return path.read_text().strip() or None
    return environ.get("AVTD_TOKEN") or None
