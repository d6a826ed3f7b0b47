"""A real Ray head node for tests, on 127.0.0.1 with its own temp dir and ports, and a stop that touches only it.

`ray stop` would stop every Ray instance on the machine (other runs, other users' sessions);
`stop_head` ends just the processes of this head: those naming its temp dir or GCS port, and
all their descendants.
"""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def head_command(ray: str, temp_dir: Path, ports: list[int], num_cpus: int = 2) -> list[str]:
    """`ray start --head` on loopback with the job API (dashboard) and every port chosen here (7 ports)."""
    gcs, dash, client, agent, agent_grpc, env_agent, metrics = ports
    return [ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={gcs}", f"--temp-dir={temp_dir}",
            "--include-dashboard=true", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
            f"--ray-client-server-port={client}", f"--dashboard-agent-listen-port={agent}",
            f"--dashboard-agent-grpc-port={agent_grpc}", f"--runtime-env-agent-port={env_agent}",
            f"--metrics-export-port={metrics}", f"--num-cpus={num_cpus}", "--object-store-memory=200000000",
            "--disable-usage-stats"]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            tree.setdefault(ppid, []).append(int(entry.name))
    return tree


def head_processes(temp_dir: Path, gcs_port: int) -> set[int]:
    """Processes of this head: the daemons naming its temp dir or GCS address, and all their descendants."""
    marks = (str(temp_dir), f":{gcs_port} ", f":{gcs_port}\0")
    roots = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and int(p.name) != os.getpid()
             and any(m in _cmdline(int(p.name)) + " " for m in marks)]
    tree, out, todo = _children(), set(), list(roots)
    while todo:
        pid = todo.pop()
        if pid not in out:
            out.add(pid)
            todo.extend(tree.get(pid, []))
    return out


def stop_head(temp_dir: Path, gcs_port: int, grace_s: float = 10.0) -> set[int]:
    """SIGTERM, then SIGKILL after `grace_s`, every process of this head; returns the pids that were found."""
    pids = head_processes(temp_dir, gcs_port)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in pids):
            time.sleep(0.2)
    return pids
