"""Fixtures of the observability tests: a real Prometheus server on loopback and one short real run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
import torch
from observability_support import AGENTS, STEPS, LiveRun, Prometheus, binary, free_port, start_prometheus


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # Two cores for the whole team.


@pytest.fixture(scope="session")
def prometheus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Prometheus | None]:
    """A Prometheus on 127.0.0.1 scraping `target_port` every second; None where it is not installed (off CI)."""
    if binary("prometheus") is None:
        yield None
        return
    server = start_prometheus(tmp_path_factory.mktemp("prometheus"), free_port())
    try:
        yield server
    finally:
        server.process.terminate()
        try:
            server.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()


@pytest.fixture(scope="session")
def live_run(tmp_path_factory: pytest.TempPathFactory, prometheus: Prometheus | None) -> LiveRun:
    """The short run, exporting on the port the session's Prometheus scrapes."""
    metrics_port = prometheus.target_port if prometheus is not None else free_port()
    run_dir = tmp_path_factory.mktemp("live") / "run"
    # Episodes are 200 steps: T, H, T (heldout_every 1), so validation TD exists from step 300 on.
    # UTD 4 keeps the endpoint up for several of Prometheus' 1 s scrapes: a run that ends within one
    # interval is never scraped, and then close() has no scraper to wait for.
    argv = ["train", "--env", "Pendulum-v1", "--agents", *AGENTS, "--steps", str(STEPS), "--warmup", "100",
            "--utd", "4", "--eval-every", "100", "--eval-episodes", "1", "--mc-trajectories", "1",
            "--avtd.heldout-every", "1",
            "--avtd.validate-every", "50", "--sac.hidden-dims", "32", "32", "--sac.batch-size", "64",
            "--torch-threads", "1", "--checkpoint-every", "0", "--no-progress", "--run-dir", str(run_dir),
            "--service.metrics-port", str(metrics_port)]
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "avtd_dist.cli", *argv], capture_output=True, text=True,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return LiveRun(run_dir, records, prometheus, metrics_port, time.monotonic() - started)
