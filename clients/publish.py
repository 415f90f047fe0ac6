"""Publishing sensor data as RawBatches: simulated phones and real recordings."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np
import zenoh
from numpy.typing import NDArray

from clients.simulation import SimulatedPhone, script_attitude, simulate
from schemas.codec import ENCODING, encode

FloatArray = NDArray[np.float64]
_ENC = zenoh.Encoding(ENCODING)


class StopRequest(Protocol):
    """What ends a stream: a ``threading.Event``, or the CLI's ``service.stop.StopFlag`` (which a
    signal handler may set)."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


def raw_batches(
    t_s: FloatArray,
    acc_m_s2: FloatArray,
    gyr_rad_s: FloatArray,
    mag_uT: FloatArray | None,
    batch_size: int,
    seq0: int = 0,
    frame: str | None = None,
) -> Iterator[dict[str, Any]]:
    """RawBatch maps of at most ``batch_size`` samples; NaN magnetometer rows become nil."""
    seq = seq0
    for start in range(0, len(t_s), batch_size):
        sl = slice(start, start + batch_size)
        msg: dict[str, Any] = {"v": 1, "seq": seq, "t": t_s[sl].tolist(), "acc": acc_m_s2[sl].tolist(), "gyr": gyr_rad_s[sl].tolist()}
        if mag_uT is not None:
            rows = mag_uT[sl]
            present = np.all(np.isfinite(rows), axis=1)
            if present.any():
                msg["mag"] = [r if p else None for r, p in zip(rows.tolist(), present.tolist(), strict=True)]
        if frame is not None:
            msg["frame"] = frame
        yield msg
        seq += 1


def publish_log(
    session: zenoh.Session,
    key: str,
    t_s: FloatArray,
    acc_m_s2: FloatArray,
    gyr_rad_s: FloatArray,
    mag_uT: FloatArray | None,
    batch_size: int = 10,
    speed: float | None = 1.0,
    seq0: int = 0,
    frame: str | None = None,
    stop: StopRequest | None = None,
) -> int:
    """Put a whole log on ``key``; ``speed`` None: as fast as possible. Returns batches sent."""
    pub = session.declare_publisher(key, encoding=_ENC, congestion_control=zenoh.CongestionControl.BLOCK)
    sent = 0
    wall0 = time.monotonic()
    t0 = float(t_s[0])
    try:
        for msg in raw_batches(t_s, acc_m_s2, gyr_rad_s, mag_uT, batch_size, seq0, frame):
            if stop is not None and stop.is_set():
                break
            if speed is not None:
                due = (msg["t"][-1] - t0) / speed
                wait = due - (time.monotonic() - wall0)
                if wait > 0:
                    time.sleep(wait)
            pub.put(encode(msg))
            sent += 1
    finally:
        pub.undeclare()
    return sent


def device_info(phone: SimulatedPhone, model: str = "simulated-phone") -> dict[str, Any]:
    """DeviceInfo map for a simulated phone, with its true noise as hints."""
    return {
        "v": 1,
        "model": model,
        "frame": phone.frame,
        "rate_hz": phone.rate_hz,
        "acc_noise_m_s2": phone.acc_noise_m_s2,
        "gyr_noise_rad_s": phone.gyr_noise_rad_s,
        "mag_noise_uT": phone.mag_noise_uT,
    }


def simulated_phone(index: int, rate_hz: float) -> SimulatedPhone:
    """Phone ``index`` of a simulated fleet: each its own bias and hard-iron offset."""
    rng = np.random.default_rng(1000 + index)
    return SimulatedPhone(
        rate_hz=rate_hz,
        mag_rate_hz=min(50.0, rate_hz),
        gyro_bias_rad_s=rng.uniform(-0.02, 0.02, 3),
        hard_iron_uT=rng.uniform(-60.0, 60.0, 3),
    )


def run_simulated_fleet(
    session: zenoh.Session,
    prefix: str,
    devices: int,
    rate_hz: float,
    batch_size: int,
    script: str,
    duration_s: float | None,
    stop: StopRequest,
    name_prefix: str = "sim",
    step_time_s: float = 10.0,
    speed: float = 1.0,
) -> None:
    """Stream ``devices`` simulated phones until ``stop`` or ``duration_s`` (of their data), in
    real time or ``speed`` times faster (the same samples and stamps, sent sooner).

    Data are generated in 2 s chunks that continue one trajectory per device.
    """
    phones = [simulated_phone(i, rate_hz) for i in range(devices)]
    names = [f"{name_prefix}{i}" for i in range(devices)]
    pubs = [session.declare_publisher(f"{prefix}/{n}/raw", encoding=_ENC, congestion_control=zenoh.CongestionControl.BLOCK) for n in names]
    for name, ph in zip(names, phones, strict=True):
        session.put(f"{prefix}/{name}/info", encode(device_info(ph)), encoding=_ENC)
    # each phone lies differently on its table: its own base attitude
    attitudes = [script_attitude(script, step_time_s, (3.0 * i, 2.0 - 1.5 * i, 25.0 + 47.0 * i)) for i in range(devices)]
    seqs = [0] * devices
    chunk_s = 2.0
    wall0 = time.monotonic()
    t_chunk = 0.0
    try:
        while not stop.is_set() and (duration_s is None or t_chunk < duration_s):
            length = chunk_s if duration_s is None else min(chunk_s, duration_s - t_chunk)
            recs = [simulate(ph, length, script, seed=i * 7919 + int(t_chunk * 10), t0_s=t_chunk, attitude=attitudes[i]) for i, ph in enumerate(phones)]
            n = len(recs[0].t_s)
            for start in range(0, n, batch_size):
                if stop.is_set():
                    return
                sl = slice(start, start + batch_size)
                due = recs[0].t_s[min(start + batch_size, n) - 1] / speed
                wait = due - (time.monotonic() - wall0)
                if wait > 0:
                    stop.wait(wait)
                for d, rec in enumerate(recs):
                    msg = next(raw_batches(rec.t_s[sl], rec.acc_m_s2[sl], rec.gyr_rad_s[sl], rec.mag_uT[sl], batch_size, seqs[d]))
                    pubs[d].put(encode(msg))
                    seqs[d] += 1
            t_chunk += length
    finally:
        for p in pubs:
            p.undeclare()


def last_attitude_deg(att: dict[str, Any]) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """An AttitudeBatch's last row for people: (roll, pitch, yaw) and their 1-σ, degrees."""
    r, p, y = (math.degrees(v) for v in att["rpy"][-1])
    c = att["cov"][-1]
    sr, sp, sy = (math.degrees(math.sqrt(max(c[i], 0.0))) for i in (0, 4, 8))
    return (r, p, y), (sr, sp, sy)


def format_attitude_row(att: dict[str, Any]) -> str:
    """One line for people: roll, pitch, yaw in degrees with 1-σ, status and flags."""
    (r, p, y), (sr, sp, sy) = last_attitude_deg(att)
    flags = ",".join(k for k, v in att["flags"].items() if v) or "-"
    return f"{att['device']:<16} t={att['t'][-1]:9.3f} s  roll {r:8.3f}° ±{sr:.3f}°  pitch {p:8.3f}° ±{sp:.3f}°  yaw {y:8.3f}° ±{sy:.3f}°  {att['status']:<12} [{flags}]"
