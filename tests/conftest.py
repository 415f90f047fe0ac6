"""Fixtures: free loopback ports, the real service as a subprocess, real client sessions."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from schemas.codec import decode_map
from tests.zenohd import ZENOHD_VERSION, Zenohd, stop_process, with_open_files, zenohd_binary, zenohd_version

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def readme_blocks(lang: str, after: str | None = None) -> list[str]:
    """The README's fenced ``lang`` code blocks in order, from the heading ``after`` on when given."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    if after is not None:
        text = text.split(after, 1)[1]
    return [b.split("```", 1)[0] for b in text.split(f"```{lang}")[1:]]


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the numba kernels once (on a fresh machine that takes ≈15 s); the compiled code is
    cached beside the sources, so every service subprocess of the run loads it at once."""
    from service.bus import _warm_up_kernels

    _warm_up_kernels()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout_s: float = 10.0, interval_s: float = 0.02, what: str = "condition") -> Any:
    """Poll ``predicate`` until it returns something truthy; fail the test after the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def wait_listening(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> str:
    """The first stderr line of an ``imu-aligner wait`` started with text pipes: the one that
    says its subscriptions are declared (so what is published from now on reaches it)."""
    assert proc.stderr is not None
    ready = select.select([proc.stderr], [], [], timeout_s)[0]
    assert ready, f"imu-aligner wait said nothing on stderr in {timeout_s} s"
    line = proc.stderr.readline()
    assert line.startswith("imu-aligner wait: listening for "), line
    return line


def client_config(endpoint: str) -> zenoh.Config:
    """Client-mode config, multicast scouting off, connected to ``endpoint`` only."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return cfg


class ServiceProcess:
    """``imu-aligner serve`` in a subprocess on its own port and store."""

    def __init__(self, tmp: Path, store: Path | None = None, extra: list[str] | None = None, behind: str | None = None) -> None:
        """``behind``: the endpoint of a router the aligner is a client of, as
        deploy/zenoh-client.json5 has it; it listens on nothing of its own then, and
        ``endpoint`` (what clients connect to) is the router's."""
        self.tmp = tmp
        self.port = free_port()
        self.endpoint = behind or f"tcp/127.0.0.1:{self.port}"
        self.store = store or (tmp / "calibrations.sqlite3")
        self.log = tmp / f"serve-{self.port}.log"
        self.behind = behind
        self.extra = extra or []
        if behind is not None:
            self.extra = ["--zenoh-config", str(ROOT / "deploy" / "zenoh-client.json5"), "--connect", behind, *self.extra]
        self.extra_listen = behind is None  # False: the aligner listens on nothing of its own (client mode)
        self.proc: subprocess.Popen[bytes] | None = None
        self.open_files: tuple[int, int] | None = None  # (soft, hard) limits of open files to start the aligner with (0: as they are)
        self._again = (tmp, store, extra, behind)

    def again(self) -> ServiceProcess:
        """A new process with the same store, options and router (for a restart; not started)."""
        return ServiceProcess(*self._again)

    def start(self) -> ServiceProcess:
        listen = ["--listen", self.endpoint] if self.extra_listen else []
        cmd = [sys.executable, "-m", "service.cli", "serve", *listen, "--store", str(self.store), "--instance", "test", *self.extra]
        self._log_file = self.log.open("ab")
        if self.open_files is not None:
            cmd = with_open_files(self.open_files[0], cmd, hard=self.open_files[1])
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log_file, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wait_for(lambda: "started" in self.log.read_text(errors="replace") or self.proc.poll() is not None, 20, what="service start")  # type: ignore[union-attr]
        if self.proc.poll() is not None:
            raise AssertionError(f"service exited: {self.log.read_text()}")
        return self

    def kill9(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        stop_process(self.proc, 15)
        self._log_file.close()
        return self.proc.returncode

    def output(self) -> str:
        return self.log.read_text(errors="replace")


@pytest.fixture(scope="session")
def zenohd_path() -> Path:
    """zenohd of ``ZENOHD_VERSION``, looked up once a run; the tests that need it are skipped,
    saying why, when there is none."""
    binary = zenohd_binary()
    if binary is None:
        pytest.skip(f"zenohd not found ($ZENOHD, PATH, ~/.cargo/bin): cargo install zenohd --version {ZENOHD_VERSION} --locked")
    version = zenohd_version(binary)
    if ZENOHD_VERSION not in version:
        pytest.skip(f"{binary} is {version!r}, not zenohd {ZENOHD_VERSION}")
    return binary


@pytest.fixture
def zenohd(zenohd_path: Path, tmp_path: Path) -> Iterator[Zenohd]:
    """A running zenohd (skipped when there is none); stopped in ``finally``."""
    router = Zenohd(zenohd_path, tmp_path).start()
    try:
        yield router
    finally:
        router.stop()


@pytest.fixture
def service(tmp_path: Path) -> Iterator[ServiceProcess]:
    """A running aligner subprocess; stopped in ``finally``."""
    svc = ServiceProcess(tmp_path).start()
    try:
        yield svc
    finally:
        svc.stop()


@pytest.fixture
def client(service: ServiceProcess) -> Iterator[zenoh.Session]:
    """A client session connected to the service."""
    session = zenoh.open(client_config(service.endpoint))
    try:
        yield session
    finally:
        session.close()


def get_replies(session: zenoh.Session, selector: str, payload: bytes | None = None, timeout_s: float = 10.0) -> list[tuple[str, bool, dict[str, Any]]]:
    """All replies of a query: (key, ok, decoded map)."""
    out = []
    for reply in session.get(selector, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), True, decode_map(reply.ok.payload.to_bytes())))
        elif reply.err is not None:
            out.append(("", False, decode_map(reply.err.payload.to_bytes())))
    return out


class Collector:
    """Subscriber that keeps every message per key; the callback only stores the bytes (a
    subscriber that decodes in its callback is slow enough to make zenoh drop under a flood),
    ``messages`` decodes them when asked."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._decoded: dict[str, list[dict[str, Any]]] = {}
        self._pending: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes())
        with self._lock:
            self._pending.append(item)

    @property
    def messages(self) -> dict[str, list[dict[str, Any]]]:
        with self._lock:
            pending, self._pending = self._pending, []
        for key, payload in pending:
            self._decoded.setdefault(key, []).append(decode_map(payload))
        return self._decoded

    def rows(self, key: str) -> int:
        return sum(len(m["t"]) for m in self.messages.get(key, []))

    def close(self) -> None:
        self.sub.undeclare()
