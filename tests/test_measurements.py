"""Single-epoch formulas (paper eq. 1-3, 10, corrected) against synthetic truth."""

from __future__ import annotations

import math

import numpy as np

from service.core.measurements import EARTH_RATE_RAD_S, heading_from_earth_rate, heading_from_mag, tilt_from_accel
from service.core.rotations import FRAME_FROM_FRD, FRD_FROM_FRAME, euler_to_quat, matrix_to_quat, quat_to_euler, quat_to_matrix, to_frd, wrap_angle

G = 9.80665
FIELD_NED = 48.0 * np.array([math.cos(math.radians(66.0)), 0.0, math.sin(math.radians(66.0))])


def _grid() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    roll, pitch, yaw = np.meshgrid(np.radians(np.arange(-175, 180, 25)), np.radians(np.arange(-85, 90, 10)), np.radians(np.arange(-170, 180, 20)), indexing="ij")
    return roll.ravel(), pitch.ravel(), yaw.ravel()


def _body(q: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    return np.einsum("nji,j->ni", quat_to_matrix(q), v_ned)  # C_b^n' v


def test_tilt_recovers_roll_and_pitch_at_many_attitudes() -> None:
    """Corrected eq. 1-2 give roll and pitch exactly for noise-free specific force over the whole grid (|pitch| < 90°)."""
    roll, pitch, yaw = _grid()
    q = euler_to_quat(roll, pitch, yaw)
    f = _body(q, np.array([0.0, 0.0, -G]))
    r_est, p_est = tilt_from_accel(f)
    assert np.max(np.abs(wrap_angle(r_est - roll))) < 1e-9
    assert np.max(np.abs(p_est - pitch)) < 1e-9


def test_printed_eq1_is_wrong_for_a_rolled_device() -> None:
    """The printed eq. 1 (a_x² in the denominator) misreads pitch once the device is rolled; ours does not."""
    roll, pitch = math.radians(60.0), math.radians(20.0)
    q = euler_to_quat(np.array([roll]), np.array([pitch]), np.array([0.0]))
    f = _body(q, np.array([0.0, 0.0, -G]))
    printed = math.atan(f[0, 0] / math.sqrt(f[0, 0] ** 2 + f[0, 2] ** 2))
    assert abs(math.degrees(printed - pitch)) > 5.0
    assert abs(tilt_from_accel(f)[1][0] - pitch) < 1e-12


def test_heading_recovers_yaw_at_many_attitudes() -> None:
    """Corrected eq. 10 recovers yaw, tilt-compensated, at every attitude of the grid."""
    roll, pitch, yaw = _grid()
    q = euler_to_quat(roll, pitch, yaw)
    m = _body(q, FIELD_NED)
    psi = heading_from_mag(m, roll, pitch)
    assert np.max(np.abs(wrap_angle(psi - yaw))) < 1e-9


def test_gyrocompass_recovers_true_heading() -> None:
    """Eq. 3 rederived for FRD: the levelled Earth rate points north (latitude 53.8°)."""
    lat = math.radians(53.8)
    roll, pitch, yaw = _grid()
    q = euler_to_quat(roll, pitch, yaw)
    w = _body(q, EARTH_RATE_RAD_S * np.array([math.cos(lat), 0.0, -math.sin(lat)]))
    psi = heading_from_earth_rate(w, roll, pitch)
    assert np.max(np.abs(wrap_angle(psi - yaw))) < 1e-9


def test_rfu_phone_face_up_top_north_is_zero() -> None:
    """PROTOCOL.md: a phone face up, top edge north, has roll = pitch = yaw = 0."""
    acc_rfu = np.array([[0.0, 0.0, G]])
    # field points north and down; in RFU north is +y (top edge), down is -z (into the table)
    mag_rfu = np.array([[0.0, FIELD_NED[0], -FIELD_NED[2]]])
    f, m = to_frd(acc_rfu, "RFU"), to_frd(mag_rfu, "RFU")
    r, p = tilt_from_accel(f)
    assert abs(r[0]) < 1e-12 and abs(p[0]) < 1e-12
    assert abs(heading_from_mag(m, r, p)[0]) < 1e-12


def test_frames_and_quaternions_round_trip() -> None:
    """Frame maps are inverse pairs; Euler ⇄ quaternion ⇄ matrix agree."""
    for name, m in FRD_FROM_FRAME.items():
        assert np.allclose(FRAME_FROM_FRD[name] @ m, np.eye(3))
        assert abs(np.linalg.det(m) - 1.0) < 1e-12, f"{name} must be right-handed relative to FRD"
    roll, pitch, yaw = _grid()
    q = euler_to_quat(roll, pitch, yaw)
    rpy = quat_to_euler(q)
    assert np.max(np.abs(wrap_angle(rpy[:, 0] - roll))) < 1e-9
    assert np.max(np.abs(rpy[:, 1] - pitch)) < 1e-9
    q2 = matrix_to_quat(quat_to_matrix(q))
    assert np.max(np.abs(np.abs(np.sum(q * q2, axis=1)) - 1.0)) < 1e-12
