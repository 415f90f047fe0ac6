"""One client flooding the aligner with DeviceInfo or state queries, beside calm devices streaming.

    python benchmarks/floods.py [--devices 10] [--duration 8] [--flood 5] [--kinds ...]

An aligner (``imu-aligner serve``) serves ``--devices`` calm phones at 100 Hz in batches of 10,
put in real time from one client session, for ``--duration`` s. From 0.5 s before the first
calm batch, a flooder in another process (its own zenoh session) puts or asks as fast as one
Python loop can for ``--flood`` s, one run per kind:
- ``none``: no flooder (the reference);
- ``info-same``: the same valid DeviceInfo on ``imu/flooder/info`` over and over;
- ``info-switching``: valid, switching estimators (``paper``, ``mekf``): each restarts a filter;
- ``info-invalid``: a ``filter`` the aligner does not offer (a ``bad_request`` each);
- ``state-one``: ``imu/calm0/state`` queries, not waiting for the replies;
- ``state-all``: ``imu/*/state`` queries (one reply per device each), not waiting;
- ``calibration-all``: ``imu/*/calibration`` queries (a record per device), not waiting;
- ``status-devices``: ``aligner/bench/status?devices=true`` (every device's counters), not waiting;
- ``new-names``: one RawBatch each under a new device name (``imu/new{n}/raw``), a client that
  invents its device's name per batch. Before session 12 the aligner made a device (and a
  zenoh publisher, slower the more it has: ``benchmarks/zenoh_keys.py``) of each: 720-730 of
  the 790 calm batches lost, and 191 → 308-363 MB. Now such names wait in a queue of their own
  behind the streaming devices, at most ``max_devices`` (10,000) are held, and the names that
  send once never get a publisher (``service/bus.py``).
- ``new-info-names``: the same with a DeviceInfo each (``imu/new{n}/info``): a device is made
  of each name too, within the same cap.

Printed per run: the messages the flooder sent, the calm batches never answered (within 2 s of
the last), the latency put → AttitudeBatch receipt of the calm batches (p50, p99, max), the
aligner's resident memory before the flood, 2.5 s into it and at the end, and its status's
``infos_dropped``, ``devices`` and ``devices_refused`` at the end. Before session 11 bounded the worker's DeviceInfo and query work, all 790
calm batches of the three ``info`` runs went unanswered, and the aligner grew from 190 MB to
721-812 MB; with ``--devices 100``, ``state-all`` delayed the calm batches by 3.9 s (p50) to
7.7 s, and with 300 devices none was answered.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from load import _free_port, _payloads, _proc_rss_kb, compile_kernels, open_client, serve_cmd, wait_status  # noqa: E402

KINDS = ("none", "info-same", "info-switching", "info-invalid", "state-one", "state-all", "calibration-all", "status-devices", "new-names", "new-info-names")
_ASKED = {"state-one": "imu/calm0/state", "state-all": "imu/*/state", "calibration-all": "imu/*/calibration", "status-devices": "aligner/bench/status?devices=true"}


def flooder_main(endpoint: str, kind: str, seconds: float, sent: Any) -> None:
    """Put DeviceInfo on ``imu/flooder/info``, or ask for states, as fast as one Python loop
    can, for ``seconds``."""
    import zenoh

    session = open_client(endpoint, 30)
    end, n = time.monotonic() + seconds, 0
    if kind in ("new-names", "new-info-names"):
        batch = msgpack.packb({"v": 1, "seq": 0, "t": [1.0], "acc": [[0.0, 0.0, 9.8]], "gyr": [[0.0, 0.0, 0.0]]})
        info = msgpack.packb({"v": 1, "filter": "mekf"})
        key, payload = ("imu/new{}/raw", batch) if kind == "new-names" else ("imu/new{}/info", info)
        while time.monotonic() < end:
            session.put(key.format(n), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            n += 1
    elif kind in _ASKED:
        key = _ASKED[kind]
        while time.monotonic() < end:
            session.get(key, handler=lambda reply: None, timeout=10.0)
            n += 1
    else:
        pub = session.declare_publisher("imu/flooder/info", congestion_control=zenoh.CongestionControl.BLOCK)
        infos = {
            "info-same": [msgpack.packb({"v": 1, "filter": "mekf"})],
            "info-switching": [msgpack.packb({"v": 1, "filter": f}) for f in ("paper", "mekf")],
            "info-invalid": [msgpack.packb({"v": 1, "filter": "none such"})],
        }[kind]
        while time.monotonic() < end:
            pub.put(infos[n % len(infos)])
            n += 1
    sent.value = n
    session.close()


def run(kind: str, devices: int, duration_s: float, flood_s: float) -> str:
    import zenoh

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(serve_cmd(endpoint, Path(tmp) / "store.sqlite3", "bench"), cwd=ROOT)
        session = open_client(endpoint, 60)
        try:
            wait_status(session, "bench", 90)
            rate_hz, batch = 100.0, 10
            payloads, per_device = _payloads(devices, batch, rate_hz, duration_s)
            received = np.full((devices, per_device), np.nan)

            def on_attitude(sample: zenoh.Sample) -> None:
                now = time.perf_counter()
                name = str(sample.key_expr).split("/")[1]
                if name.startswith("calm"):
                    received[int(name[4:]), msgpack.unpackb(sample.payload.to_bytes())["seq"]] = now

            sub = session.declare_subscriber("imu/*/attitude", on_attitude)
            pubs = [session.declare_publisher(f"imu/calm{d}/raw", congestion_control=zenoh.CongestionControl.BLOCK) for d in range(devices)]
            for d in range(devices):  # each device's first batch, before the clock starts
                pubs[d].put(payloads[d][0])
            time.sleep(1.0)
            sent = mp.get_context("spawn").Value("q", 0)
            flooder = None
            if kind != "none":
                flooder = mp.get_context("spawn").Process(target=flooder_main, args=(endpoint, kind, flood_s, sent))
                flooder.start()
                time.sleep(0.5)  # its session open and flooding
            rss_before = _proc_rss_kb(proc.pid)
            rss_mid = rss_before
            sent_at = np.zeros((devices, per_device))
            t0 = time.perf_counter()
            for k in range(1, per_device):
                wait = t0 + k * batch / rate_hz - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                for d in range(devices):
                    sent_at[d, k] = time.perf_counter()
                    pubs[d].put(payloads[d][k])
                if k == int(2.5 * rate_hz / batch):
                    rss_mid = _proc_rss_kb(proc.pid)
            time.sleep(2.0)
            if flooder is not None:
                flooder.join(60)
            latency_ms = (received[:, 1:] - sent_at[:, 1:]) * 1e3
            lost = int(np.isnan(latency_ms).sum())
            answered = latency_ms[~np.isnan(latency_ms)]
            p50, p99, worst = (np.percentile(answered, 50), np.percentile(answered, 99), np.max(answered)) if answered.size else (np.nan, np.nan, np.nan)
            status = next(iter(session.get("aligner/bench/status", timeout=10)), None)
            st = msgpack.unpackb(status.ok.payload.to_bytes()) if status is not None and status.ok is not None else {}
            counts = " ".join(f"{st.get(name, '-')!s:>{width}s}" for name, width in (("infos_dropped", 13), ("devices", 7), ("devices_refused", 15)))
            sub.undeclare()
            return (
                f"{kind:>14s} {sent.value:>9d} {latency_ms.size:>6d} {lost:>5d} {p50:>7.2f} {p99:>7.2f} {worst:>7.1f}"
                f" {rss_before / 1024:>7.0f} {rss_mid / 1024:>7.0f} {_proc_rss_kb(proc.pid) / 1024:>7.0f} {counts}"
            )
        finally:
            session.close()
            proc.terminate()
            proc.wait(30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, default=10, help="calm devices (default 10)")
    parser.add_argument("--duration", type=float, default=8.0, help="seconds the calm devices stream (default 8)")
    parser.add_argument("--flood", type=float, default=5.0, help="seconds the flooder floods (default 5)")
    parser.add_argument("--kinds", nargs="*", default=list(KINDS), choices=KINDS, help="the runs (default: all)")
    args = parser.parse_args()
    compile_kernels()
    print(f"{args.devices} calm devices × 100 Hz × batch 10 for {args.duration:.0f} s; one flooder for {args.flood:.0f} s")
    print("                           calm batches       latency ms           aligner MB")
    print(f"{'flood':>14s} {'sent':>9s} {'sent':>6s} {'lost':>5s} {'p50':>7s} {'p99':>7s} {'max':>7s} {'before':>7s} {'2.5 s':>7s} {'end':>7s}", "infos_dropped devices devices_refused")
    for kind in args.kinds:
        print(run(kind, args.devices, args.duration, args.flood), flush=True)


if __name__ == "__main__":
    main()
