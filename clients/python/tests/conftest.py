"""Fixtures: real ``r3dcgi serve`` daemons on free loopback ports, each with a token and a
temporary data directory, stopped at the end of the session.

The binary is ``$R3DCGI_BIN``, else ``target/release/r3dcgi`` or ``target/debug/r3dcgi`` at the
repository root (the newer of the two when both exist).
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

import r3dcgi

REPO_ROOT = Path(__file__).resolve().parents[3]
START_DEADLINE_S = 30.0
STOP_DEADLINE_S = 15.0
# Every run in the tests is small; this bounds each wait so a hung daemon fails the test.
RUN_DEADLINE_S = 120.0


def daemon_binary() -> Path:
    """The r3dcgi binary under test."""
    given = os.environ.get("R3DCGI_BIN")
    if given:
        path = Path(given)
        if not path.is_file():
            pytest.exit(f"R3DCGI_BIN={given} is not a file", returncode=2)
        return path
    candidates = [
        REPO_ROOT / "target" / profile / "r3dcgi"
        for profile in ("release", "debug")
        if (REPO_ROOT / "target" / profile / "r3dcgi").is_file()
    ]
    if not candidates:
        pytest.exit(
            "no r3dcgi binary: build one (cargo build --bin r3dcgi) or set R3DCGI_BIN",
            returncode=2,
        )
    return max(candidates, key=lambda p: p.stat().st_mtime)


def free_port() -> int:
    """A loopback port the kernel just handed out (free, barring a race)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def new_token() -> str:
    # The daemon wants at least 20 characters of at least 3 kinds: hex gives digits and lower
    # case letters, the suffix adds punctuation and upper case.
    return secrets.token_hex(16) + "-Ab"


@dataclass
class Daemon:
    """A running daemon."""

    url: str
    token: str
    data_dir: Path
    log: Path
    process: subprocess.Popen[bytes]

    def client(self, token: str | None = None) -> r3dcgi.Client:
        """A client with this daemon's token (or the one given)."""
        return r3dcgi.Client(self.url, token=self.token if token is None else token)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


CONFIG = """
# Small limits, so that a test can ask for more than the daemon allows.
[laser]
max_pulses_per_pattern = 1000

[limits]
max_patterns_per_run = 200000
max_bins = 4096

# The tests' runs are a few MB; the default reserve (256 MiB) would make them depend on how
# full the machine's disk is.
[storage]
reserve_bytes = 16777216
"""


