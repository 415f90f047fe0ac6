"""Replay recordings through a running aligner over zenoh and score what it publishes.

Used by ``benchmarks/accuracy.py``: proves the service computes what the offline run
computes (the same RMSE within 0.05°). The aligner runs as ``imu-aligner serve`` in a
subprocess on a free loopback port; the recording is published in batches of 10 samples,
as fast as the aligner takes them (congestion control BLOCK), and every AttitudeBatch is
collected until the last ``seq`` arrives.
"""

from __future__ import annotations

import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]

from benchmarks.load import _free_port, open_client, serve_cmd, wait_status  # noqa: E402
from clients.publish import publish_log  # noqa: E402
from schemas.codec import decode_map, encode  # noqa: E402


def replay_through_service(trials: list[Any], filter_name: str = "mekf", batch: int = 10) -> dict[str, np.ndarray]:
    """Publish each trial's log to a fresh aligner; returns trial name → published q (N, 4), NED ← FRD."""
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(serve_cmd(endpoint, f"{tmp}/c.sqlite3", "bench", "--default-filter", filter_name), cwd=ROOT)
        try:
            session = open_client(endpoint, 30.0)
            wait_status(session, "bench", 30.0)
            for trial in trials:
                device = trial.name.replace(" ", "_")
                rows: dict[int, np.ndarray] = {}
                done = threading.Event()
                n_batches = (len(trial.log.t_s) + batch - 1) // batch

                def on_att(sample: zenoh.Sample, rows: dict[int, np.ndarray] = rows, done: threading.Event = done, n: int = n_batches) -> None:
                    msg = decode_map(sample.payload.to_bytes())
                    rows[msg["seq"]] = np.asarray(msg["q"])
                    if len(rows) == n:
                        done.set()

                sub = session.declare_subscriber(f"imu/{device}/attitude", on_att)
                session.put(f"imu/{device}/info", encode({"v": 1, "model": trial.name, "frame": trial.log.frame, "filter": filter_name}))
                time.sleep(0.2)
                log = trial.log
                publish_log(session, f"imu/{device}/raw", log.t_s, log.acc_m_s2, log.gyr_rad_s, log.mag_uT, batch, None, frame=log.frame)
                if not done.wait(600):
                    raise RuntimeError(f"{trial.name}: {len(rows)} of {n_batches} attitude batches arrived")
                sub.undeclare()
                out[trial.name] = np.concatenate([rows[i] for i in range(n_batches)])
            session.close()
        finally:
            proc.terminate()
            proc.wait(20)
    return out


def compare_service_offline(trials: list[Any], score: Callable[..., dict[str, float]], run_ours: Callable[..., Any], filter_name: str = "mekf") -> None:
    """Print offline and through-the-service RMSE side by side for the given trials."""
    from benchmarks.accuracy import to_enu_sensor

    published = replay_through_service(trials, filter_name)
    print(f"\nthrough a running aligner over zenoh ({filter_name}, batches of 10):")
    for trial in trials:
        q_off, _, _ = run_ours(filter_name, trial.log)
        off = score(trial, q_off)["total"]
        svc = score(trial, to_enu_sensor(published[trial.name], trial.log.frame))["total"]
        print(f"  {trial.name:24s} offline {off:.3f}°  service {svc:.3f}°  difference {abs(off - svc):.4f}°")
