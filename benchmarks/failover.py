"""Failover in an ``--shard auto`` pool: how long a failed member's devices go unanswered.

    python benchmarks/failover.py [--devices 40] [--rate 100] [--batch 10]

Two aligners with ``--shard auto`` and one store file (the second a router connected to the
first), real zenoh on loopback. D devices stream R Hz in batches of B (a client session on the
first aligner), paced in real time. After 3 s the second aligner is stopped: once by SIGTERM
(a clean stop, its liveliness token undeclared) and once by SIGKILL (the process gone, its
links closed by the operating system). For the devices the stopped member owned, it prints the
batches never answered and those answered twice (by ``seq``), and the longest time between two
AttitudeBatches of one device (the takeover gap; the batch period is B/R s), and how long after
the stop all of them are ``aligned`` again (0: none ever said anything else; the devices here
lie still). A clean stop says which devices it hands over, leaves the pool, answers for 0.2 s
more (``bus._HANDOVER_S``) and writes their states to the store; the new owner holds their
batches until then and goes on from those states. A killed member's devices start afresh on
the new owner (``initializing`` → ``aligned``). A machine that vanishes without its
links closing is noticed only after zenoh's lease (10 s by default) instead.
"""

from __future__ import annotations

import argparse
import itertools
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

from benchmarks.load import _free_port, compile_kernels, open_client, serve_cmd, wait_status  # noqa: E402
from service.bus import pool_owner  # noqa: E402


def _serve(endpoint: str, store: Path, instance: str, connect: str | None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(serve_cmd(endpoint, store, instance, "--shard", "auto", *(["--connect", connect] if connect else [])), cwd=ROOT)


def run(how: signal.Signals, devices: int, rate_hz: float, batch: int) -> tuple[int, int, int, float, float, float]:
    """(the stopped member's devices, their batches never answered, their batches answered
    twice, the longest gap between two of their AttitudeBatches s, the batch period s, the time
    from the stop until every one of them is ``aligned`` again s) for one stop by ``how``."""
    import zenoh

    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "shared.sqlite3"
        ep_a, ep_b = f"tcp/127.0.0.1:{_free_port()}", f"tcp/127.0.0.1:{_free_port()}"
        a = _serve(ep_a, store, "fo-a", None)
        b = None
        session = open_client(ep_a, 60.0)
        try:
            wait_status(session, "fo-a", 60.0)
            b = _serve(ep_b, store, "fo-b", ep_a)
            wait_status(session, "fo-b", 60.0)
            time.sleep(1.0)  # both members know each other
            names = [f"fo{i}" for i in range(devices)]
            theirs = [n for n in names if pool_owner(n, ("fo-a", "fo-b")) == "fo-b"]
            seen: dict[str, list[tuple[int, float]]] = {n: [] for n in theirs}
            unaligned: dict[str, float] = {}  # device → the last receipt of a status other than aligned
            lock = threading.Lock()

            def on_att(sample: zenoh.Sample) -> None:
                name = str(sample.key_expr).split("/")[1]
                if name in seen:
                    msg = msgpack.unpackb(sample.payload.to_bytes())
                    with lock:
                        now = time.monotonic()
                        seen[name].append((msg["seq"], now))
                        if msg["status"] != "aligned":
                            unaligned[name] = now

            sub = session.declare_subscriber("imu/*/attitude", on_att)
            period = batch / rate_hz
            t0 = time.monotonic()
            n_batches = int(8.0 / period)
            stopped_at = float("inf")
            for seq in range(n_batches):
                if seq * period >= 3.0 and b.poll() is None:
                    b.send_signal(how)
                    stopped_at = time.monotonic()
                ts = [(seq * batch + k) / rate_hz for k in range(batch)]
                msg = {"v": 1, "seq": seq, "t": ts, "acc": [[0.0, 0.0, 9.81]] * batch, "gyr": [[0.01, 0.0, 0.0]] * batch, "mag": [[20.0, 0.0, -40.0]] * batch, "frame": "FLU"}
                payload = msgpack.packb(msg)
                for name in names:
                    session.put(f"imu/{name}/raw", payload, congestion_control=zenoh.CongestionControl.BLOCK)
                pause = t0 + (seq + 1) * period - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
            time.sleep(1.0)
            sub.undeclare()
            # a device that restarted its filter (taken over from a killed member): aligned again
            # at its first aligned row after its last other one (the static stream aligns at once)
            realigned = 0.0
            for name in theirs:
                last_other = unaligned.get(name, 0.0)
                if last_other > stopped_at:
                    realigned = max(realigned, min(t for _, t in seen[name] if t > last_other) - stopped_at)
            lost = twice = gap = 0.0
            for name in theirs:
                got = sorted(seen[name], key=lambda r: r[1])
                lost += n_batches - len({s for s, _ in got})
                twice += len(got) - len({s for s, _ in got})
                gap = max([gap] + [t2 - t1 for (_, t1), (_, t2) in itertools.pairwise(got)])
            return len(theirs), int(lost), int(twice), gap, period, realigned
        finally:
            session.close()
            for p in (b, a):
                if p is not None and p.poll() is None:
                    p.terminate()
                    p.wait(20)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, default=40)
    parser.add_argument("--rate", type=float, default=100.0, help="per-device sample rate, Hz (default 100)")
    parser.add_argument("--batch", type=int, default=10, help="samples per batch (default 10)")
    args = parser.parse_args()
    compile_kernels()
    print(f"{args.devices} devices × {args.rate:.0f} Hz × batch {args.batch} for 8 s; the second of two --shard auto aligners stopped after 3 s")
    print(f"{'stopped by':10s} {'its devices':>11s} {'batches lost':>12s} {'answered twice':>14s} {'longest gap ms':>14s} {'batch period ms':>15s} {'all aligned again s':>19s}")
    for how in (signal.SIGTERM, signal.SIGKILL):
        mine, lost, twice, gap, period, realigned = run(how, args.devices, args.rate, args.batch)
        print(f"{how.name:10s} {mine:11d} {lost:12d} {twice:14d} {gap * 1e3:14.1f} {period * 1e3:15.1f} {realigned:19.2f}", flush=True)


if __name__ == "__main__":
    main()
