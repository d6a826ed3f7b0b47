"""`avtd-dist bench act`: Act throughput and latency over loopback with 1, 8, 32 concurrent clients.

The server runs as its own process (`avtd-dist serve`), as it would in production, so clients and
server do not share one interpreter lock. Each client has its own channel and calls Act in
evaluation mode (the selected agent's deterministic action: the policy-serving path) back to back
for a fixed time. Concurrent calls meet in the server's batching queue and share one forward pass.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avtd-dist bench act", description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--seconds", type=float, default=5.0, help="measured time per client count")
    p.add_argument("--warmup-seconds", type=float, default=1.0)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--agents", nargs="+", default=["ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01"])
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--act-max-batch", type=int, default=64)
    p.add_argument("--act-max-wait-ms", type=float, default=2.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    p.add_argument("--json", default=None, help="also write the results here")
    return p


def _start_server(args: argparse.Namespace, work: Path) -> tuple[subprocess.Popen, int]:
    port_file = work / "port"
    cmd = [sys.executable, "-m", "avtd_dist.cli", "serve", "--bind", "127.0.0.1:0", "--port-file", str(port_file),
           "--act-max-batch", str(args.act_max_batch), "--act-max-wait-ms", str(args.act_max_wait_ms),
           "--env", args.env, "--agents", *args.agents, "--sac.hidden-dims", *map(str, args.hidden),
           "--device", args.device, "--torch-threads", str(args.threads), "--steps", "1000000",
           "--checkpoint-every", "0", "--run-dir", str(work / "run")]
    env = {k: v for k, v in os.environ.items() if k != "AVTD_TOKEN"}
    server = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not port_file.exists():
        if server.poll() is not None:
            raise RuntimeError(f"server exited: {server.stderr.read() if server.stderr else ''}")
        if time.monotonic() > deadline:
            server.kill()
            raise RuntimeError("server did not start in 120 s")
        time.sleep(0.1)
    return server, int(port_file.read_text())


def _load(target: str, clients: int, seconds: float, warmup: float, obs_dim: int) -> dict:
    from avtd_dist.rpc.client import Client

    conns = [Client(target, timeout=10) for _ in range(clients)]
    for c in conns:
        c.wait_ready()
    latencies: list[list[float]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    window: dict[str, float] = {}
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(64, obs_dim)).astype(np.float32)

    def run(i: int) -> None:
        barrier.wait()
        k = i
        while (now := time.perf_counter()) < window["end"]:
            obs = observations[k % len(observations)]
            k += 1
            t0 = time.perf_counter()
            conns[i].act_eval(obs)
            if now >= window["start"]:
                latencies[i].append(time.perf_counter() - t0)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    window["start"] = time.perf_counter() + warmup
    window["end"] = window["start"] + seconds
    before = conns[0].status()
    barrier.wait()
    for t in threads:
        t.join()
    after = conns[0].status()
    for c in conns:
        c.close()
    lat = np.concatenate([np.asarray(x) for x in latencies]) * 1e3
    batches = max(1, after.act_batches - before.act_batches)
    return {"clients": clients, "requests": int(lat.size), "throughput": lat.size / seconds,
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "mean_batch": (after.act_requests - before.act_requests) / batches}


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    from avtd_dist.config import UsageError
    from avtd_dist.envs import env_dims, make_env

    if any(c < 1 for c in args.clients) or args.seconds <= 0:
        raise UsageError("--clients must be ≥ 1 and --seconds > 0")
    env = make_env(args.env)
    obs_dim, _ = env_dims(env)
    env.close()
    with tempfile.TemporaryDirectory(prefix="avtd-bench-act-") as tmp:
        server, port = _start_server(args, Path(tmp))
        try:
            rows = [_load(f"127.0.0.1:{port}", c, args.seconds, args.warmup_seconds, obs_dim) for c in args.clients]
        finally:
            from avtd_dist.rpc.client import Client

            try:
                with Client(f"127.0.0.1:{port}", timeout=30) as c:
                    c.stop(skip_checkpoint=True)
                server.wait(timeout=30)
            except Exception:  # noqa: BLE001 - the server is killed below in any case
                pass
            if server.poll() is None:
                server.kill()
                server.wait()
    print(f"Act over loopback: {args.env}, {len(args.agents)} agents, hidden {args.hidden}, device {args.device}, "
          f"max batch {args.act_max_batch}, max wait {args.act_max_wait_ms} ms, {args.seconds:g} s per row")
    print(f"{'clients':>8} {'req/s':>10} {'p50 ms':>8} {'p99 ms':>8} {'mean batch':>11}")
    for r in rows:
        print(f"{r['clients']:>8} {r['throughput']:>10.0f} {r['p50_ms']:>8.2f} {r['p99_ms']:>8.2f} "
              f"{r['mean_batch']:>11.1f}")
    by = {r["clients"]: r for r in rows}
    summary: dict = {"rows": rows}
    if 1 in by and max(by) > 1:
        top = max(by)
        summary[f"ratio_{top}_vs_1"] = by[top]["throughput"] / by[1]["throughput"]
        print(f"throughput {top} vs 1 clients: {summary[f'ratio_{top}_vs_1']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
