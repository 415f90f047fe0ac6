"""Memory of an aligner while devices come and go: forgetting silent devices bounds it.

    python benchmarks/forget_memory.py [--waves 6] [--devices 1000] [--forget-after-s 2]

Runs the aligner twice in a subprocess: with ``--forget-after-s`` and with 0 (never forget).
Each wave, ``--devices`` devices never seen before send one batch of 10 samples each and fall
silent (a building's phones, a shift later); after every wave the benchmark waits twice the
forgetting time and prints the aligner's resident memory and its ``devices`` count. Kept for
every forgotten device: its DeviceInfo and calibration when it had any (none here) and its gyro
bias once known (not yet, after one batch).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.load import _free_port, _settled_rss_kb, compile_kernels, open_client, serve_cmd, wait_status  # noqa: E402


def run(forget_after_s: float, waves: int, devices: int) -> list[tuple[int, int, int, float]]:
    """(wave, devices ever seen, devices the aligner holds, RSS MB) after each wave."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    tmp = tempfile.mkdtemp()
    proc = subprocess.Popen(serve_cmd(endpoint, f"{tmp}/c.sqlite3", "mem", "--forget-after-s", str(forget_after_s)), cwd=ROOT)
    rows = []
    try:
        session = open_client(endpoint, 60.0)
        wait_status(session, "mem")
        got: set[str] = set()
        sub = session.declare_subscriber("imu/*/attitude", lambda s: got.add(str(s.key_expr)))
        t = 0.01 * np.arange(1, 11)
        payload = msgpack.packb({"v": 1, "seq": 0, "t": t.tolist(), "acc": [[0.0, 0.0, 9.81]] * 10, "gyr": [[0.0, 0.0, 0.0]] * 10, "mag": [[20.0, 0.0, -40.0]] * 10})
        rows.append((0, 0, 0, _settled_rss_kb(proc.pid) / 1024))
        for w in range(1, waves + 1):
            for d in range(devices):
                session.put(f"imu/w{w}-d{d}/raw", payload, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 60
            while len(got) < w * devices and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(2.0 * forget_after_s if forget_after_s > 0 else 4.0)
            reply = next(iter(session.get("aligner/mem/status", timeout=5.0))).ok
            assert reply is not None, "the status query failed"
            status = msgpack.unpackb(reply.payload.to_bytes())
            rows.append((w, w * devices, int(status["devices"]), _settled_rss_kb(proc.pid) / 1024))
        sub.undeclare()
        session.close()
    finally:
        proc.terminate()
        proc.wait(20)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--waves", type=int, default=6)
    parser.add_argument("--devices", type=int, default=1000, help="new devices per wave")
    parser.add_argument("--forget-after-s", type=float, default=2.0)
    args = parser.parse_args()
    compile_kernels()
    results = {f"forget after {args.forget_after_s:g} s": run(args.forget_after_s, args.waves, args.devices), "never forget": run(0.0, args.waves, args.devices)}
    print(f"{args.devices} new devices per wave, one batch each, then silent; RSS after the wave has been silent for twice the forgetting time")
    print(f"{'aligner':22s} {'wave':>4s} {'ever seen':>9s} {'held':>6s} {'RSS MB':>8s} {'KB per device ever seen':>24s}")
    for name, rows in results.items():
        base = rows[0][3]
        for wave, ever, held, rss in rows:
            per = f"{(rss - base) * 1024 / ever:24.1f}" if ever else f"{'':24s}"
            print(f"{name:22s} {wave:4d} {ever:9d} {held:6d} {rss:8.1f} {per}")


if __name__ == "__main__":
    main()
