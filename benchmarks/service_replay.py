"""Replay recordings through a running aligner over zenoh and score what it publishes.

Used by ``benchmarks/accuracy.py``: proves the service computes what the offline run
computes (the same RMSE within 0.05°). The aligner runs as ``imu-aligner serve`` in a
subprocess on a free loopback port; a recording that comes with calibration samples has them
sent first as a ``fit`` command (the service fits, stores and applies the calibration, and the
raw field is streamed); the recording is published in batches of 10 samples,
as fast as the aligner takes them (congestion control BLOCK), and every AttitudeBatch is
collected until the last ``seq`` arrives. A recording may come after another that the same
device streams first (its calibration tumble, say, with automatic calibration on): that one
is a run of its own, and only the second is scored.
"""

from __future__ import annotations

import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]

from benchmarks.load import _free_port, open_client, serve_cmd, wait_status  # noqa: E402
from clients.publish import publish_log  # noqa: E402
from schemas.codec import decode_map, encode  # noqa: E402


@dataclass
class Replay:
    """One recording to replay: ``log`` as the device sends it (raw field), ``offline_q`` what
    the offline run gives for it (sensor → ENU), scored against ``trial``'s truth.
    ``fit_mag_uT``: raw field samples sent as a ``fit`` calibration command (stored) before
    the stream, as an operator provisions a phone with its own calibration."""

    label: str
    trial: Any
    log: Any
    offline_q: np.ndarray | None
    fit_mag_uT: np.ndarray | None = None
    before: Any = None  # a recording the device streams first, as a run of its own (seq from 0)
    auto_calibration: bool = False  # DeviceInfo auto_calibration: the service calibrates the device itself


def replay_through_service(replays: list[Replay], filter_name: str = "mekf", batch: int = 10) -> dict[str, np.ndarray]:
    """Publish each log to a fresh aligner, each under its own device name (after its
    ``before`` recording, when it has one); returns label → published q (N, 4), NED ← FRD, of
    ``log``."""
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(serve_cmd(endpoint, f"{tmp}/c.sqlite3", "bench", "--default-filter", filter_name), cwd=ROOT)
        try:
            session = open_client(endpoint, 30.0)
            wait_status(session, "bench", 30.0)
            for i, replay in enumerate(replays):
                device = f"replay{i}"
                log = replay.log
                if replay.fit_mag_uT is not None:
                    record = _fit(session, device, replay.fit_mag_uT)
                    fitted = f"model {record['model']}, revision {record['revision']}, residual {record['residual_uT']:.2f} µT, coverage {record['coverage']:.2f}"
                    print(f"  {replay.label}: calibration stored through the bus by a fit command: {fitted}")
                info = {"v": 1, "model": replay.label, "frame": log.frame, "filter": filter_name}
                if replay.auto_calibration:
                    info["auto_calibration"] = True
                session.put(f"imu/{device}/info", encode(info))
                time.sleep(0.2)
                if replay.before is not None:
                    _stream(session, device, replay.before, batch, replay.label)
                    if replay.auto_calibration:
                        record = decode_map(next(iter(session.get(f"imu/{device}/calibration", timeout=10.0))).ok.payload.to_bytes())
                        fitted = f"model {record.get('model')}, source {record.get('source')}, revision {record['revision']}, residual {record.get('residual_uT', 0.0):.2f} µT"
                        print(f"  {replay.label}: after the recording streamed first, calibration {record['status']}: {fitted}")
                out[replay.label] = _stream(session, device, log, batch, replay.label)
            session.close()
        finally:
            proc.terminate()
            proc.wait(20)
    return out


def _stream(session: Any, device: str, log: Any, batch: int, label: str) -> np.ndarray:
    """Publish ``log`` as one run of the device (seq from 0) and collect its AttitudeBatches:
    published q (N, 4), NED ← FRD."""
    rows: dict[int, np.ndarray] = {}
    done = threading.Event()
    n_batches = (len(log.t_s) + batch - 1) // batch

    def on_att(sample: zenoh.Sample) -> None:
        msg = decode_map(sample.payload.to_bytes())
        rows[msg["seq"]] = np.asarray(msg["q"])
        if len(rows) == n_batches:
            done.set()

    sub = session.declare_subscriber(f"imu/{device}/attitude", on_att)
    publish_log(session, f"imu/{device}/raw", log.t_s, log.acc_m_s2, log.gyr_rad_s, log.mag_uT, batch, None, frame=log.frame)
    if not done.wait(600):
        raise RuntimeError(f"{label}: {len(rows)} of {n_batches} attitude batches arrived")
    sub.undeclare()
    return np.concatenate([rows[i] for i in range(n_batches)])


def _fit(session: Any, device: str, mag_uT: np.ndarray) -> dict[str, Any]:
    """A ``fit`` calibration command (stored); the CalibrationRecord it answers."""
    replies = list(session.get(f"imu/{device}/calibration", payload=encode({"v": 1, "action": "fit", "mag": mag_uT.tolist()}), timeout=30.0))
    if len(replies) != 1 or replies[0].ok is None:
        raise RuntimeError(f"{device}: the fit command got {[decode_map(r.err.payload.to_bytes()) if r.ok is None else 'ok' for r in replies]}")
    record: dict[str, Any] = decode_map(replies[0].ok.payload.to_bytes())
    return record


def compare_service_offline(replays: list[Replay], score: Callable[..., dict[str, float]], filter_name: str = "mekf") -> None:
    """Print offline and through-the-service RMSE side by side for each replay."""
    from benchmarks.accuracy import to_enu_sensor

    print(f"\nthrough a running aligner over zenoh ({filter_name}, batches of 10):")
    published = replay_through_service(replays, filter_name)
    for replay in replays:
        svc = score(replay.trial, to_enu_sensor(published[replay.label], replay.log.frame))["total"]
        if replay.offline_q is None:
            print(f"  {replay.label:24s} service {svc:.3f}° (no offline twin: the service's own calibration)")
            continue
        off = score(replay.trial, replay.offline_q)["total"]
        print(f"  {replay.label:24s} offline {off:.3f}°  service {svc:.3f}°  difference {abs(off - svc):.4f}°")
