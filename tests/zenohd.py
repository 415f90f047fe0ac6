"""The real zenoh router, zenohd, as a subprocess: for the tests (``conftest``'s ``zenohd``
fixture) and the benchmarks (``benchmarks/load.py --behind-zenohd``). No pytest here."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ZENOHD_VERSION = "1.10.2"  # the zenoh version of the eclipse-zenoh the project pins
DEPLOYED = Path(__file__).resolve().parents[1] / "deploy" / "zenohd.json5"  # the router of a pool, as deployed


# argv: a soft and a hard limit of open files (0: the hard limit as it is), then a command to exec with them
_WITH_OPEN_FILES = (
    "import os, resource, sys; hard = int(sys.argv[2]) or resource.getrlimit(resource.RLIMIT_NOFILE)[1]; "
    "resource.setrlimit(resource.RLIMIT_NOFILE, (int(sys.argv[1]) or hard, hard)); os.execv(sys.argv[3], sys.argv[3:])"
)


def with_open_files(soft: int, cmd: list[str], hard: int = 0) -> list[str]:
    """``cmd`` exec'd with a soft limit of open files of ``soft`` (0: the hard limit) and a hard
    limit of ``hard`` (0: as it is; only lower), by a Python process that sets them first;
    ``cmd[0]`` is a path."""
    return [sys.executable, "-c", _WITH_OPEN_FILES, str(soft), str(hard), *cmd]


def stop_process(proc: subprocess.Popen[bytes], within_s: float) -> None:
    """SIGTERM, then SIGKILL if it has not exited within ``within_s``; waits for it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(within_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def zenohd_binary() -> Path | None:
    """zenohd: ``$ZENOHD``, else on ``PATH``, else where ``cargo install`` puts it
    (``cargo install zenohd --version 1.10.2 --locked``; .ci/run does)."""
    for candidate in (os.environ.get("ZENOHD"), shutil.which("zenohd"), str(Path.home() / ".cargo" / "bin" / "zenohd")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return Path(candidate)
    return None


def zenohd_version(binary: Path) -> str:
    """What ``zenohd --version`` says (``zenohd v1.10.2 built with rustc ...``; its log lines left out)."""
    out = subprocess.run([str(binary), "--version"], capture_output=True, text=True, timeout=30, check=False).stdout
    return next((line.strip() for line in out.splitlines() if line.startswith("zenohd v")), out.strip())


class Zenohd:
    """A zenohd router serving deploy/zenohd.json5 on its own loopback port; ``stop`` and
    ``start`` again keep the port (a router that restarts)."""

    def __init__(self, binary: Path, tmp: Path, config: Path | None = None, port: int | None = None, listen: bool = True) -> None:
        """``config``: another config file; ``listen``: listen on ``tcp/127.0.0.1:port`` whatever
        the file says (False: the file listens on ``port`` on 127.0.0.1 itself)."""
        self.binary = binary
        if port is None:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind(("127.0.0.1", 0))
                port = int(s.getsockname()[1])
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.config = config or DEPLOYED
        self.args = ["--config", str(self.config)] + (["--listen", self.endpoint] if listen else [])
        self.log = tmp / f"zenohd-{self.port}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, within_s: float = 20.0) -> Zenohd:
        """Start it and wait until it accepts connections (``RuntimeError`` if it exits or has
        not within ``within_s``)."""
        with self.log.open("ab") as log:
            # zenohd does not raise its own soft limit of open files (a socket per session: with
            # 1,024 it accepted 1,003 sessions here); an operator sets it (deploy/zenohd.json5)
            self.proc = subprocess.Popen(with_open_files(0, [str(self.binary), *self.args]), stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "warn"})
        deadline = time.monotonic() + within_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"zenohd exited: {self.log.read_text(errors='replace')}")
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return self
            if time.monotonic() > deadline:
                raise RuntimeError(f"zenohd not listening on {self.endpoint} after {within_s:.0f} s")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, 10)
