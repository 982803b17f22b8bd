"""A local ``ganplan serve`` for the reliability benchmarks (fuzz, load, faults) and the tests, and process memory.

    with local_server(log_path, GANPLAN_WORKERS="2") as srv:   # srv.url, srv.pid, srv.proc, srv.log()
        ...
    peak_rss_mib(srv.pid)         # the HTTP process's peak resident set (VmHWM), MiB
    worker_pids(srv.pid)          # its planning worker processes

The server gets an installed camera (the training camera at 640x480) unless ``GANPLAN_CAMERA`` is
given, and runs in its own session, so stopping it ends only what it spawned.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]


class ServerError(RuntimeError):
    """The local server did not start or become ready."""


@dataclass
class LocalServer:
    url: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self, tail: int | None = None) -> str:
        """The server's output so far (the last ``tail`` characters)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return text if tail is None else text[-tail:]

    def worker_pids(self) -> list[int]:
        return worker_pids(self.pid)

    def log_records(self) -> list[dict]:
        out = []
        for line in self.log().splitlines():
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    out.append(json.loads(line))
        return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_camera() -> str:
    from service.camera import DEFAULT_CAMERA

    return json.dumps(DEFAULT_CAMERA.to_dict())


def start_server(log_path: Path, port: int | None = None, **env: str) -> LocalServer:
    """Spawn ``python -m service.cli serve`` on ``port`` (default: a free loopback port), not waiting for readiness."""
    port = port or free_port()
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    full = {**os.environ, "PYTHONPATH": path, "GANPLAN_HOST": "127.0.0.1", "GANPLAN_PORT": str(port),
            "GANPLAN_LOG_LEVEL": "info", "GANPLAN_CAMERA": default_camera(), **env}
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env=full, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    return LocalServer(f"http://127.0.0.1:{port}", proc, log_path)


def wait_ready(server: LocalServer, timeout: float = 300.0, workers: int | None = None) -> float:
    """Seconds until /readyz is 200 (with ``workers`` ready, when given); ServerError if it never is."""
    import httpx

    t0 = time.monotonic()
    with httpx.Client(base_url=server.url, timeout=2) as http:
        while True:
            if server.proc.poll() is not None:
                raise ServerError(f"server exited with {server.proc.returncode}: {server.log()[-600:]}")
            if time.monotonic() - t0 > timeout:
                raise ServerError(f"server not ready after {timeout:.0f} s: {server.log()[-600:]}")
            with contextlib.suppress(httpx.HTTPError, ValueError):
                r = http.get("/readyz")
                if r.status_code == 200 and (workers is None or r.json().get("workers_ready") == workers):
                    return time.monotonic() - t0
            time.sleep(0.05)


def stop_server(server: LocalServer, timeout: float = 40.0) -> None:
    """SIGTERM, then SIGKILL whatever is left of the server's own session."""
    proc = server.proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


@contextlib.contextmanager
def local_server(log_path: Path, ready_timeout: float = 300.0, **env: str) -> Iterator[LocalServer]:
    server = start_server(log_path, **env)
    try:
        wait_ready(server, ready_timeout)
        yield server
    finally:
        stop_server(server)


def _status_field(pid: int, field: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])  # kB
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_rss_mib(pid: int) -> float | None:
    """Peak resident set size (VmHWM) of one process, MiB."""
    kb = _status_field(pid, "VmHWM")
    return None if kb is None else kb / 1024.0


def rss_mib(pid: int) -> float | None:
    kb = _status_field(pid, "VmRSS")
    return None if kb is None else kb / 1024.0


def worker_pids(server_pid: int) -> list[int]:
    """The server's planning workers (spawned children running multiprocessing's spawn_main)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == server_pid and b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            pids.append(int(entry.name))
    return sorted(pids)


def metric_counts(url: str, name: str) -> dict[tuple[tuple[str, str], ...], float]:
    """One counter of /metrics as {labels: value}."""
    import httpx

    out: dict[tuple[tuple[str, str], ...], float] = {}
    text = httpx.get(url + "/metrics", timeout=10).text
    for line in text.splitlines():
        if not line.startswith(name + "{"):
            continue
        labels_txt, value = line[len(name) + 1:].rsplit("} ", 1)
        labels = tuple(tuple(p.split("=", 1)) for p in labels_txt.split('",') if p)
        labels = tuple((k, v.strip('"')) for k, v in labels)
        out[labels] = float(value)
    return out


def status_counts(url: str, route: str = "/v1/plan") -> dict[str, int]:
    """HTTP statuses the server has answered on ``route`` (from ganplan_http_requests_total)."""
    counts: dict[str, int] = {}
    for labels, value in metric_counts(url, "ganplan_http_requests_total").items():
        d = dict(labels)
        if route is None or d.get("route") == route:
            counts[d["status"]] = counts.get(d["status"], 0) + int(value)
    return counts
