"""The paper's 6-state filter against synthetic truth (the paper's Table 2 tests)."""

from __future__ import annotations

import math

import numpy as np

from clients.simulation import SimulatedPhone, simulate
from schemas.messages import RawBatch
from service.core.device import Device, DeviceDefaults
from service.core.measurements import tilt_from_accel
from service.core.paper_filter import PaperFilter, PaperFilterParams
from service.core.rotations import to_frd, wrap_angle

S5 = SimulatedPhone()  # raw pitch σ ≈ 0.063° like the paper's Galaxy S5


def _run(rec, phone: SimulatedPhone = S5, calibrated: bool = True):  # type: ignore[no-untyped-def]
    f = PaperFilter(PaperFilterParams(acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT))
    mag = rec.mag_uT - phone.hard_iron_uT if calibrated else rec.mag_uT
    return f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), to_frd(mag, rec.frame))


def test_static_s5_filtered_sigma_is_a_quarter_of_raw_and_mean_is_kept() -> None:
    """Table 2: static S5, raw pitch σ ≈ 0.063°; filtered σ ≤ ¼ raw σ, mean within 0.005° of the truth."""
    rec = simulate(S5, 60.0, "static", seed=11)
    out = _run(rec)
    settled = slice(int(5 * S5.rate_hz), None)
    raw_pitch = np.degrees(tilt_from_accel(to_frd(rec.acc_m_s2, rec.frame))[1][settled])
    filt_pitch = np.degrees(out.rpy_rad[settled, 1])
    truth = np.degrees(rec.truth_rpy_rad[settled, 1])
    assert 0.055 < raw_pitch.std() < 0.07
    assert filt_pitch.std() <= 0.25 * raw_pitch.std()
    assert abs(filt_pitch.mean() - truth.mean()) < 0.005
    assert abs(np.degrees(out.rpy_rad[settled, 0] - rec.truth_rpy_rad[settled, 0]).mean()) < 0.005


def _step_change(rec, out, axis: int, before: slice, after: slice) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    est = np.degrees(out.rpy_rad[:, axis])
    tru = np.degrees(rec.truth_rpy_rad[:, axis])
    d_est = float(np.degrees(wrap_angle(np.radians(est[after].mean() - est[before].mean()))))
    d_tru = float(tru[after].mean() - tru[before].mean())
    return d_est, d_tru


def test_pitch_step_30_deg_recovered_within_0_1_deg() -> None:
    """A 30° pitch step (paper test 2) is recovered as a change of the mean within 0.1°."""
    rec = simulate(S5, 60.0, "pitch_step", seed=12)
    out = _run(rec)
    r = S5.rate_hz
    d_est, d_tru = _step_change(rec, out, 1, slice(int(10 * r), int(29 * r)), slice(int(35 * r), None))
    assert abs(d_tru - 30.0) < 1e-6
    assert abs(d_est - 30.0) < 0.1


def test_yaw_step_17_deg_recovered_within_0_5_deg() -> None:
    """A 17° yaw step (paper test 3) is recovered as a change of the mean within 0.5°."""
    rec = simulate(S5, 60.0, "yaw_step", seed=13)
    out = _run(rec)
    r = S5.rate_hz
    d_est, d_tru = _step_change(rec, out, 2, slice(int(10 * r), int(29 * r)), slice(int(35 * r), None))
    assert abs(d_tru - 17.0) < 1e-6
    assert abs(d_est - 17.0) < 0.5


def test_yaw_innovation_wraps_at_180_deg() -> None:
    """Yaw near ±180° (measurements jumping between +179.9° and -179.9°) stays near 180°, never swings through 0°."""
    rec = simulate(S5, 20.0, "static", seed=14, attitude=lambda t: __import__("service.core.rotations", fromlist=["x"]).euler_to_quat(0 * t, 0 * t, 0 * t + math.radians(179.95)))
    out = _run(rec)
    err = np.degrees(wrap_angle(out.rpy_rad[:, 2] - math.radians(179.95)))
    assert np.max(np.abs(err[100:])) < 1.0
    assert np.all(out.rpy_rad[:, 2] > -math.pi) and np.all(out.rpy_rad[:, 2] <= math.pi)


