"""`avtd-dist serve`: the experiment's replay, learners and selector behind the avtd.v1 gRPC API."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from avtd_dist.config import ConfigError, UsageError, check_environment, parse_args
from avtd_dist.rpc.bridge import Bridge
from avtd_dist.rpc.security import Security, read_token, split_address
from avtd_dist.rpc.servicer import AvtdServicer, register

SERVICE_NAME = "avtd.v1.Avtd"
DEFAULT_MAX_MESSAGE_BYTES = 4 << 20  # gRPC's own default; a 1024-transition batch of Humanoid fits.


@dataclasses.dataclass
class Running:
    server: grpc.Server
    port: int
    servicer: AvtdServicer
    health: health.HealthServicer


@dataclasses.dataclass
class Listening:
    """A gRPC server bound to its port, not yet serving (listen's result, build_server's input)."""

    server: grpc.Server
    port: int


def listen(security: Security, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, workers: int = 128) -> Listening:
    """Binds the server's port (security.check() first: an unsafe bind never listens).

    Raises ConfigError('bind', …), one line naming the address, if the port is taken or the host is
    not this machine's. gRPC's SO_REUSEPORT is off: with it, a second server would share a port in
    use by another avtd-dist serve, and each client would reach one of the two at random.
    """
    security.check()
    host, port = split_address(security.bind)
    address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:  # A plain bind first, for the OS's reason (gRPC's own failure is a RuntimeError and a log line).
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # As gRPC: TIME_WAIT is no conflict.
            probe.bind((host, port))
    except OSError as e:
        raise ConfigError("bind", f"cannot listen on {address}: {e.strerror or e}") from None
    options = [("grpc.max_receive_message_length", max_message_bytes),
               ("grpc.max_send_message_length", max_message_bytes), ("grpc.so_reuseport", 0)]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="avtd-rpc"),
                         interceptors=security.interceptors(), options=options, maximum_concurrent_rpcs=4 * workers)
    creds = security.credentials()
    try:
        bound = server.add_secure_port(address, creds) if creds is not None else server.add_insecure_port(address)
    except RuntimeError:  # Taken between the probe and now.
        bound = 0
    if bound == 0:
        raise ConfigError("bind", f"cannot listen on {address}: the port is in use")
    return Listening(server, bound)


def build_server(bridge: Bridge, security: Security, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 max_transitions_per_batch: int = 1024, workers: int = 128,
                 on_stop: Callable[[], None] | None = None, listening: Listening | None = None) -> Running:
    """Starts the gRPC server on `listening` (by default, listen(security, max_message_bytes, workers) now;
    a server already bound keeps the message limit and pool it was bound with).

    The thread pool must exceed the number of concurrent Act callers, or callers queue in gRPC
    instead of in the batcher and batches stay small.
    """
    listening = listening or listen(security, max_message_bytes, workers)
    server = listening.server
    servicer = AvtdServicer(bridge, max_transitions_per_batch, on_stop)
    register(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    server.start()
    return Running(server, listening.port, servicer, health_servicer)


def shutdown(running: Running, grace: float = 2.0) -> None:
    running.health.enter_graceful_shutdown()
    running.server.stop(grace).wait()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avtd-dist serve", description=(
        "Serve an experiment to an external environment over gRPC (avtd.v1). Other options are the "
        "experiment's fields, as for `avtd-dist train` (--preset, --env, --agents, --utd, --steps, ...)."))
    p.add_argument("--bind", default="127.0.0.1:50051", help="HOST:PORT (port 0: any free port)")
    p.add_argument("--tls-cert", default=None, help="PEM certificate chain")
    p.add_argument("--tls-key", default=None, help="PEM private key")
    p.add_argument("--token-file", default=None, help="file holding the bearer token (or set AVTD_TOKEN)")
    p.add_argument("--insecure", action="store_true", help="allow a non-loopback bind without TLS and token")
    p.add_argument("--max-message-bytes", type=int, default=DEFAULT_MAX_MESSAGE_BYTES)
    p.add_argument("--max-transitions-per-batch", type=int, default=1024)
    p.add_argument("--max-open-episodes", type=int, default=256,
                   help="episodes begun and not ended at once; beyond it BeginEpisode gets RESOURCE_EXHAUSTED")
    p.add_argument("--episode-idle-s", type=float, default=600.0,
                   help="an open episode without a call this long is abandoned: its slot may be reused")
    p.add_argument("--act-max-batch", type=int, default=64, help="Act requests per policy forward pass")
    p.add_argument("--act-max-wait-ms", type=float, default=2.0, help="how long a batch waits to fill")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run directory's last checkpoint")
    p.add_argument("--port-file", default=None, help="write the bound port here once listening")
    p.add_argument("--exit-when-done", action="store_true", help="stop once the step budget is spent")
    return p


def main(argv: Sequence[str]) -> int:
    from avtd_dist import rundir
    from avtd_dist.runners.serial import SerialRunner

    args, rest = _parser().parse_known_args(list(argv))
    for name in ("max_message_bytes", "max_transitions_per_batch", "act_max_batch", "max_open_episodes"):
        if getattr(args, name) < 1:
            raise ConfigError(name, f"must be ≥ 1; got {getattr(args, name)}")
    if args.act_max_wait_ms < 0:
        raise ConfigError("act_max_wait_ms", f"must be ≥ 0; got {args.act_max_wait_ms}")
    security = Security(args.bind, args.tls_cert, args.tls_key, read_token(args.token_file, dict(os.environ)),
                        args.insecure)
    if args.resume:
        if rest:
            raise UsageError(f"--resume takes no experiment fields; got {' '.join(rest)}")
        config = rundir.open_existing(args.resume)
    else:
        config, _ = parse_args(rest, prog="avtd-dist serve")
        check_environment(config)
        if config.backend != "serial":
            # The bridge drives in-process learners; the Ray service's actors are not behind it yet.
            raise ConfigError("backend", f"serve runs its learners in-process (serial); got {config.backend!r}")
    listening = listen(security, args.max_message_bytes)  # Before the run directory: a taken port is a usage error.
    try:
        if args.resume:
            path = Path(args.resume)
        else:
            path = rundir.create(config)
            config = dataclasses.replace(config, run_dir=str(path))
        runner = SerialRunner(dataclasses.replace(config, progress=False), path)
        if args.resume and not runner.load_checkpoint():
            raise ConfigError("resume", f"{path} has no checkpoint")
        exporter = None
        if config.service.metrics_port is not None:  # Prometheus gauges per evaluation.
            from avtd_dist import telemetry

            exporter = telemetry.attach(runner.log, config)
    except BaseException:
        listening.server.stop(None)
        raise
    bridge = Bridge(runner, tolerance=config.service.tolerance, max_batch=args.act_max_batch,
                    max_wait_s=args.act_max_wait_ms / 1000, max_open_episodes=args.max_open_episodes,
                    episode_idle_s=args.episode_idle_s)
    stop = threading.Event()
    running = build_server(bridge, security, max_transitions_per_batch=args.max_transitions_per_batch,
                           on_stop=stop.set, listening=listening)
    host, _ = split_address(args.bind)
    print(f"avtd-dist: serving avtd.v1 on {host}:{running.port} (run directory {path})", file=sys.stderr, flush=True)
    if exporter is not None:
        print(f"metrics: http://{config.service.metrics_host}:{exporter.port}/metrics", file=sys.stderr, flush=True)
    if args.port_file:
        Path(args.port_file).write_text(f"{running.port}\n")
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):
        if bridge.error is not None:  # Probes see that the learners stopped; Status says why.
            running.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.NOT_SERVING)
        if args.exit_when_done and bridge.status()["done"]:
            break
    if not bridge.stopping:
        bridge.stop(checkpoint=True)
    shutdown(running)
    if exporter is not None:
        exporter.close()
    status = bridge.status()
    print(json.dumps({"run_dir": str(path), "env_steps": status["env_steps"], "greedy_agent": status["greedy_agent"],
                      "eval_return": runner.last_eval.get("eval_return")}))
    return 0
