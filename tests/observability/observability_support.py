"""Helpers of the observability tests: Prometheus binaries, a Prometheus server, the live-run record."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
AGENTS = ("ln", "wd0.01", "droq0.01")
STEPS = 600


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def binary(name: str) -> str | None:
    """The path of a Prometheus tool; None (skip) off CI, a test failure on CI (CI installs it)."""
    path = shutil.which(name)
    if path is None and os.environ.get("CI", "").lower() not in ("", "0", "false"):
        pytest.fail(f"{name} not found but CI is set: CI must `apt-get install -y prometheus`")
    return path


def require(name: str) -> str:
    path = binary(name)
    if path is None:
        pytest.skip(f"{name} is not installed (apt-get install -y prometheus); CI is unset, so skipping")
    return path


@dataclass
class Prometheus:
    """A Prometheus server of this test session."""

    url: str
    process: subprocess.Popen
    log: Path
    target_port: int
    """The port it scrapes (job avtd): the live run serves its metrics there."""

    def api(self, path: str, **params: str) -> dict:
        query = urllib.parse.urlencode(params)
        try:
            with urllib.request.urlopen(f"{self.url}/api/v1/{path}?{query}", timeout=10) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:  # 400 for a bad expression: the body says why.
            return json.loads(e.read())

    def query(self, expr: str, at: float | None = None) -> list[dict]:
        params = {"query": expr} if at is None else {"query": expr, "time": f"{at:.3f}"}
        answer = self.api("query", **params)
        assert answer["status"] == "success", (expr, answer)
        return answer["data"]["result"]


def start_prometheus(tmp: Path, target_port: int) -> Prometheus:
    exe = binary("prometheus")
    assert exe is not None
    port = free_port()
    config = tmp / "prometheus.yml"
    # Scrape every second, and load the project's rules so the server proves they evaluate.
    config.write_text(
        "global: {scrape_interval: 1s, evaluation_interval: 1s}\n"
        f"rule_files: ['{DEPLOY / 'prometheus' / 'avtd.rules.yml'}']\n"
        "scrape_configs:\n"
        f"  - {{job_name: avtd, static_configs: [{{targets: ['127.0.0.1:{target_port}']}}]}}\n")
    log = tmp / "prometheus.log"
    process = subprocess.Popen(
        [exe, f"--config.file={config}", f"--storage.tsdb.path={tmp / 'data'}",
         f"--web.listen-address=127.0.0.1:{port}"],
        stdout=log.open("w"), stderr=subprocess.STDOUT)
    server = Prometheus(f"http://127.0.0.1:{port}", process, log, target_port)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"prometheus exited with {process.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"{server.url}/-/ready", timeout=2) as r:
                if r.status == 200:
                    return server
        except OSError:
            time.sleep(0.2)
    process.kill()
    raise RuntimeError(f"prometheus not ready in 60 s:\n{log.read_text()[-3000:]}")


@dataclass
class LiveRun:
    """One short serial run of `avtd-dist train` exporting to the session's Prometheus (if installed)."""

    run_dir: Path
    records: list[dict]
    prometheus: Prometheus | None
    metrics_port: int
    cli_seconds: float
