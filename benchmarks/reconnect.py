"""How soon a building's phones are back after their aligner restarts.

    python benchmarks/reconnect.py [--phones 1100] [--accept-pending 100 11000]

N phones, each a zenoh client session of its own (as phones are), connected to one aligner, the
router, put one batch every 0.5 s. After 5 s the aligner is killed (SIGKILL) and started again
1 s later on the same port with the same store. Every phone's session reconnects by itself, with
zenoh's back-off between attempts. Printed per run: how long after the new aligner started
every phone's session had a router again (``session.info.routers_zid()``), and how long until
every phone had been answered again (an AttitudeBatch seen by a watcher session, which
reconnects with them).

A run per ``--accept-pending`` value: the aligner's zenoh config then sets
``transport/unicast/accept_pending`` (the handshakes zenoh lets be in progress at once; zenoh's
default is 100, the aligner's own max_devices + 1,000) and leaves the rest to the aligner.
Without the option: one run with zenoh's 100 and one with the aligner's default.
"""

from __future__ import annotations

import argparse
import json
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.load import _config, _free_port, compile_kernels, open_client, serve_cmd, wait_status  # noqa: E402
from service.zenoh_config import DEFAULT_MAX_DEVICES, sessions_for  # noqa: E402


def run(phones: int, accept_pending: int | None) -> tuple[float, float, float]:
    """(s from the new aligner's start until every phone's session has a router again, s until
    every phone was answered again, s the new aligner took to start answering its status query)
    for one restart."""
    import zenoh

    tmp = Path(tempfile.mkdtemp())
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    extra: list[str] = []
    if accept_pending is not None:
        cfg_file = tmp / "zenoh.json5"
        transport = {"unicast": {"accept_pending": accept_pending}, "shared_memory": {"enabled": False}}  # shared memory off as in the embedded default: with it, 351 sessions from this host at most
        cfg_file.write_text(json.dumps({"mode": "router", "scouting": {"multicast": {"enabled": False}}, "transport": transport}), encoding="utf-8")
        extra = ["--zenoh-config", str(cfg_file)]

    def serve() -> subprocess.Popen[bytes]:
        return subprocess.Popen(serve_cmd(endpoint, tmp / "c.sqlite3", "reconnect", *extra), cwd=ROOT)

    proc = serve()
    watcher = open_client(endpoint, 30.0)
    wait_status(watcher, "reconnect", 30.0)
    answered: dict[str, float] = {}
    sub = watcher.declare_subscriber("imu/*/attitude", lambda s: answered.__setitem__(str(s.key_expr), time.monotonic()))
    sessions = [zenoh.open(_config("client", endpoint, listen=False)) for _ in range(phones)]
    keys = [f"imu/phone{i}/raw" for i in range(phones)]
    answers = [key[: -len("raw")] + "attitude" for key in keys]
    stop = threading.Event()

    def stream() -> None:  # every phone a batch every 0.5 s, as long as the run lasts
        seq = 0
        while not stop.is_set():
            t = 0.5 * seq
            batch = msgpack.packb({"v": 1, "seq": seq, "t": [t, t + 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2})
            for s, key in zip(sessions, keys, strict=True):
                s.put(key, batch)
            seq += 1
            stop.wait(0.5)

    streamer = threading.Thread(target=stream)
    streamer.start()
    try:
        time.sleep(5.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        time.sleep(1.0)
        proc = serve()
        started = time.monotonic()
        connected_s = answered_s = status_s = float("nan")
        while time.monotonic() - started < 120.0 and answered_s != answered_s:
            now = time.monotonic()
            if connected_s != connected_s and all(s.info.routers_zid() for s in sessions):
                connected_s = now - started
            if status_s != status_s and list(watcher.get("aligner/reconnect/status", timeout=0.2)):
                status_s = now - started
            if all(answered.get(key, 0.0) > started for key in answers):
                answered_s = now - started
            time.sleep(0.1)
        return connected_s, answered_s, status_s
    finally:
        stop.set()
        streamer.join()
        sub.undeclare()
        for s in sessions:
            s.close()
        watcher.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phones", type=int, default=1100, help="phones, each its own zenoh session (default 1100: more than zenoh's default of 1,000 sessions)")
    parser.add_argument("--accept-pending", type=int, nargs="*", help="a run per value of transport/unicast/accept_pending (default: zenoh's 100, then the aligner's own)")
    args = parser.parse_args()
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # a socket per phone's session
    compile_kernels()
    runs: list[int | None] = list(args.accept_pending) if args.accept_pending else [100, None]
    print(f"{args.phones} phones, each its own zenoh session, a batch every 0.5 s; the aligner killed (SIGKILL), started again 1 s later")
    print("accept_pending         every phone connected s   every phone answered s   aligner answering s")
    for value in runs:
        label = str(value) if value is not None else f"{sessions_for(DEFAULT_MAX_DEVICES)} (the aligner's)"
        connected_s, answered_s, status_s = run(args.phones, value)
        print(f"{label:<22} {connected_s:>24.2f} {answered_s:>24.2f} {status_s:>21.2f}", flush=True)


if __name__ == "__main__":
    main()