def start_daemon(tmp: Path, timing: str, data_files: dict[str, bytes] | None = None) -> Daemon:
    """Starts ``r3dcgi serve --backend sim`` and waits (bounded) until it answers its health.

    ``data_files`` are written into the data directory first (a test's starting state)."""
    binary = daemon_binary()
    port = free_port()
    token = new_token()
    data_dir = tmp / "data"
    data_dir.mkdir()
    for name, content in (data_files or {}).items():
        (data_dir / name).write_bytes(content)
    config = tmp / "r3dcgi.toml"
    config.write_text(CONFIG)
    log = tmp / "daemon.log"
    env = dict(os.environ, R3DCGI_TOKEN=token)
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [
                str(binary),
                "serve",
                "--config",
                str(config),
                "--backend",
                "sim",
                "--sim-timing",
                timing,
                "--bind",
                f"127.0.0.1:{port}",
                "--data-dir",
                str(data_dir),
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
        )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + START_DEADLINE_S
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"r3dcgi serve exited ({process.returncode}):\n{log.read_text()}")
        try:
            if httpx.get(f"{url}/v1/health", timeout=1.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            process.kill()
            raise RuntimeError(f"r3dcgi serve did not answer in {START_DEADLINE_S} s")
        time.sleep(0.05)
    return Daemon(url, token, data_dir, log, process)


def stop_daemon(daemon: Daemon) -> None:
    """SIGTERM (the daemon makes the rig safe and exits), SIGKILL after the deadline."""
    if daemon.process.poll() is None:
        daemon.process.send_signal(signal.SIGTERM)
        try:
            daemon.process.wait(timeout=STOP_DEADLINE_S)
        except subprocess.TimeoutExpired:
            daemon.process.kill()
            daemon.process.wait(timeout=STOP_DEADLINE_S)


@pytest.fixture(scope="session")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    """A daemon whose simulated devices run as fast as the CPU allows."""
    d = start_daemon(tmp_path_factory.mktemp("fast"), "fast")
    yield d
    stop_daemon(d)


@pytest.fixture(scope="session")
def slow_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    """A daemon whose simulated devices take the real devices' time: runs last long enough to
    be cancelled, to be busy, and to stream events over seconds."""
    d = start_daemon(tmp_path_factory.mktemp("slow"), "realistic")
    yield d
    stop_daemon(d)


def wait_until_running(run: r3dcgi.Run, timeout: float = RUN_DEADLINE_S) -> None:
    """Waits (bounded) until a run has stored its first pattern."""
    deadline = time.monotonic() + timeout
    while run.refresh().progress.done == 0 and not run.ended:
        if time.monotonic() > deadline:
            raise TimeoutError(f"run {run.id} did not start in {timeout} s")
        time.sleep(0.05)


def settle(client: r3dcgi.Client) -> None:
    """Waits (bounded) until no run of the daemon is active, cancelling what is."""
    for state in ("queued", "running"):
        for run in client.runs(state=state):
            try:
                run.cancel()
            except r3dcgi.RunFinishedError:
                pass
            run.wait(timeout=RUN_DEADLINE_S, progress=False)


@pytest.fixture
def client(daemon: Daemon) -> Iterator[r3dcgi.Client]:
    """A client of the fast daemon, with nothing running before and after the test."""
    with daemon.client() as c:
        settle(c)
        yield c
        settle(c)


@pytest.fixture
def slow_client(slow_daemon: Daemon) -> Iterator[r3dcgi.Client]:
    """A client of the slow daemon, with nothing running before and after the test."""
    with slow_daemon.client() as c:
        settle(c)
        yield c
        settle(c)


class CuttingProxy:
    """A loopback TCP proxy in front of a daemon that cuts its first connection after the
    daemon has sent ``cut_after`` SSE events on it, the way a dropped network link would.

    It records the request head of every connection, so a test can see what the client sent
    when it came back (``Last-Event-ID``).
    """

    def __init__(self, upstream_port: int, cut_after: int) -> None:
        self.upstream_port = upstream_port
        self.cut_after = cut_after
        self.requests: list[bytes] = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._server.getsockname()[1])
        self._connections = 0
        self._lock = threading.Lock()
        self._closed = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def close(self) -> None:
        self._closed.set()
        self._server.close()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                downstream, _ = self._server.accept()
            except OSError:
                return
            with self._lock:
                first = self._connections == 0
                self._connections += 1
            threading.Thread(target=self._serve, args=(downstream, first), daemon=True).start()

    def _serve(self, downstream: socket.socket, cut: bool) -> None:
        upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=30)
        downstream.settimeout(30)
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = downstream.recv(65536)
            if not chunk:
                break
            head += chunk
        with self._lock:
            self.requests.append(head)
        upstream.sendall(head)
        threading.Thread(target=self._pump, args=(downstream, upstream), daemon=True).start()
        sent = b""
        try:
            while True:
                chunk = upstream.recv(65536)
                if not chunk:
                    break
                if cut:
                    sent += chunk
                    body = sent.partition(b"\r\n\r\n")[2]
                    if body.count(b"\n\n") >= self.cut_after:
                        # Forward up to the end of the event that reached the count, then drop.
                        events = body.split(b"\n\n")
                        keep = b"\n\n".join(events[: self.cut_after]) + b"\n\n"
                        already = len(sent) - len(chunk)
                        boundary = len(sent) - len(body) + len(keep)
                        downstream.sendall(sent[already:boundary])
                        break
                downstream.sendall(chunk)
        except OSError:
            pass
        finally:
            for s in (downstream, upstream):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    @staticmethod
    def _pump(source: socket.socket, sink: socket.socket) -> None:
        try:
            while True:
                chunk = source.recv(65536)
                if not chunk:
                    return
                sink.sendall(chunk)
        except OSError:
            return
