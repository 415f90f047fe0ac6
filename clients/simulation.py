"""Synthetic phone-like IMU data whose truth is known.

Used by ``imu-aligner simulate`` and by the tests. Truth is generated as an attitude
trajectory ``q_ned_from_body(t)``; the sensors are derived from it exactly:

- gyro sample k = rotation vector of ``q(t_{k-1})* ⊗ q(t_k)`` / dt (the mean body rate over
  the step the filter integrates), plus bias and white noise;
- accelerometer = specific force ``C_b^n' (0, 0, -g)`` in the attitude of the middle of the
  same step (what an IMU whose samples average over their step delivers, centred where the
  gyro's mean rate is; to second order the mean over the step), plus white noise;
- magnetometer = ``C_b^n' m_ned`` plus the hard-iron offset and white noise, at its own rate,
  with the attitude of ``mag_delay_s`` before its time stamp (a part's low-pass and read-out).

All vectors are produced in FRD and then expressed in the device frame (RFU by default,
like a phone).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.core.rotations import (
    euler_to_quat,
    from_frd,
    quat_conjugate,
    quat_multiply,
    quat_to_euler,
    quat_to_matrix,
)

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665
SCRIPTS = ("static", "pitch_step", "yaw_step", "tumble", "wave")


@dataclass
class SimulatedPhone:
    """Noise and error model of a simulated phone (defaults: like the paper's Galaxy S5).

    Attributes:
        rate_hz: sample rate of accelerometer and gyroscope, Hz.
        mag_rate_hz: magnetometer rate, Hz (rows in between are nil).
        acc_noise_m_s2: 1-σ accelerometer noise; 0.0108 m/s² gives raw pitch σ ≈ 0.063°.
        gyr_noise_rad_s: 1-σ gyro noise per sample, rad/s.
        mag_noise_uT: 1-σ magnetometer noise per axis, µT.
        gyro_bias_rad_s: constant gyro bias in the device frame, rad/s, (3,).
        acc_bias_m_s2: constant accelerometer bias in the device frame, m/s², (3,) (default none).
        hard_iron_uT: hard-iron offset in the device frame, µT, (3,).
        soft_iron: distortion applied before the offset: raw = S⁻¹·true + V (identity: none).
        field_ned_uT: Earth field in NED, µT (default 50 µT, inclination 68°, as in Poland).
        mag_delay_s: how late the magnetometer reads the field behind its time stamp, s.
        frame: device frame of the output.
    """

    rate_hz: float = 100.0
    mag_rate_hz: float = 50.0
    acc_noise_m_s2: float = 0.0108
    gyr_noise_rad_s: float = 0.0025
    mag_noise_uT: float = 0.3
    gyro_bias_rad_s: FloatArray = field(default_factory=lambda: np.array([0.012, -0.018, 0.009]))
    hard_iron_uT: FloatArray = field(default_factory=lambda: np.array([32.0, -18.5, 41.0]))
    acc_bias_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
    soft_iron_distortion: FloatArray = field(default_factory=lambda: np.eye(3))
    field_ned_uT: FloatArray = field(default_factory=lambda: 50.0 * np.array([math.cos(math.radians(68.0)), 0.0, math.sin(math.radians(68.0))]))
    mag_delay_s: float = 0.0
    frame: str = "RFU"


@dataclass
class Recording:
    """A simulated recording: device-frame sensor arrays and the truth.

    Attributes:
        t_s: (N,) s. acc_m_s2, gyr_rad_s: (N, 3). mag_uT: (N, 3) with NaN rows (no sample).
        truth_q: (N, 4) q_ned_from_body(FRD). truth_rpy_rad: (N, 3).
    """

    t_s: FloatArray
    acc_m_s2: FloatArray
    gyr_rad_s: FloatArray
    mag_uT: FloatArray
    truth_q: FloatArray
    truth_rpy_rad: FloatArray
    frame: str


def _smoothstep(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def script_attitude(script: str, step_time_s: float, base_rpy_deg: tuple[float, float, float] = (0.3, 0.46, 25.0)) -> Callable[[FloatArray], FloatArray]:
    """Truth attitude ``q_ned_from_body(t)`` for a named script.

    - ``static``: fixed at ``base_rpy_deg``.
    - ``pitch_step``: +30° pitch over 1 s from ``step_time_s`` (the paper's second test).
    - ``yaw_step``: +17° yaw over 1 s from ``step_time_s`` (the paper's third test, S3 phone).
    - ``tumble``: slow rotations through all orientations (for magnetometer calibration).
    - ``wave``: moderate continuous motion, as when a phone is held in the hand.
    """
    r0, p0, y0 = (math.radians(v) for v in base_rpy_deg)
    half = step_time_s

    def attitude(t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        roll = np.full_like(t, r0)
        pitch = np.full_like(t, p0)
        yaw = np.full_like(t, y0)
        if script == "pitch_step":
            pitch = pitch + math.radians(30.0) * _smoothstep(t - half)
        elif script == "yaw_step":
            yaw = yaw + math.radians(17.0) * _smoothstep(t - half)
        elif script == "tumble":
            roll = r0 + math.pi * np.sin(0.21 * t)
            pitch = 1.35 * np.sin(0.53 * t + 0.4)
            yaw = y0 + 0.8 * t
        elif script == "wave":
            roll = r0 + 0.35 * np.sin(1.1 * t)
            pitch = p0 + 0.3 * np.sin(0.7 * t + 1.0)
            yaw = y0 + 0.8 * np.sin(0.3 * t)
        elif script != "static":
            raise ValueError(f"unknown script {script!r}; expected one of {SCRIPTS}")
        return euler_to_quat(roll, pitch, yaw)

    return attitude


def simulate(
    phone: SimulatedPhone,
    duration_s: float,
    script: str = "static",
    seed: int = 0,
    t0_s: float = 0.0,
    attitude: Callable[[FloatArray], FloatArray] | None = None,
    step_time_s: float | None = None,
    acceleration_ned: Callable[[FloatArray], FloatArray] | None = None,
) -> Recording:
    """Generate ``duration_s`` seconds from ``t0_s`` (see the module docstring).

    The script is evaluated at absolute time, so consecutive calls with increasing ``t0_s``
    continue one trajectory; steps happen at ``step_time_s`` (default: half the duration).
    ``acceleration_ned``: the device's linear acceleration in NED at given times, m/s², (N, 3)
    (``walking``); without it the device does not translate.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / phone.rate_hz
    n = max(round(duration_s * phone.rate_hz), 1)
    t: FloatArray = t0_s + dt * np.arange(n, dtype=np.float64)
    att = attitude or script_attitude(script, 0.5 * duration_s if step_time_s is None else step_time_s)
    q = att(t)
    q_prev = att(t - dt)
    rel = quat_multiply(quat_conjugate(q_prev), q)
    rel = np.where(rel[:, :1] < 0, -rel, rel)
    angle = 2.0 * np.arctan2(np.linalg.norm(rel[:, 1:], axis=1), rel[:, 0])
    sin_half = np.linalg.norm(rel[:, 1:], axis=1)
    axis = np.where(sin_half[:, None] > 1e-15, rel[:, 1:] / np.maximum(sin_half[:, None], 1e-300), 0.0)
    rate_frd = axis * (angle / dt)[:, None]

    body_from_ned = np.transpose(quat_to_matrix(q), (0, 2, 1))
    # specific force f = Cᵀ (a - g), g = (0, 0, g) in NED, in the attitude of the step's middle
    f_ned = np.broadcast_to(np.array([0.0, 0.0, -GRAVITY_M_S2]), (n, 3))
    if acceleration_ned is not None:
        f_ned = f_ned + acceleration_ned(t - 0.5 * dt)
    f_frd = np.einsum("nji,nj->ni", quat_to_matrix(att(t - 0.5 * dt)), f_ned)
    mag_body_from_ned = body_from_ned if phone.mag_delay_s == 0.0 else np.transpose(quat_to_matrix(att(t - phone.mag_delay_s)), (0, 2, 1))
    m_frd = mag_body_from_ned @ phone.field_ned_uT

    acc = from_frd(f_frd, phone.frame) + phone.acc_bias_m_s2 + rng.normal(0.0, phone.acc_noise_m_s2, (n, 3))
    gyr = from_frd(rate_frd, phone.frame) + phone.gyro_bias_rad_s + rng.normal(0.0, phone.gyr_noise_rad_s, (n, 3))
    mag_dev = from_frd(m_frd, phone.frame) @ np.linalg.inv(phone.soft_iron_distortion).T
    mag = mag_dev + phone.hard_iron_uT + rng.normal(0.0, phone.mag_noise_uT, (n, 3))
    # magnetometer at its own rate: a row carries a sample when a new mag period starts
    mag_period = max(round(phone.rate_hz / phone.mag_rate_hz), 1)
    sample_index = np.rint(t * phone.rate_hz).astype(np.int64)
    no_sample = (sample_index % mag_period) != 0
    mag[no_sample] = np.nan
    return Recording(
        t_s=t,
        acc_m_s2=acc,
        gyr_rad_s=gyr,
        mag_uT=mag,
        truth_q=q,
        truth_rpy_rad=quat_to_euler(q),
        frame=phone.frame,
    )


def walking(speed_m_s: float = 1.4, step_hz: float = 1.9, pitch_deg: float = 20.0, heading_deg: float = 25.0) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """A phone held in front of a walker who texts: (attitude ``q_ned_from_body(t)``, linear
    acceleration in NED ``a(t)``, m/s²), for ``simulate``.

    The walker goes at ``speed_m_s`` and turns every 6 s, by +90°, +90°, -90°, +180°, -90° in
    turn (1.5 s per 90°, peak rate 90 °/s), as along a building's corridors; the phone points
    where the walker goes, pitched up by ``pitch_deg``. Each step (``step_hz``) bounces it by
    ±2 m/s² vertically and ±0.1 m/s along the way, and sways it by ±2° in pitch; each stride
    (two steps) by ±2° in roll. Through a turn at ψ̇ the walker accelerates by ``speed_m_s ψ̇``
    toward the turn's centre, for as long as the turn lasts."""
    turns = np.radians([90.0, 90.0, -90.0, 180.0, -90.0])
    period_s, w_step = 6.0, 2.0 * math.pi * step_hz

    def heading_and_rate(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        psi = np.full_like(t, math.radians(heading_deg))
        rate = np.zeros_like(t)
        last = int(np.max(t) // period_s) + 1 if t.size else 0
        for i in range(last):
            turn = turns[i % len(turns)]
            length = 1.5 * abs(turn) / (0.5 * math.pi)
            x = (t - (i + 1) * period_s + length) / length  # each turn ends on a multiple of 6 s
            inside = (x > 0.0) & (x < 1.0)
            psi = psi + turn * _smoothstep(x)
            rate = rate + np.where(inside, turn * 6.0 * x * (1.0 - x) / length, 0.0)
        return psi, rate

    def attitude(t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        psi, _ = heading_and_rate(t)
        roll = math.radians(2.0) * np.sin(0.5 * w_step * t)
        pitch = math.radians(pitch_deg) + math.radians(2.0) * np.sin(w_step * t + 0.5)
        return euler_to_quat(roll, pitch, psi)

    def acceleration(t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        psi, rate = heading_and_rate(t)
        along = 0.1 * w_step * np.cos(w_step * t)  # d/dt of the ±0.1 m/s surge
        a = np.empty((t.size, 3))
        a[:, 0] = along * np.cos(psi) - speed_m_s * rate * np.sin(psi)
        a[:, 1] = along * np.sin(psi) + speed_m_s * rate * np.cos(psi)
        a[:, 2] = 2.0 * np.sin(w_step * t)
        return a

    return attitude, acceleration