def test_roll_wraps_through_180_deg_like_yaw() -> None:
    """A phone rolled over and over about its level forward axis (Euler roll rate = gyro x
    exactly, the paper's design at its best): roll stays in (-180°, 180°] and within 1° of the
    truth through every turn. Unwrapped, the state would run past 180° while the accelerometer
    measures near -180°, and a 360° innovation would drag it back through every angle."""
    from service.core.rotations import euler_to_quat

    rate = math.radians(60.0)

    def rolling(t: np.ndarray) -> np.ndarray:
        roll = rate * np.clip(t - 5.0, 0.0, None)  # still for 5 s (drift and heading), then 60 °/s
        return euler_to_quat(roll, np.zeros_like(t), np.full_like(t, math.radians(40.0)))

    rec = simulate(S5, 35.0, seed=15, attitude=rolling)
    out = _run(rec)
    assert rate * 30.0 > 4.5 * math.pi  # more than two full turns
    assert np.all(out.rpy_rad[:, 0] > -math.pi) and np.all(out.rpy_rad[:, 0] <= math.pi)
    err = np.degrees(wrap_angle(out.rpy_rad[:, 0] - rec.truth_rpy_rad[:, 0]))
    assert np.max(np.abs(err[int(6 * S5.rate_hz) :])) < 1.0


def test_gyro_drift_is_estimated_from_the_first_stationary_samples() -> None:
    """After the init window the drift estimate matches the true bias (FRD) within its 3-σ."""
    rec = simulate(S5, 2.0, "static", seed=15)
    out = _run(rec)
    k = int(0.6 * S5.rate_hz)
    true_bias_frd = to_frd(S5.gyro_bias_rad_s, rec.frame)
    err = np.abs(out.bias_rad_s[k] - true_bias_frd)
    assert np.all(err < 3 * out.bias_sigma_rad_s[k] + 1e-5)
    assert not out.initializing[k] and out.initializing[0]


def _batches(rec, size: int, seq0: int = 0):  # type: ignore[no-untyped-def]
    for i, start in enumerate(range(0, len(rec.t_s), size)):
        sl = slice(start, start + size)
        yield RawBatch(v=1, seq=seq0 + i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame)


def _device_with_calibration() -> Device:
    from service.core.calibration import MagCalibration
    from service.core.device import StoredCalibration

    dev = Device("d", DeviceDefaults(filter="paper"))
    p = dev.filter.params
    p.acc_noise_m_s2, p.gyr_noise_rad_s, p.mag_noise_uT = S5.acc_noise_m_s2, S5.gyr_noise_rad_s, S5.mag_noise_uT
    cal = MagCalibration("hard_iron", S5.hard_iron_uT.copy(), np.eye(3), 50.0)
    dev.set_calibration(StoredCalibration(cal, 1, 0.0), 1)
    return dev


def test_alignment_state_goes_initializing_aligning_aligned_with_honest_start() -> None:
    """Status starts initializing (P0 is not Q: no alignment on the first sample), reaches aligned within 2 s."""
    rec = simulate(S5, 5.0, "static", seed=16)
    dev = _device_with_calibration()
    statuses = [dev.process(b)["status"] for b in _batches(rec, 10)]
    assert statuses[0] == "initializing"
    assert statuses[-1] == "aligned"
    state = dev.state()
    assert state["time_to_align_s"] is not None and 0.3 < state["time_to_align_s"] < 2.0
    assert state["flags"]["mag_calibrated"] is True


def test_gap_degrades_and_reinitialises_then_realigns() -> None:
    """A 2 s hole in the stream gives status degraded, then the device aligns again; drift is kept."""
    a = simulate(S5, 3.0, "static", seed=17)
    b = simulate(S5, 3.0, "static", seed=18, t0_s=5.0)
    dev = _device_with_calibration()
    for batch in _batches(a, 10):
        dev.process(batch)
    assert dev.status == "aligned"
    later = list(_batches(b, 10, seq0=100))
    assert dev.process(later[0])["status"] == "degraded"
    for batch in later[1:]:
        last = dev.process(batch)
    assert last["status"] == "aligned"
    assert dev.gaps == 100 - 30  # seq jumped from 29 to 100
