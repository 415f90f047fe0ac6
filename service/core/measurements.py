"""Single-epoch attitude from one sensor: the paper's eq. 1-3 and 10, corrected.

All inputs are in body FRD (x forward, y right, z down); accelerometers measure specific
force ``f = a - g``, so a level device at rest reads ``f = (0, 0, -9.81) m/s²`` in FRD.

Derivation (Groves 2008, sec. 5.6.2). At rest the specific force in the body is the
NED gravity reaction rotated into the body:
``f_b = C_b^n' · (0, 0, -g) = g · (sin θ, -sin φ cos θ, -cos φ cos θ)``.
Hence ``θ = atan2(f_x, sqrt(f_y² + f_z²))`` and ``φ = atan2(-f_y, -f_z)``.

Departures from the printed paper:
- eq. 1 prints ``θ = atan(-a_x / sqrt(a_x² + a_z²))``: the denominator must hold ``a_y²``,
  not ``a_x²`` (Groves 2008 eq. 5.101); with ``a_x`` there, a rolled device gets a wrong
  pitch. The sign of ``a_x`` is the paper's axis convention (gravity vector, not specific
  force); in FRD with specific force it is ``+f_x``.
- eq. 2 prints ``atan(-a_y / a_z)``: a one-argument arctangent loses the quadrant once
  |roll| > 90°; we use ``atan2(-f_y, -f_z)``.
- eq. 10 prints ``(B_z sin φ - B_y sin φ) / (B_x sin θ + ...)``: AN4248 eq. 22 has
  ``B_y cos φ`` in the numerator and ``B_x cos θ`` in the denominator. With the printed
  form the heading of a level device would be ``atan2(0, 0)``. We use AN4248's form with atan2.
- eq. 3 (gyrocompassing) is printed for a different axis labelling; the same levelling
  argument as eq. 10 applies to the Earth-rate vector, whose horizontal part points north:
  ``ψ = atan2(ω_z sin φ - ω_y cos φ, ω_x cos θ + ω_y sin θ sin φ + ω_z sin θ cos φ)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

EARTH_RATE_RAD_S = 7.2921150e-5


def tilt_from_accel(acc_frd_m_s2: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Roll and pitch from specific force (paper eq. 1-2, corrected).

    Args:
        acc_frd_m_s2: specific force, m/s², body FRD, shape (N, 3).

    Returns:
        (roll_rad, pitch_rad), each shape (N,).
    """
    fx, fy, fz = acc_frd_m_s2[:, 0], acc_frd_m_s2[:, 1], acc_frd_m_s2[:, 2]
    pitch = np.arctan2(fx, np.sqrt(fy * fy + fz * fz))  # paper eq. 1, corrected
    roll = np.arctan2(-fy, -fz)  # paper eq. 2, atan2 form
    return roll, pitch


def tilt_sigma_rad(acc_frd_m_s2: FloatArray, acc_noise_m_s2: float) -> tuple[FloatArray, FloatArray]:
    """1-σ of the accelerometer roll and pitch for white noise ``acc_noise_m_s2`` per axis.

    First-order propagation through the atan2 forms above: pitch error is ``σ_a / |f|``,
    roll error is ``σ_a / sqrt(f_y² + f_z²)`` (it grows towards pitch ±90°).

    Returns:
        (sigma_roll_rad, sigma_pitch_rad), each shape (N,).
    """
    norm = np.linalg.norm(acc_frd_m_s2, axis=1)
    horizontal = np.hypot(acc_frd_m_s2[:, 1], acc_frd_m_s2[:, 2])
    tiny = 1e-9
    return acc_noise_m_s2 / np.maximum(horizontal, tiny), acc_noise_m_s2 / np.maximum(norm, tiny)


def level_components(vec_frd: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Horizontal (north-ish, east-ish) components of a body vector after removing roll and pitch.

    Returns:
        (x_h, y_h): the vector's components along the level-frame forward and right axes.
    """
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    vx, vy, vz = vec_frd[:, 0], vec_frd[:, 1], vec_frd[:, 2]
    x_h = vx * cp + vy * sp * sr + vz * sp * cr
    y_h = vy * cr - vz * sr
    return x_h, y_h


def heading_from_mag(mag_frd_uT: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray) -> FloatArray:
    """Tilt-compensated magnetic heading (paper eq. 10, corrected to AN4248 eq. 22).

    Args:
        mag_frd_uT: calibrated magnetic field, µT, body FRD, shape (N, 3).
        roll_rad, pitch_rad: shape (N,).

    Returns:
        yaw from magnetic north, rad, in (-π, π], shape (N,).
    """
    return heading_and_horizontal(mag_frd_uT, roll_rad, pitch_rad)[0]


def heading_and_horizontal(mag_frd_uT: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`heading_from_mag` and the levelled field components (x_h, y_h) it came from, µT."""
    x_h, y_h = level_components(mag_frd_uT, roll_rad, pitch_rad)
    return np.arctan2(-y_h, x_h), x_h, y_h


def heading_sigma_rad(mag_frd_uT: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray, mag_noise_uT: float) -> FloatArray:
    """1-σ of :func:`heading_from_mag` for white field noise: ``σ_B / B_horizontal``."""
    x_h, y_h = level_components(mag_frd_uT, roll_rad, pitch_rad)
    return mag_noise_uT / np.maximum(np.hypot(x_h, y_h), 1e-9)


def heading_from_earth_rate(gyr_frd_rad_s: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray) -> FloatArray:
    """Gyrocompassing yaw (paper eq. 3, rederived for FRD/NED).

    The Earth rate in NED is ``Ω (cos L, 0, -sin L)``; its horizontal part points north,
    so levelling the averaged, stationary gyro output and taking ``atan2(-y_h, x_h)``
    gives true (not magnetic) heading. Needs gyros with noise and bias well below
    ``Ω cos L`` (≈ 7e-5 rad/s): navigation-grade units, not phones.

    Args:
        gyr_frd_rad_s: averaged stationary angular rate, rad/s, FRD, shape (N, 3).
    """
    x_h, y_h = level_components(gyr_frd_rad_s, roll_rad, pitch_rad)
    return np.arctan2(-y_h, x_h)
