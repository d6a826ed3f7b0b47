"""End to end: `avtd-dist serve` and the example client, two processes over loopback, learn Pendulum-v1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rpc_helpers import ROOT

UTD, WARMUP, STEPS, EVERY = 2, 500, 2_500, 500


@pytest.mark.slow
def test_external_pendulum_learns_with_local_update_counts(tmp_path):
    run, port_file = tmp_path / "run", tmp_path / "port"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("AVTD_TOKEN", None)
    server = subprocess.Popen(
        [str(bin_dir / "avtd-dist"), "serve", "--bind", "127.0.0.1:0", "--port-file", str(port_file),
         "--preset", "demo", "--agents", "ln", "droq0.01", "--steps", str(STEPS), "--warmup", str(WARMUP),
         "--utd", str(UTD), "--eval-every", str(EVERY), "--eval-episodes", "3", "--torch-threads", "1",
         "--sac.hidden-dims", "128", "128",
         "--run-dir", str(run)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert server.poll() is None, server.stderr.read() if server.stderr else ""
            assert time.monotonic() < deadline, "server did not start"
            time.sleep(0.1)
        port = port_file.read_text().strip()
        client = subprocess.run([sys.executable, str(ROOT / "examples" / "pendulum_client.py"), "--target",
                                 f"127.0.0.1:{port}", "--stop"], env=env, capture_output=True, text=True, timeout=900)
        assert client.returncode == 0, client.stderr[-2000:]
        result = json.loads(client.stdout.strip().splitlines()[-1])
        assert server.wait(timeout=60) == 0
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert result["steps"] == STEPS and result["checkpoint"].endswith("state.pt")
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == list(range(EVERY, STEPS + 1, EVERY))
    last = records[-1]
    # Local mode's rate limit: UTD × (train transitions − warm-up) updates for every agent.
    for name, agent in last["agents"].items():
        assert agent["updates"] == UTD * (last["train_transitions"] - WARMUP), name
    assert last["heldout_transitions"] > 0 and last["greedy_agent"] in ("ln", "droq0.01")
    returns = [r["eval_return"] for r in records]
    print("eval returns:", returns)
    assert max(returns[-2:]) > returns[0] + 300, returns


def _serve(args: list[str], port_file: Path, env: dict) -> tuple[subprocess.Popen, str]:
    server = subprocess.Popen([str(Path(sys.executable).parent / "avtd-dist"), "serve", "--bind", "127.0.0.1:0",
                               "--port-file", str(port_file), *args], env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not port_file.exists():
        assert server.poll() is None, server.stderr.read() if server.stderr else ""
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    return server, port_file.read_text().strip()


@pytest.mark.slow
def test_serve_stop_and_resume_continue_the_run(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "AVTD_TOKEN"}
    run = tmp_path / "run"
    client = [sys.executable, str(ROOT / "examples" / "pendulum_client.py"), "--stop"]
    fields = ["--preset", "demo", "--agents", "ln", "--steps", "500", "--warmup", "100", "--eval-every", "250",
              "--eval-episodes", "1", "--sac.hidden-dims", "32", "32", "--torch-threads", "1", "--run-dir", str(run)]
    outputs = []
    for i, args in enumerate([fields, ["--resume", str(run)]]):
        server, port = _serve(args, tmp_path / f"port{i}", env)
        try:
            limit = ["--max-steps", "300"] if i == 0 else []
            done = subprocess.run([*client, "--target", f"127.0.0.1:{port}", *limit], env=env, capture_output=True,
                                  text=True, timeout=300)
            assert done.returncode == 0, done.stderr[-2000:]
            outputs.append(json.loads(done.stdout.strip().splitlines()[-1]))
            assert server.wait(timeout=60) == 0
        finally:
            if server.poll() is None:
                server.kill()
                server.wait()
    # The first server stopped mid-episode at 300 steps; the resumed one abandons that episode and goes on.
    assert outputs[0]["env_steps"] == 300 and outputs[1]["steps"] == 200 and outputs[1]["env_steps"] == 500
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [250, 500]
    last = records[-1]
    assert last["agents"]["ln"]["updates"] == UTD * (last["train_transitions"] - 100)
