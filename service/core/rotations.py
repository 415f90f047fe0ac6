"""Frames, quaternions and Euler angles.

Conventions (STYLE.md: frames spelled out):
- Navigation frame: local NED (x north, y east, z down).
- Body frame: FRD (x forward, y right, z down). Inputs in FLU or RFU are converted on entry.
- Euler angles: ZYX (yaw psi, then pitch theta, then roll phi) of body FRD w.r.t. NED, radians.
- Quaternions: scalar first (w, x, y, z), Hamilton product, ``q_ned_from_body`` rotates body
  vectors into NED: ``v_ned = q ⊗ v_body ⊗ q*``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# frd_from_input[frame] maps an input-frame vector to body FRD: v_frd = M @ v_in.
FRD_FROM_FRAME: dict[str, FloatArray] = {
    "FRD": np.eye(3),
    # FLU: x forward, y left, z up -> flip y and z.
    "FLU": np.diag([1.0, -1.0, -1.0]),
    # RFU (Android/iOS screen axes): x right, y top edge, z out of screen.
    # PROTOCOL.md: body FRD x = device y, y = device x, z = -device z.
    "RFU": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
}
FRAMES = tuple(FRD_FROM_FRAME)

# The permutation/sign matrices above are their own inverses up to transpose.
FRAME_FROM_FRD: dict[str, FloatArray] = {k: v.T.copy() for k, v in FRD_FROM_FRAME.items()}


def to_frd(vectors: FloatArray, frame: str) -> FloatArray:
    """Convert input-frame vectors to body FRD.

    Args:
        vectors: shape (N, 3) or (3,), any unit.
        frame: one of ``FRAMES``.

    Returns:
        Same shape, in FRD axes. Pure axis permutations and sign flips, so exact.
    """
    m = FRD_FROM_FRAME[frame]
    return np.asarray(vectors, dtype=np.float64) @ m.T


def from_frd(vectors: FloatArray, frame: str) -> FloatArray:
    """Inverse of :func:`to_frd`."""
    m = FRAME_FROM_FRD[frame]
    return np.asarray(vectors, dtype=np.float64) @ m.T


def wrap_angle(angle_rad: float | FloatArray) -> float | FloatArray:
    """Wrap to (-pi, pi]."""
    wrapped = np.mod(np.asarray(angle_rad) + math.pi, 2.0 * math.pi) - math.pi
    wrapped = np.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def euler_to_quat(roll_rad: FloatArray, pitch_rad: FloatArray, yaw_rad: FloatArray) -> FloatArray:
    """ZYX Euler angles to ``q_ned_from_body`` (w, x, y, z), vectorised.

    Args:
        roll_rad, pitch_rad, yaw_rad: arrays of the same shape (N,) in rad.

    Returns:
        shape (N, 4), unit quaternions with w >= 0.
    """
    cr, sr = np.cos(0.5 * np.asarray(roll_rad)), np.sin(0.5 * np.asarray(roll_rad))
    cp, sp = np.cos(0.5 * np.asarray(pitch_rad)), np.sin(0.5 * np.asarray(pitch_rad))
    cy, sy = np.cos(0.5 * np.asarray(yaw_rad)), np.sin(0.5 * np.asarray(yaw_rad))
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_euler(q: FloatArray) -> FloatArray:
    """``q_ned_from_body`` (N, 4) to ZYX (roll, pitch, yaw) (N, 3) in rad; yaw in (-pi, pi]."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, wrap_angle(yaw)], axis=-1)


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a ⊗ b, broadcasting over leading axes; (..., 4)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: FloatArray) -> FloatArray:
    """Conjugate (inverse of a unit quaternion), (..., 4)."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: FloatArray) -> FloatArray:
    """Unit quaternion(s) (..., 4) to rotation matrices (..., 3, 3) with the same meaning."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat(m: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4), w >= 0 (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = 2.0 * math.sqrt(tr + 1.0)
            out[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[i] = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            out[i] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            out[i] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(out[:, :1] < 0.0, -out, out)
    return out.reshape((*m.shape[:-2], 4))


def quat_from_rotvec(rotvec_rad: FloatArray) -> FloatArray:
    """Rotation vectors (..., 3), rad, to unit quaternions (..., 4); exact for any angle."""
    v = np.asarray(rotvec_rad, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at zero angle.
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), v * scale], axis=-1)


def quat_angle(q: FloatArray) -> FloatArray:
    """Rotation angle 2·acos(|w|) of unit quaternion(s), rad."""
    w = np.abs(np.asarray(q, dtype=np.float64)[..., 0])
    return 2.0 * np.arccos(np.clip(w, 0.0, 1.0))


def heading_and_tilt(q_err: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An attitude error ``q_est ⊗ q_true*`` in a frame whose z is vertical (NED, ENU) split
    into its rotation about the vertical (heading) and the rest (tilt, BROAD's inclination),
    rad: 2·atan2(|z|, |w|) and 2·acos(√(w² + z²))."""
    q = np.asarray(q_err, dtype=np.float64)
    w, z = q[..., 0], q[..., 3]
    return 2.0 * np.arctan2(np.abs(z), np.abs(w)), 2.0 * np.arccos(np.clip(np.sqrt(w**2 + z**2), 0.0, 1.0))
