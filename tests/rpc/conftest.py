"""Fixtures: a real avtd.v1 server on a free loopback port, over a real SerialRunner's components."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

import pytest
import torch
from rpc_helpers import small_config

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig
from avtd_dist.rpc.bridge import Bridge
from avtd_dist.rpc.client import Client
from avtd_dist.rpc.security import Security
from avtd_dist.rpc.server import Running, build_server, shutdown
from avtd_dist.runners.serial import SerialRunner

torch.set_num_threads(1)


@dataclasses.dataclass
class Served:
    running: Running
    bridge: Bridge
    target: str

    def client(self, **kw: object) -> Client:
        return Client(self.target, timeout=kw.pop("timeout", 10.0), **kw)  # type: ignore[arg-type]


@pytest.fixture
def serve(tmp_path) -> Iterator[Callable[..., Served]]:  # noqa: ANN001
    """serve(config=None, security=None, **build_kw) → a running server; all are shut down after the test."""
    started: list[Served] = []

    def start(config: ExperimentConfig | None = None, security: Security | None = None, tolerance: int = 0,
              **kw: object) -> Served:
        cfg = config or small_config(str(tmp_path / f"run{len(started)}"))
        path = rundir.create(cfg)
        bridge = Bridge(SerialRunner(cfg, path), tolerance=tolerance)
        sec = security or Security(bind="127.0.0.1:0")
        running = build_server(bridge, sec, **kw)  # type: ignore[arg-type]
        served = Served(running, bridge, f"{'localhost' if sec.tls_cert else '127.0.0.1'}:{running.port}")
        started.append(served)
        return served

    yield start
    for s in started:
        if not s.bridge.stopping:
            s.bridge.stop(checkpoint=False)
        shutdown(s.running, grace=0.5)
