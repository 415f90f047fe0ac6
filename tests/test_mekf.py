"""The ``mekf`` estimator: synthetic truth through pitch ±90°, static alignment, and
regression thresholds on the BROAD recordings (motion-capture truth)."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from benchmarks.accuracy import held_mag  # a sample-and-hold magnetometer: every nil row repeats the last sample
from benchmarks.faults import calibrated_device, glitched, stream
from clients.simulation import Recording, SimulatedPhone, script_attitude, simulate
from schemas.messages import DeviceInfo, DeviceState, RawBatch
from service.core.calibration import MagCalibration
from service.core.device import Device, DeviceDefaults, StoredCalibration
from service.core.mekf import Mekf, MekfParams
from service.core.rotations import euler_to_quat, from_frd, heading_and_tilt, quat_angle, quat_conjugate, quat_multiply, quat_to_euler, quat_to_matrix, to_frd, wrap_angle
from tests.conftest import DATA

S5 = SimulatedPhone()


def _raw_batches(rec: Recording, size: int = 10) -> Iterator[tuple[int, RawBatch]]:
    """``rec`` as a device streams it: (first sample's index, RawBatch), ``size`` samples each, ``seq`` from 0."""
    for i, start in enumerate(range(0, len(rec.t_s), size)):
        sl = slice(start, start + size)
        yield start, RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame)


def _calibrate_s5(dev: Device) -> None:
    """Give ``dev`` the simulated S5's own calibration (its hard-iron offset, revision 1)."""
    dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", S5.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)


def _hinted(phone: SimulatedPhone) -> MekfParams:
    return MekfParams(acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT)


def test_rotation_through_pitch_plus_minus_90_deg_stays_within_1_deg() -> None:
    """A phone pitched smoothly through +90° and -90° and back (gimbal lock for Euler filters): after
    the 5 s start the quaternion error stays below 1°."""
    amp = math.radians(120.0)

    def attitude(t: np.ndarray) -> np.ndarray:
        return euler_to_quat(np.zeros_like(t), np.zeros_like(t), np.full_like(t, math.radians(30.0)))

    def through_the_pole(t: np.ndarray) -> np.ndarray:
        # rotate about body y (pitch) by ±120°: passes both poles; a smooth sine keeps the rate moderate
        angle = amp * np.sin(2 * np.pi * t / 20.0) * np.clip(t / 5.0, 0.0, 1.0)
        q_pitch = np.stack([np.cos(angle / 2), np.zeros_like(t), np.sin(angle / 2), np.zeros_like(t)], axis=1)
        return quat_multiply(attitude(t), q_pitch)

    rec = simulate(S5, 60.0, seed=21, attitude=through_the_pole)
    f = Mekf(_hinted(S5))
    mag = rec.mag_uT - S5.hard_iron_uT
    out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), to_frd(mag, rec.frame))
    assert out.q is not None
    err = np.degrees(quat_angle(quat_multiply(out.q, quat_conjugate(rec.truth_q))))
    pitch = np.degrees(np.abs(np.arcsin(np.clip(2 * (rec.truth_q[:, 0] * rec.truth_q[:, 2] - rec.truth_q[:, 3] * rec.truth_q[:, 1]), -1, 1))))
    assert pitch.max() > 89.0  # the trajectory really goes through the poles
    assert err[int(5 * S5.rate_hz) :].max() < 1.0


def test_static_alignment_under_1_s_with_honest_covariance() -> None:
    """Static S5-like phone, calibrated: aligned in under 1 s, and the true error lies within the published 3σ."""
    rec = simulate(S5, 4.0, "static", seed=22)
    dev = Device("d", DeviceDefaults())
    dev.apply_info(DeviceInfo(v=1, frame="RFU", acc_noise_m_s2=S5.acc_noise_m_s2, gyr_noise_rad_s=S5.gyr_noise_rad_s, mag_noise_uT=S5.mag_noise_uT, filter="mekf"))
    _calibrate_s5(dev)
    for _, batch in _raw_batches(rec):
        att = dev.process(batch)
    state = dev.state()
    assert att["filter"] == "mekf" and state["status"] == "aligned"
    assert state["time_to_align_s"] is not None and state["time_to_align_s"] < 1.0
    cov = np.array(att["cov"][-1]).reshape(3, 3)
    err = np.array(att["rpy"][-1]) - rec.truth_rpy_rad[-1]
    assert np.all(np.abs(err) <= 3 * np.sqrt(np.diag(cov)))
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_an_accelerometer_bias_the_device_declares_is_in_the_published_tilt(estimator: str) -> None:
    """A static phone whose accelerometer is 0.03 / -0.02 / 0.01 m/s² off (RFU; a few mg, a
    calibrated phone's): no estimator can level it better than that bias over g, since at rest
    a tilt and a bias look the same, so roll and pitch are 0.18° and 0.12° off whatever the
    filter does. The covariance of the sensors' noise alone claims 0.01° and `aligned`; with
    DeviceInfo `acc_bias_m_s2` 0.03 the published tilt σ is 0.03 m/s² / g = 0.175°, every
    error lies within its 2σ, and the device never reads `aligned` at the default 0.1°, for which
    it gets a note (the service's log says it once)."""
    phone = replace(S5, acc_bias_m_s2=np.array([0.03, -0.02, 0.01]))
    rec = simulate(phone, 20.0, "static", seed=31)
    later = rec.t_s > 10.0
    runs = {}
    for hint in (None, 0.03):
        dev = Device("d", DeviceDefaults())
        dev.apply_info(DeviceInfo(v=1, frame="RFU", acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT, filter=estimator, acc_bias_m_s2=hint))
        _calibrate_s5(dev)
        rows = [(dev.process(batch), start) for start, batch in _raw_batches(rec)]
        err = np.concatenate([np.array(a["rpy"]) - rec.truth_rpy_rad[start : start + len(a["t"])] for a, start in rows])[later]
        sig = np.sqrt(np.concatenate([np.array(a["cov"])[:, [0, 4, 8]] for a, _ in rows]))[later]
        runs[hint] = (np.degrees(np.abs(err[:, :2])), np.degrees(sig[:, :2]), {a["status"] for a, _ in rows})
        # the device is told why it will not align (the service logs its notes)
        assert any("never aligned" in note for note in dev.notes) == (hint is not None), dev.notes
    # the bias' tilt for a phone lying face up, within 10 %: roll (about FRD x, the top edge) is
    # RFU x's bias over g, pitch RFU y's
    tilt_true = np.degrees(np.array([0.03, 0.02]) / 9.80665)
    for hint, (err, _, _) in runs.items():
        assert np.allclose(np.median(err, axis=0), tilt_true, rtol=0.1), (hint, np.median(err, axis=0))
    err, sig, statuses = runs[None]
    assert np.all(sig < 0.05) and np.mean(err <= 2.0 * sig) < 0.05 and "aligned" in statuses  # the noise alone: overconfident
    err, sig, statuses = runs[0.03]
    assert np.allclose(sig, np.degrees(0.03 / 9.80665), rtol=0.05) and np.all(err <= 2.0 * sig) and "aligned" not in statuses


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_without_a_calibration_the_published_yaw_is_not_known(estimator: str) -> None:
    """RawBatch mag is uncalibrated (PROTOCOL.md): until the device has a calibration, the heading
    carries its unknown hard-iron offset (here 32/-18/41 µT against a 19 µT horizontal field),
    so the published yaw σ says "not known" (> 100°) while roll and pitch align as usual
    (``aligned`` leaves yaw out); with a calibration the same phone's yaw σ is below 2°."""
    rec = simulate(S5, 4.0, "static", seed=22)
    sigma_yaw = {}
    for label in ("none", "calibrated"):
        dev = Device("d", DeviceDefaults())
        dev.apply_info(DeviceInfo(v=1, frame="RFU", acc_noise_m_s2=S5.acc_noise_m_s2, gyr_noise_rad_s=S5.gyr_noise_rad_s, mag_noise_uT=S5.mag_noise_uT, filter=estimator))
        if label == "calibrated":
            _calibrate_s5(dev)
        for _, batch in _raw_batches(rec):
            att = dev.process(batch)
        assert dev.state()["status"] == "aligned", label
        cov = np.array(att["cov"][-1]).reshape(3, 3)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert att["flags"]["mag_calibrated"] == (label == "calibrated")
        sigma_yaw[label] = math.degrees(math.sqrt(cov[2, 2]))
    assert sigma_yaw["none"] > 100.0 and sigma_yaw["calibrated"] < 2.0, sigma_yaw


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_calibration_that_arrives_while_the_device_streams_is_used_from_the_next_batch(estimator: str) -> None:
    """A phone streams its raw field (hard-iron offset 32/-18/41 µT) while it waves, and its
    calibration arrives after 10 s, as a ``finish``, ``fit``, ``set`` or automatic one does: the
    field is used in every batch from then on, and the heading follows at once. Before, the
    disturbance detector kept the reference it had learned from the raw field, so the
    calibrated field looked disturbed: ``mekf`` used it only after 20 s (when a steady new field
    becomes the reference) and ``paper`` not at all in 30 s, and their heading error was 141°
    and 99° RMS over 12-40 s. Now ``mekf`` takes the first calibrated heading as it is and
    learns its gyro bias afresh (0.94° RMS; 0.27° calibrated from the start), and ``paper``'s
    heading is that of the same phone calibrated from the start (4.44° against 4.46°)."""
    rec = simulate(S5, 40.0, "wave", seed=5)

    def run(t_cal: float) -> tuple[np.ndarray, list[bool]]:
        dev = Device("d", DeviceDefaults())
        dev.apply_info(DeviceInfo(v=1, frame="RFU", filter=estimator))
        q, used = [], []
        for start, batch in _raw_batches(rec):
            if rec.t_s[start] >= t_cal and dev.calibration is None:
                _calibrate_s5(dev)
            att = dev.process(batch)
            q.extend(att["q"])
            if rec.t_s[start] >= t_cal:
                used.append(att["flags"]["mag_used"])
        err = quat_multiply(np.asarray(q), quat_conjugate(rec.truth_q))
        heading = np.degrees(heading_and_tilt(err)[0])
        return heading[(rec.t_s >= 12.0) & (rec.t_s < 40.0)], used

    heading, used = run(10.0)
    assert all(used), f"field used in {sum(used)} of {len(used)} batches after the calibration"
    rms = math.sqrt(np.mean(heading**2))
    if estimator == "mekf":
        assert rms < 1.5, rms
    else:
        from_start = math.sqrt(np.mean(run(0.0)[0] ** 2))
        assert abs(rms - from_start) < 0.5, (rms, from_start)


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_device_that_restarts_elsewhere_uses_the_field_there_at_once(estimator: str) -> None:
    """A calibrated phone streams 10 s where the field dips 68° (Poland), then restarts (seq 0)
    where it dips 58°, 10° more than the disturbance limit of 8°: the field there is used from
    the restart on, since a restarted device may be anywhere. Before, the dip learned at the
    first place was kept through the restart, and the new field was taken for a disturbance:
    ``mekf`` used it only after 20 s (a steady new field becoming the reference), ``paper``
    never."""
    here = replace(S5, field_ned_uT=50.0 * np.array([math.cos(math.radians(68.0)), 0.0, math.sin(math.radians(68.0))]))
    there = replace(S5, field_ned_uT=50.0 * np.array([math.cos(math.radians(58.0)), 0.0, math.sin(math.radians(58.0))]))
    dev = Device("d", DeviceDefaults())
    dev.apply_info(DeviceInfo(v=1, frame="RFU", filter=estimator))
    _calibrate_s5(dev)
    used: dict[str, list[bool]] = {}
    for label, phone, seconds in (("here", here, 10.0), ("there", there, 10.0)):
        rec = simulate(phone, seconds, "wave", seed=7)
        used[label] = []
        for _, batch in _raw_batches(rec):
            att = dev.process(batch)
            used[label].append(att["flags"]["mag_used"])
    assert all(used["here"][1:]) and all(used["there"][1:]), {k: sum(v) for k, v in used.items()}


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_field_no_earth_could_have_is_not_used(estimator: str) -> None:
    """A phone's raw magnetometer with a hard-iron offset like the tyrex Nexus 5's (the first
    bias row Android gives: 58/-74/411 µT, so the field reads about 420 µT) streams without a
    calibration while the phone waves, its gyro 3 °/s off about z. No Earth field is stronger
    than 67 µT: the field is flagged disturbed and never used, and with a calibration of the
    same offset it is used. Before, ``mekf`` took its nearly fixed heading for a heading
    and learned a false bias from it: tilt RMS 1.13°, z bias 0.58 °/s off at a published σ of
    0.04 °/s; now 0.44° and 0.04 °/s at σ 0.14 °/s."""
    phone = replace(S5, hard_iron_uT=np.array([57.8, -73.7, 411.0]), gyro_bias_rad_s=np.radians([0.5, -0.3, 3.0]))
    rec = simulate(phone, 60.0, "wave", seed=3)
    for label in ("none", "calibrated"):
        dev = Device("d", DeviceDefaults())
        dev.apply_info(DeviceInfo(v=1, frame="RFU", filter=estimator))
        if label == "calibrated":
            dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)
        used, disturbed, q = [], [], []
        for _, batch in _raw_batches(rec):
            att = dev.process(batch)
            used.append(att["flags"]["mag_used"])
            disturbed.append(att["flags"]["mag_disturbed"])
            q.extend(att["q"])
        if label == "none":
            assert not any(used) and all(disturbed[1:]), (sum(used), sum(disturbed))
        else:
            assert all(used[1:]) and not any(disturbed), (sum(used), sum(disturbed))
        if estimator == "mekf" and label == "none":
            err = quat_multiply(np.asarray(q), quat_conjugate(rec.truth_q))
            tilt = np.degrees(heading_and_tilt(err)[1])[rec.t_s > 5.0]
            bias_err = np.degrees(np.asarray(att["gyro_bias"]) - phone.gyro_bias_rad_s)  # both in the device's axes
            bias_sigma = np.degrees(np.asarray(att["gyro_bias_sigma"]))
            assert math.sqrt(np.mean(tilt**2)) < 0.6, math.sqrt(np.mean(tilt**2))
            assert np.all(np.abs(bias_err) < 3.0 * bias_sigma + 0.05), (bias_err, bias_sigma)


def test_a_walkers_phone_regression() -> None:
    """A phone carried by a walker who texts (``clients.simulation.walking``: 1.4 m/s, a turn of
    90-180° every 6 s at up to 90 °/s, step bounce and sway), from a cold start with its gyro
    3 °/s off about z: the hard case of carried devices. Through a turn the walker accelerates
    by v ψ̇ toward its centre (2.2 m/s², 13° of apparent tilt at the peak), and the low-passed
    accelerometer, bounded by a hand-held device's velocity, reads part of it as tilt; at the
    field's 68° dip a tilt error is 2.5 times as large a heading error. Reached when written:
    tilt RMS 1.83° and heading RMS 3.44° with the field, tilt 2.15° without (docs/CONSISTENCY.md,
    "Checked in session 18", for what was tried); since session 21's dip gate, which no longer
    calls the field read through the walker's tilt error disturbed, 1.79° and 3.73° with it;
    since session 24's walker's field (its slowly varying error changes over 2 m, 1.4 s at the
    walker's speed, so the field is trusted more while walking), 1.52° and 3.05°. The
    thresholds are 1.1 × these."""
    from clients.simulation import walking

    phone = replace(S5, acc_noise_m_s2=0.03, gyr_noise_rad_s=0.002, gyro_bias_rad_s=np.radians([0.5, -0.3, 3.0]))
    attitude, acceleration = walking()
    rec = simulate(phone, 90.0, attitude=attitude, acceleration_ned=acceleration, seed=1)
    later = rec.t_s > 10.0
    for label, mag, tilt_max, heading_max in (("field", to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame), 1.1 * 1.52, 1.1 * 3.05), ("no field", None, 1.1 * 2.15, None)):
        out = Mekf().process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
        assert out.q is not None
        err = quat_multiply(out.q, quat_conjugate(rec.truth_q))[later]
        heading, tilt = np.degrees(heading_and_tilt(err))
        rms = (math.sqrt(np.mean(tilt**2)), math.sqrt(np.mean(heading**2)))
        assert rms[0] < tilt_max, (label, rms)
        if heading_max is not None:
            assert rms[1] < heading_max, (label, rms)


@pytest.mark.parametrize("rate_hz", [25.0, 100.0])
def test_a_walkers_phone_reads_as_walking_and_its_published_tilt_carries_the_turns(rate_hz: float) -> None:
    """A walker accelerates the phone by v ψ̇ through each turn (1.4 m/s at up to 90 °/s: 2.2
    m/s², 13° of apparent tilt), which the gains take partly for tilt. The phone reads as carried
    by a walker (its specific force's strength periodic at the step, ``mekf_kernel._gait``) from
    its first two windows (3 s) on, at a phone's rates and a slow one's, and the published covariance
    carries the turns' acceleration: the roll and pitch errors within 2σ on 100 % of
    the rows after 10 s (3 seeds, 60 s, at 25 and 100 Hz), against 33-35 % with
    ``walk_speed_m_s`` 0, as before the gait was read; with the field trusted more while walking
    ("A walker's field"), the tilt is 1.70-1.75° RMS against 1.97-2.04°. A still, a waved and a
    tumbled phone never read as walking."""
    from clients.simulation import walking

    phone = replace(S5, rate_hz=rate_hz, acc_noise_m_s2=0.03, gyr_noise_rad_s=0.002, gyro_bias_rad_s=np.radians([0.5, -0.3, 3.0]))
    attitude, acceleration = walking()
    for seed in (1, 2, 3):
        rec = simulate(phone, 60.0, attitude=attitude, acceleration_ned=acceleration, seed=seed)
        later = rec.t_s > 10.0
        mag = to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame)
        within, qs = {}, {}
        for speed in (1.4, 0.0):
            est = Mekf(MekfParams(walk_speed_m_s=speed))
            out = est.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
            assert out.q is not None and out.cov_rad2 is not None
            walking_now, walked_s = est.walking
            assert walking_now and walked_s > 0.9 * 60.0 - 3.0, (seed, est.walking)  # from its first two windows (3 s) on
            e = np.asarray(wrap_angle(quat_to_euler(out.q) - quat_to_euler(rec.truth_q)))[later, :2]
            sigma = np.sqrt(np.stack([out.cov_rad2[:, 0, 0], out.cov_rad2[:, 1, 1]], axis=1))[later]
            within[speed] = float(np.mean(np.abs(e) <= 2.0 * sigma)) * 100.0
            qs[speed] = out.q
        # the field trusted more while walking (its error changes over metres): the tilt no worse
        tilt = {k: math.sqrt(np.mean(np.degrees(heading_and_tilt(quat_multiply(v, quat_conjugate(rec.truth_q)))[1][later]) ** 2)) for k, v in qs.items()}
        assert tilt[1.4] < tilt[0.0], (seed, tilt)
        assert within[1.4] >= 95.0 and within[0.0] < 70.0, (seed, within)
    for script in ("static", "wave", "tumble"):
        rec = simulate(replace(S5, rate_hz=rate_hz), 30.0, script, seed=1)
        est = Mekf()
        est.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), to_frd(rec.mag_uT - S5.hard_iron_uT, rec.frame))
        assert est.walking == (False, 0.0), (script, est.walking)


def test_device_state_says_whether_the_device_reads_as_walking() -> None:
    """DeviceState ``walking`` (an addition): true for a walker's phone streamed through a
    ``Device`` once its first window has been read, false for a still phone, and for ``paper``."""
    from clients.simulation import walking

    attitude, acceleration = walking()
    walker = simulate(S5, 8.0, attitude=attitude, acceleration_ned=acceleration, seed=1)
    for rec, estimator, expected in ((walker, "mekf", True), (simulate(S5, 8.0, "static", seed=1), "mekf", False), (walker, "paper", False)):
        dev = Device("d", DeviceDefaults(filter=estimator))
        _calibrate_s5(dev)
        stream(dev, rec)
        assert dev.filter_name == estimator
        state = DeviceState.model_validate(dev.state())
        assert state.walking is expected, (estimator, state)


def test_the_dip_gate_tells_a_tilt_still_uncertain_from_a_disturbed_field() -> None:
    """The disturbance detector reads the field's dip through the filter's tilt, so its gate
    widens by ``mag_dip_sigmas`` σ of what the tilt's published error makes of the dip. A
    walker's phone from a cold start, whose field is never disturbed: flagged ``mag_disturbed``
    on 5.7-9.0 % of its rows (56-62 % of its first 5 s before the widening, 19-20 % of all).
    A still phone whose field's dip alone changes by 12° for 10 s (a steel beam; its strength
    the same): flagged on that whole stretch, its heading held meanwhile, and the field used
    again once it is back."""
    from clients.simulation import walking

    for seed in (1, 2, 3):
        attitude, acceleration = walking()
        rec = simulate(S5, 30.0, seed=seed, attitude=attitude, acceleration_ned=acceleration)
        _, _, _, _, flags = stream(calibrated_device(S5), rec)
        flagged = np.array([f["mag_disturbed"] for f in flags])
        assert flagged.mean() < 0.12 and flagged[:500].mean() < 0.3, (seed, flagged.mean(), flagged[:500].mean())
    dip = math.radians(68.0 - 12.0)
    beam = replace(S5, field_ned_uT=50.0 * np.array([math.cos(dip), 0.0, math.sin(dip)]))
    rec, bent = simulate(S5, 30.0, "static", seed=4), simulate(beam, 30.0, "static", seed=4)
    t = rec.t_s - rec.t_s[0]
    during = (t >= 10.0) & (t < 20.0)
    rec.mag_uT[during] = bent.mag_uT[during]
    t_out, q, _, _, flags = stream(calibrated_device(S5), rec)
    flagged = np.array([f["mag_disturbed"] for f in flags])
    used = np.array([f["mag_used"] for f in flags])
    t_out = t_out - t_out[0]
    assert flagged[(t_out > 10.1) & (t_out < 20.0)].all() and not flagged[(t_out > 3.0) & (t_out < 10.0)].any()
    assert not flagged[t_out > 20.2].any() and used[t_out > 20.2].all()
    heading, _ = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
    assert np.degrees(np.abs(heading[t_out > 3.0])).max() < 2.0, np.degrees(np.abs(heading[t_out > 3.0])).max()


def test_a_disturbed_field_never_tilts_roll_and_pitch() -> None:
    """A strong field disturbance (a magnet): roll and pitch stay as accurate as without any magnetometer."""
    rec = simulate(S5, 30.0, "wave", seed=23)
    mag = rec.mag_uT - S5.hard_iron_uT
    bad = mag.copy()
    bad[len(bad) // 3 :] += np.array([60.0, -40.0, 30.0])  # a magnet stuck on the case after 10 s
    runs = {}
    for label, m in (("none", None), ("bad", bad)):
        f = Mekf(_hinted(S5))
        out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), None if m is None else to_frd(m, rec.frame))
        runs[label] = (out, np.degrees(np.abs(out.rpy_rad[:, :2] - rec.truth_rpy_rad[:, :2])).max(axis=0))
        if label == "bad":
            assert out.mag_disturbed
    assert np.all(runs["bad"][1] <= runs["none"][1] + 0.05)


def _swing(t: np.ndarray) -> np.ndarray:
    """A phone swung about every axis, up to ≈190 °/s."""
    return euler_to_quat(0.6 * np.sin(2 * np.pi * 0.8 * t), 0.4 * np.sin(2 * np.pi * 0.6 * t + 1.0), 0.4 + 0.5 * np.sin(2 * np.pi * 0.3 * t))


def test_dropped_rows_cost_the_attitude_almost_nothing() -> None:
    """A phone swung at up to ≈190 °/s whose stream loses 30 % of its rows at random: the step
    over a gap integrates the rate halfway between the rows either side of it, so the attitude
    error stays within 1.2 × that of the full stream (0.57° RMS after the first 10 s; holding the
    later row's rate over the whole gap, as before, gave 2.52°)."""

    phone = SimulatedPhone(rate_hz=100.0, mag_rate_hz=50.0)
    rec = simulate(phone, 60.0, seed=7, attitude=_swing)
    rms = {}
    for lost in (0.0, 0.3):
        keep = np.random.default_rng(3).random(len(rec.t_s)) >= lost
        keep[0] = True
        out = Mekf(_hinted(phone)).process(
            rec.t_s[keep],
            to_frd(rec.acc_m_s2[keep], rec.frame),
            to_frd(rec.gyr_rad_s[keep], rec.frame),
            to_frd(rec.mag_uT[keep] - phone.hard_iron_uT, rec.frame),
        )
        assert out.q is not None
        err = np.degrees(quat_angle(quat_multiply(out.q, quat_conjugate(rec.truth_q[keep]))))[rec.t_s[keep] > 10.0]
        rms[lost] = float(np.sqrt(np.mean(err**2)))
    assert np.degrees(np.abs(rec.gyr_rad_s).max()) > 150.0  # fast enough for a lost row to matter
    assert rms[0.3] < 1.2 * rms[0.0], rms


def test_one_odd_step_does_not_change_the_filters_timing() -> None:
    """A row stamped 10 µs after the one before it (a sensor that delivers a sample twice) early in
    a fast swing: the sample period the filter tracks (for rows a stream drops) is a median, so
    the rest of the run is the clean run's (an estimate of the period as the shortest step seen
    took every later step for one over dropped rows: the attitude then differed by up to 1.6°)."""

    phone = SimulatedPhone(rate_hz=100.0, mag_rate_hz=50.0)
    rec = simulate(phone, 30.0, seed=7, attitude=_swing)
    mag = rec.mag_uT - phone.hard_iron_uT

    def run(t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, m: np.ndarray) -> np.ndarray:
        out = Mekf(_hinted(phone)).process(t, to_frd(acc, rec.frame), to_frd(gyr, rec.frame), to_frd(m, rec.frame))
        assert out.q is not None
        return out.q

    clean = run(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, mag)
    i = 200  # 2 s in
    twice = run(
        np.insert(rec.t_s, i + 1, rec.t_s[i] + 1e-5),
        np.insert(rec.acc_m_s2, i + 1, rec.acc_m_s2[i], axis=0),
        np.insert(rec.gyr_rad_s, i + 1, rec.gyr_rad_s[i], axis=0),
        np.insert(mag, i + 1, np.nan, axis=0),
    )
    diff = np.degrees(quat_angle(quat_multiply(clean, quat_conjugate(np.delete(twice, i + 1, axis=0)))))
    assert diff[i + 1 :].max() < 0.05, diff.max()
    err = np.degrees(quat_angle(quat_multiply(clean, quat_conjugate(rec.truth_q))))
    assert np.sqrt(np.mean(err[rec.t_s > 10.0] ** 2)) < 1.0  # and the clean run itself is right


def test_a_continuous_roll_reads_the_accelerometer_half_a_step_back() -> None:
    """A phone at 50 Hz rolling on at 180 °/s for 30 s, whose accelerometer sample belongs to the
    middle of its step (as an IMU whose samples average over their step delivers): the filter reads
    it in the attitude half a step back, so the error stays below 1° RMS after the first 10 s
    (0.57°; read in the attitude at the end of the step, as before session 14, it was 4.12°).
    A swing back and forth averages this timing error out; a roll one way does not."""
    rate = math.radians(180.0)

    def rolling(t: np.ndarray) -> np.ndarray:
        angle = rate * t
        q_roll = np.stack([np.cos(angle / 2), np.sin(angle / 2), np.zeros_like(t), np.zeros_like(t)], axis=1)
        return quat_multiply(euler_to_quat(np.zeros_like(t), np.full_like(t, 0.3), np.full_like(t, 0.5)), q_roll)

    phone = SimulatedPhone(rate_hz=50.0, mag_rate_hz=25.0)
    rec = simulate(phone, 30.0, seed=5, attitude=rolling)
    out = Mekf(_hinted(phone)).process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame))
    assert out.q is not None
    err = np.degrees(quat_angle(quat_multiply(out.q, quat_conjugate(rec.truth_q))))[rec.t_s > 10.0]
    assert np.sqrt(np.mean(err**2)) < 1.0, np.sqrt(np.mean(err**2))


@pytest.mark.parametrize("delay_s", [0.0, 0.04])
def test_a_late_magnetometer_is_learned_and_compensated(delay_s: float) -> None:
    """A magnetometer that reads the field 40 ms behind its time stamp (a part's low-pass and
    read-out; the BROAD sensor's is 10-15 ms): the filter learns the delay from its heading
    innovations while the phone waves, to within 5 ms, and its attitude error falls well below
    the same filter's with the delay held at zero. A magnetometer on time is learned as on time
    and costs nothing."""
    phone = SimulatedPhone(mag_delay_s=delay_s)
    rec = simulate(phone, 60.0, "wave", seed=2)
    mag = to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame)
    later = rec.t_s > 20.0
    rms, learned = {}, {}
    for label, sigma_s in (("held at 0", 0.0), ("learned", MekfParams().mag_delay_sigma_s)):
        params = _hinted(phone)
        params.mag_delay_sigma_s = sigma_s
        f = Mekf(params)
        out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
        assert out.q is not None
        err = np.degrees(quat_angle(quat_multiply(out.q, quat_conjugate(rec.truth_q))))
        rms[label] = float(np.sqrt(np.mean(err[later] ** 2)))
        learned[label] = f.mag_delay_s
    assert learned["held at 0"] == 0.0
    assert abs(learned["learned"] - delay_s) < 0.005, learned
    if delay_s > 0:
        assert rms["learned"] < 0.6 * rms["held at 0"], rms  # 0.09° against 0.21° when written
    else:
        assert rms["learned"] < rms["held at 0"] + 0.02, rms


def test_a_device_learns_its_magnetometer_delay_and_relearns_it_after_a_new_calibration() -> None:
    """Through ``Device`` (as the service runs it): a calibrated phone whose magnetometer is 40 ms
    late has its delay learned from the stream; a new calibration changes the field the filter
    sees, so the delay is learned afresh from it."""
    phone = SimulatedPhone(mag_delay_s=0.04)
    rec = simulate(phone, 40.0, "wave", seed=5)
    dev = Device("late", DeviceDefaults(filter="mekf"))
    dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)
    for i in range(0, len(rec.t_s), 100):
        sl = slice(i, i + 100)
        dev.process(RawBatch(v=1, seq=i // 100, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame))
    assert isinstance(dev.filter, Mekf)
    assert abs(dev.filter.mag_delay_s - 0.04) < 0.005, dev.filter.mag_delay_s
    dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT + 1.0, np.eye(3), 50.0), 2, 0.0), 2)
    assert dev.filter.mag_delay_s == MekfParams().mag_delay_s


def _field_turned(truth_q: np.ndarray, mag_frd: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """The body-frame field with its heading turned by ``angle_rad`` about the NED down axis at
    the true attitude ``truth_q`` (ned_from_body): strength and dip unchanged, nothing to detect."""
    c = quat_to_matrix(truth_q)
    zeros = np.zeros_like(angle_rad)
    rz = quat_to_matrix(euler_to_quat(zeros, zeros, angle_rad))
    return np.einsum("nji,njk,nkl,nl->ni", c, rz, c, mag_frd)  # body ← NED, turned about down, NED ← body


@pytest.mark.parametrize("field_drift_deg_s", [0.0, 0.33])
def test_a_steady_one_way_turn_teaches_no_delay(field_drift_deg_s: float) -> None:
    """A phone turning one way at 29 °/s for a minute, its magnetometer on time, the field's
    heading either true or drifting by 0.33 °/s (strength and dip unchanged: undetected). The
    heading innovations then carry a steady offset while ``∂y/∂Δ`` is steady too; the delay's
    fit sees both high-passed, so it learns no delay (< 5 ms; 0.0-0.7 ms when written). Without
    the high-pass it learned 25-34 ms on the true field (tilt-and-heading error 1.0-1.3° against
    0.25-0.30°) and 39-48 ms on the drifting one."""

    def attitude(t: np.ndarray) -> np.ndarray:
        return euler_to_quat(0.2 + 0.15 * np.sin(1.3 * t), 0.1 + 0.1 * np.sin(0.9 * t + 1.0), 0.5 * t)

    rec = simulate(S5, 60.0, seed=1, attitude=attitude)
    mag = to_frd(rec.mag_uT - S5.hard_iron_uT, rec.frame)
    has = np.isfinite(mag[:, 0])
    mag[has] = _field_turned(rec.truth_q[has], mag[has], np.radians(field_drift_deg_s) * rec.t_s[has])
    f = Mekf(_hinted(S5))
    out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
    assert f.mag_delay_s < 0.005, f.mag_delay_s
    if field_drift_deg_s == 0.0:
        assert out.q is not None
        err = np.degrees(quat_angle(quat_multiply(out.q, quat_conjugate(rec.truth_q))))
        assert np.sqrt(np.mean(err[rec.t_s > 20.0] ** 2)) < 0.5


def test_a_magnetometer_update_itself_never_moves_roll_and_pitch() -> None:
    """One sample processed twice from the same state (a waving phone, mid-motion): with a field
    whose heading is 40° wrong (strength and dip right, so it is used) and with no field. The
    yaw differs; roll and pitch come out identical (the update's gain on them is zero, and a
    correction about the NED down axis leaves them unchanged)."""
    rec = simulate(S5, 12.0, "wave", seed=3)
    acc, gyr = to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame)
    mag = to_frd(rec.mag_uT - S5.hard_iron_uT, rec.frame)
    f = Mekf(_hinted(S5))
    k = int(np.flatnonzero(np.isfinite(mag[:, 0]) & (rec.t_s > 10.0))[0])
    f.process(rec.t_s[:k], acc[:k], gyr[:k], mag[:k])
    wrong = _field_turned(rec.truth_q[k : k + 1], mag[k : k + 1], np.radians([40.0]))
    outs = {}
    for label, m in (("wrong field", wrong), ("no field", np.full((1, 3), np.nan))):
        g = copy.deepcopy(f)
        outs[label] = g.process(rec.t_s[k : k + 1], acc[k : k + 1], gyr[k : k + 1], m)
    assert bool(outs["wrong field"].mag_used[0]) and not bool(outs["no field"].mag_used[0])
    rpy_wrong, rpy_none = outs["wrong field"].rpy_rad[0], outs["no field"].rpy_rad[0]
    assert abs(rpy_wrong[2] - rpy_none[2]) > math.radians(0.01)  # the field did correct the yaw
    assert np.allclose(rpy_wrong[:2], rpy_none[:2], rtol=0.0, atol=1e-12), np.degrees(rpy_wrong[:2] - rpy_none[:2])


def test_an_undetected_heading_error_tilts_roll_and_pitch_by_little() -> None:
    """A field whose heading turns 30° over 20 s with its strength and dip unchanged (nothing to
    detect) while the phone waves: the magnetometer update has no gain on roll and pitch, but
    the gyro bias it teaches tilts them a little once the phone turns. Bounded here: tilt RMS
    0.35 / 0.26° against 0.13 / 0.15° with no magnetometer when written. (The accelerometer
    holds the tilt in this motion: with the update's tilt gain unfrozen the bound holds too.)"""
    rec = simulate(S5, 60.0, "wave", seed=23)
    mag = to_frd(rec.mag_uT - S5.hard_iron_uT, rec.frame)
    turned = _field_turned(rec.truth_q, mag, np.radians(30.0) * np.clip((rec.t_s - 10.0) / 20.0, 0.0, 1.0))
    later = rec.t_s > 5.0
    rms = {}
    for label, m in (("none", None), ("turned", turned)):
        out = Mekf(_hinted(S5)).process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), m)
        err = np.degrees(np.abs(out.rpy_rad[later, :2] - rec.truth_rpy_rad[later, :2]))
        rms[label] = np.sqrt(np.mean(err**2, axis=0))
        if label == "turned":
            assert not out.mag_disturbed and err.max() < 1.2, err.max(axis=0)
    assert np.all(rms["turned"] < 0.5) and np.all(rms["none"] < 0.2), rms


@dataclass
class _Run:
    """One stream of ``_glitch_runs``: row times from the start (s), true heading and tilt error
    (°), published covariance, statuses, whether the row's batch read ``flags.attitude_reset``,
    and the device (its estimator's counts and its notes)."""

    t: np.ndarray
    heading_deg: np.ndarray
    tilt_deg: np.ndarray
    cov: np.ndarray
    status: list[str]
    reset: np.ndarray
    dev: Device

    def reset_batches(self) -> list[tuple[float, float]]:
        """The first and the last row time of each run of rows whose batch read ``attitude_reset``."""
        edges = np.flatnonzero(np.diff(np.concatenate([[0], self.reset.astype(np.int8), [0]])))
        return [(float(self.t[a]), float(self.t[b - 1])) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _glitch_runs(script: str, seed: int, length_s: float, without: MekfParams) -> dict[str, _Run]:
    """A calibrated S5 phone running ``script``, with ``benchmarks/faults.py``'s glitch at 15 s
    ("check": the defaults; "no check": ``without``) and without it ("clean")."""
    rec = simulate(S5, length_s, script, seed=seed)
    knocked = glitched(rec, 15.0)
    runs = {}
    for label, r, params in (("check", knocked, MekfParams()), ("no check", knocked, without), ("clean", rec, MekfParams())):
        dev = calibrated_device(S5, params)
        t, q, cov, status, flags = stream(dev, r)
        heading, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(r.truth_q)))
        assert isinstance(dev.filter, Mekf)
        reset = np.array([f["attitude_reset"] for f in flags])
        runs[label] = _Run(t - t[0], np.degrees(np.abs(heading)), np.degrees(np.abs(tilt)), cov, status, reset, dev)
    return runs


def test_a_heading_the_gyro_carried_wrong_is_taken_from_the_field_again() -> None:
    """A static, calibrated phone whose gyro glitches at 15 s turns its estimate by ≈ 60°. The
    accelerometer levels it again once the phone reads at rest, but the heading only the field
    can correct. Without the heading check the field pulls it back at its τ while the published
    σ calls it right (36° off at 1.4°, reading aligned); with it, the field's heading is taken
    again once it has disagreed beyond the gate for ``mag_fault_s`` (1.2° off 5 s after the
    glitch when written, against 29.0° without), and while it waits the covariance carries the
    disagreement, so no row reads aligned far off. The same phone without the glitch never
    trips the check."""
    raw = _glitch_runs("static", 8, 30.0, MekfParams(mag_fault_s=0.0))
    runs, notes = {}, {}
    for label, run in raw.items():
        assert isinstance(run.dev.filter, Mekf)
        runs[label] = (run.t, run.heading_deg, np.degrees(np.sqrt(run.cov[:, 2, 2])), run.status, run.dev.filter.heading_resets[0])
        notes[label] = list(run.dev.notes)  # what the service would log about the device
        off = np.array([s == "aligned" for s in run.status]) & (run.heading_deg > 5.0)
        # while the check waits its second the covariance carries the disagreement: never aligned far off
        assert (off.sum() == 0) if label != "no check" else (off.sum() > 5 * S5.rate_hz), (label, off.sum())
    t, err, _, status, faults = runs["check"]
    assert err[(t > 15.1) & (t < 16.0)].max() > 20.0  # the glitch did turn the estimate
    assert faults == 1 and runs["clean"][4] == 0 and runs["no check"][4] == 0
    told = [n for n in notes["check"] if "heading was taken from the magnetometer again" in n]
    assert len(told) == 1 and not any("heading" in n for n in notes["clean"] + notes["no check"]), notes
    jump = float(told[0].split(" by ")[1].split("°")[0])
    assert 25.0 < jump < 60.0, told
    # the batch in which the published heading jumps says so (flags.attitude_reset), and no other
    check = raw["check"]
    ((first, last),) = check.reset_batches()
    assert 16.0 < first and last - first < 0.1, check.reset_batches()  # one batch of 10 rows, at 100 Hz
    before, after = check.heading_deg[check.t < first][-1], check.heading_deg[check.t > last][0]
    assert before > 20.0 and after < 5.0, (before, after)
    assert raw["clean"].reset_batches() == [] and raw["no check"].reset_batches() == []
    later = t > 20.0
    assert err[later].max() < 2.0, err[later].max()
    assert status[-1] == "aligned"
    t_n, err_n, sig_n, status_n, _ = runs["no check"]
    wrong = (t_n > 20.0) & (err_n > 10.0)  # what the check is there for: far off, calling itself right
    assert wrong.mean() > 0.9 * later.mean() and np.all(sig_n[wrong] < 2.0) and status_n[-1] == "aligned"
    assert runs["clean"][1][runs["clean"][0] > 5.0].max() < 2.0


def test_a_vertical_the_gyro_carried_wrong_in_motion_is_leveled_again() -> None:
    """The same glitch on a waving phone, at 15 s: at rest a sample levels the filter at once,
    in motion only the low-passed specific force can. Without the level check the tilt is
    still 10° off 7 s later and up to 6.1° off 10-25 s later, at a σ of 0.4° (2 % of the errors
    after 10 s within 2σ when written); with it, the attitude is leveled to the specific force
    once it has disagreed beyond the gate for ``level_fault_s`` and the bias variance reopens:
    2.3° off 3 s after the glitch, within 2° from 5 s on, and every error after 10 s within
    2σ. The clean phone never trips it, and the service's log is told once."""
    raw = _glitch_runs("wave", 4, 40.0, MekfParams(level_fault_s=0.0))
    runs, notes = {}, {}
    for label, run in raw.items():
        assert isinstance(run.dev.filter, Mekf)
        runs[label] = (run.t, run.tilt_deg, np.degrees(np.sqrt(run.cov[:, 0, 0])), run.dev.filter.level_resets[0])
        notes[label] = list(run.dev.notes)
    t, err, _, levels = runs["check"]
    assert err[(t > 15.1) & (t < 16.0)].max() > 30.0  # the glitch did tilt the estimate
    assert levels == 1 and runs["clean"][3] == 0 and runs["no check"][3] == 0
    _, _, sig, _ = runs["check"]
    assert err[t > 20.0].max() < 2.0, err[t > 20.0].max()
    later = t > 25.0
    assert np.mean(err[later] <= 2.0 * sig[later]) > 0.95  # and it says how well it knows that
    t_n, err_n, sig_n, _ = runs["no check"]
    late = (t_n > 21.0) & (t_n < 22.5)
    assert err_n[late].min() > 8.0 and sig_n[late].max() < 0.6  # far off, calling itself right
    assert np.mean(err_n[t_n > 25.0] <= 2.0 * sig_n[t_n > 25.0]) < 0.1
    assert runs["clean"][1][runs["clean"][0] > 5.0].max() < 0.5
    told = [n for n in notes["check"] if "leveled to the accelerometer again" in n]
    assert len(told) == 1 and not any("leveled" in n for n in notes["clean"] + notes["no check"]), notes
    # the batch in which the published tilt jumps says so (flags.attitude_reset): the leveling's,
    # then the heading check's (the field, its heading read through the wrong tilt till then)
    for label, run in raw.items():
        assert isinstance(run.dev.filter, Mekf)
        assert len(run.reset_batches()) == run.dev.filter.level_resets[0] + run.dev.filter.heading_resets[0], (label, run.reset_batches())
    check = raw["check"]
    first, last = check.reset_batches()[0]
    before, after = check.tilt_deg[check.t < first][-1], check.tilt_deg[check.t > last][0]
    assert before > 8.0 and after < 3.0, (before, after)
    assert raw["clean"].reset_batches() == []


def test_a_device_knocked_again_after_a_restart_is_told_again() -> None:
    """The heading check's counts start again with the filter (``seq`` 0 restarts it): the same
    knock after a restart flags its batch and is logged again, and the state counts it from 0."""
    rec = glitched(simulate(S5, 21.0, "static", seed=8), 15.0)
    dev = calibrated_device(S5)
    for run in (1, 2):
        _, _, _, _, flags = stream(dev, rec)  # seq from 0 each time: the second run is a restart
        assert sum(f["attitude_reset"] for f in flags) == 10, (run, sum(f["attitude_reset"] for f in flags))  # one batch of 10 rows
        state = dev.state()
        assert state["heading_resets"] == 1 and state["level_resets"] == 0, (run, state)
        told = [n for n in dev.notes if "heading was taken from the magnetometer again" in n]
        assert len(told) == run, dev.notes


def test_a_phone_turned_slowly_in_a_hand_from_a_cold_start_is_not_taken_for_at_rest() -> None:
    """30 calibrated phones from a cold start, turned slowly and smoothly in a hand for 10 s
    (``benchmarks/first_heading.py``'s hand without its linear acceleration: up to 3° of tilt
    and 6° of yaw at 0.9-3.6 rad/s, a few °/s). The gyro is steady and its mean within 3σ of a
    bias still unknown (5 °/s), so the rest detector once read some as at rest and the filter
    took their rate for its bias at once: two phones' tilt beyond 3° (3.04° and 8.48°; in
    another draw of the same 30, up to 12.5° at σ 0.6°). The specific force turning by more
    than ``rest_turn_rad`` now tells the turn from rest, and the turn it does show beyond its
    noise weighs the gyro's reading at rest down: every phone's tilt within 4° (2.91° at most
    when written)."""
    from benchmarks.first_heading import _motion

    worst = []
    for n in range(30):
        attitude, _ = _motion(np.random.default_rng(100 + n), True)
        rec = simulate(S5, 10.0, seed=n, attitude=attitude)
        _, q, _, _, _ = stream(calibrated_device(S5), rec)
        _, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
        worst.append(float(np.degrees(np.abs(tilt)).max()))
    assert max(worst) < 4.0, sorted(worst)[-5:]


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_a_phone_rocked_slowly_back_and_forth_is_not_aligned_on_the_bias_its_pauses_taught(axis: str) -> None:
    """A calibrated phone from a cold start, rocked by ±6° at 0.5 rad/s (3 °/s at most) about a
    horizontal axis. Near either end the specific force turns by less than ``rest_turn_rad``
    for about a second, so the device reads at rest, and the at-rest updates take the gyro's
    mean there, up to 0.5 °/s of the turn, for the bias at σ 0.03 °/s. Before, the tilt then
    drifted up to 3.12° (3 seeds) at σ 0.2°, and 7-83 rows read ``aligned`` with the tilt more
    than 1° off. The turn the specific force shows since the device came to be at rest, as a
    mean rate, is now a floor on the bias's variance about the turn's axis when the rest ends
    (``mekf_kernel._bias_floor_along``), in the gains and in what is published, so the
    accelerometer teaches the bias again: the tilt within 0.88° (when written) and no row
    ``aligned`` with it beyond 1°."""
    from benchmarks.slow_turns import attitude

    worst, bad = [], 0
    for seed in range(3):
        rec = simulate(S5, 20.0, seed=seed, attitude=attitude(f"rocked {axis}"))
        _, q, _, status, _ = stream(calibrated_device(S5), rec)
        _, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
        tilt_deg = np.degrees(np.abs(tilt))
        worst.append(float(tilt_deg.max()))
        bad += int(sum(s == "aligned" and e > 1.0 for s, e in zip(status, tilt_deg, strict=True)))
    assert max(worst) < 1.2, worst
    assert bad == 0


@pytest.mark.parametrize("rate_deg_s", [0.5, 2.0])
def test_a_phone_turning_slowly_about_the_vertical_is_told_from_rest_by_its_field(rate_deg_s: float) -> None:
    """A calibrated phone from a cold start turning about the vertical at 0.5 or 2 °/s: the
    specific force does not see the turn, the device reads at rest, and the at-rest updates
    take the rate for the z bias. Before session 23 the field pulled the heading back only at
    its τ, so the yaw lagged 8.4° (0.5 °/s) or 26° (2 °/s; then the heading check acted), the
    published yaw σ below 2°: 5-13 % of the yaw errors within 2σ, 2077 / 2535 of 2700 rows (3
    seeds, 30 s) ``aligned`` with the yaw more than 3σ and 1° off. Now a line fitted to the
    field's heading over the rest refutes the rest about the vertical once its rate is beyond
    5σ (``mekf_kernel._rest_yaw``), the bias along the vertical takes the rate out, and while
    the device turns each longer fit teaches that bias again: the yaw within 2.1° / 2.3° from
    3 s on (RMS 0.39-0.58° / 0.10-0.81°), every error within 2σ, no row aligned wrongly (when
    written; 20 s here)."""
    from benchmarks.slow_turns import attitude

    worst, inside, bad = [], [], 0
    for seed in range(3):
        rec = simulate(S5, 20.0, seed=seed, attitude=attitude(f"turning yaw {rate_deg_s:g}"))
        dev = calibrated_device(S5)
        t, q, cov, status, _ = stream(dev, rec)
        yaw, _ = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
        err, sigma = np.degrees(np.abs(yaw)), np.degrees(np.sqrt(cov[:, 2, 2]))
        late = t - t[0] >= 3.0
        worst.append(float(err[late].max()))
        inside.append(float(np.mean(err[late] <= 2.0 * sigma[late])))
        bad += int(sum(s == "aligned" and e > max(3.0 * sg, 1.0) for s, e, sg in zip(status, err, sigma, strict=True)))
        assert isinstance(dev.filter, Mekf)
        turns, rate = dev.filter.yaw_turns
        assert turns >= 1 and abs(math.degrees(rate) - rate_deg_s) < 0.25 * rate_deg_s, (turns, math.degrees(rate))
    assert max(worst) < (3.0 if rate_deg_s < 1.0 else 1.5), worst
    assert min(inside) > 0.95 and bad == 0, (inside, bad)


def test_a_phone_rocked_about_the_vertical_does_not_keep_the_bias_its_short_rests_taught() -> None:
    """A calibrated phone from a cold start, rocked by ±6° at 0.5 rad/s (3 °/s at most) about
    the vertical. It reads at rest for about a second at a time, too short for the line fitted
    to the field's heading at rest to judge, and its first rest took up to 2.75 °/s of the turn
    for the z bias at σ 0.03 °/s. Before, the yaw then ran 22-27° off (RMS 9.1-15.8°, 3 seeds,
    30 s) until the heading check acted. Now a rest that gave the bias most of what it knows and
    was too short for the field to bound a turn to 0.1 °/s leaves the bias along the vertical as
    uncertain as the field left it (``mekf_kernel.run_batch``, the rest's end), so the field
    teaches it again, and a longer rest's fit refutes the turn; for 30 s after that, a rest's
    bias along the vertical is published no better than its own fit bounds it. From 3 s on: the
    yaw within 7.8-11.7°, RMS 2.7-5.0°, 96.5-97.0 % of it within 2σ, 20-21 of 2,700 rows
    ``aligned`` with the yaw more than 3σ and 1° off (0-14 before, with the yaw 27° off and
    published so) (when written)."""
    from benchmarks.slow_turns import attitude

    for seed in range(3):
        rec = simulate(S5, 30.0, seed=seed, attitude=attitude("rocked yaw"))
        dev = calibrated_device(S5)
        t, q, cov, status, _ = stream(dev, rec)
        yaw, _ = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
        err, sigma = np.degrees(np.abs(yaw)), np.degrees(np.sqrt(cov[:, 2, 2]))
        late = t - t[0] >= 3.0
        bad = sum(s == "aligned" and e > max(3.0 * sg, 1.0) for s, e, sg in zip(status, err, sigma, strict=True))
        inside = float(np.mean(err[late] <= 2.0 * sigma[late]))
        assert err[late].max() < 15.0 and math.sqrt(np.mean(err[late] ** 2)) < 6.5, (seed, err[late].max())
        assert inside > 0.93 and bad < 0.015 * late.sum(), (seed, inside, bad)


def test_a_rest_without_a_field_is_taken_at_its_word_about_the_vertical() -> None:
    """The same rocked phone without a magnetometer: no field was fitted over its short rests,
    so nothing could doubt what they taught the bias along the vertical, and a rest's end does
    not reopen it (with the floor applied, it went back to the cold prior's 5 °/s at each end
    of a rest, and a 6-axis device's relative heading then drifted as if it had never rested)."""
    from benchmarks.slow_turns import attitude

    rec = simulate(S5, 20.0, seed=0, attitude=attitude("rocked yaw"))
    rec = replace(rec, mag_uT=np.full_like(rec.mag_uT, np.nan))
    dev = calibrated_device(S5)
    worst = 0.0
    for i, start in enumerate(range(0, len(rec.t_s), 10)):
        sl = slice(start, start + 10)
        dev.process(RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame))
        assert isinstance(dev.filter, Mekf)
        if rec.t_s[start] - rec.t_s[0] > 3.0:
            pb = dev.filter.state.pb
            worst = max(worst, math.degrees(math.sqrt(pb[5, 5])))
    assert worst < 1.0, worst


@pytest.mark.parametrize("step_deg", [2.0, 5.0])
def test_a_field_that_steps_at_rest_is_not_taken_for_a_turn(step_deg: float) -> None:
    """A still phone whose field turns by 2° or 5° about its z axis at 15 s and stays so (a
    magnet or a current switched on near it; strength and dip as before, so not ``mag_disturbed``):
    a line fitted across the step would read a turn beyond 5σ, but two lines, before and after
    the fit's split, explain it better than one by far more than noise does (the Chow test in
    ``mekf_kernel._rest_yaw``), so the rest stands and the z bias stays where the rest put it.
    Without that test 3 of 5 phones at 2° took 0.11-0.16 °/s of bias from the step, and every
    one at 5°."""
    for seed in range(5):
        rng = np.random.default_rng(seed)
        rec = simulate(S5, 40.0, seed=2000 + seed, attitude=script_attitude("static", 0.5, (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-180, 180))))
        a = math.radians(step_deg)
        turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        after = (rec.t_s - rec.t_s[0] >= 15.0) & ~np.isnan(rec.mag_uT[:, 0])
        rec.mag_uT[after] = (rec.mag_uT[after] - S5.hard_iron_uT) @ turn.T + S5.hard_iron_uT
        dev = calibrated_device(S5)
        _, _, _, _, flags = stream(dev, rec)
        assert isinstance(dev.filter, Mekf)
        assert dev.filter.yaw_turns[0] == 0, (seed, dev.filter.yaw_turns)
        true_bias = to_frd(S5.gyro_bias_rad_s[None], rec.frame)[0]
        assert np.abs(dev.filter.state.bias - true_bias).max() < math.radians(0.02), (seed, np.degrees(dev.filter.state.bias - true_bias))
        assert all(f["at_rest"] for f in flags[-2000:])  # still at rest, through the step


def test_a_still_phone_is_not_taken_for_a_turning_one() -> None:
    """The other side of the test above: 20 still phones, calibrated, from a cold start, 60 s
    each at random attitudes: the field's heading over their rest never refutes it (no turn
    about the vertical found), and each reads ``aligned`` within 1 s of its data as before."""
    for seed in range(20):
        rng = np.random.default_rng(seed)
        rec = simulate(S5, 60.0, seed=1000 + seed, attitude=script_attitude("static", 0.5, (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-180, 180))))
        dev = calibrated_device(S5)
        t, _, _, status, flags = stream(dev, rec)
        assert isinstance(dev.filter, Mekf)
        assert dev.filter.yaw_turns[0] == 0, (seed, dev.filter.yaw_turns)
        first = next(i for i, s in enumerate(status) if s == "aligned")
        assert t[first] - t[0] < 1.0 and all(s == "aligned" for s in status[first + 100 :]), seed
        assert all(f["at_rest"] for f in flags[first:])


@pytest.mark.parametrize("pitch_deg", [0.0, 60.0, 80.0])
def test_a_first_tilt_is_as_uncertain_about_every_horizontal_axis_whatever_the_attitude(pitch_deg: float) -> None:
    """One accelerometer sample's vertical is off by a rotation about a horizontal axis, the
    same about North and East whatever the attitude; so is the first tilt's variance. Built in
    the Euler angles (before session 21), a phone held upright got nearly none about one axis
    (0.5° instead of 2.9° at 80° of pitch): 40 phones pushed by 0.4 m/s² for their first 3
    samples, at 80° of pitch, had 35 % of their first roll/pitch errors within the 2-D 95 %
    bound (NEES 10.9, ideal 2). Now as many as level phones."""
    inside = []
    for n in range(40):
        rng = np.random.default_rng(n)
        rec = simulate(S5, 1.0, seed=n, attitude=script_attitude("static", 0.5, (rng.uniform(-20, 20), pitch_deg, rng.uniform(-180, 180))))
        a = rng.uniform(0.0, 2.0 * math.pi)
        push_frd = quat_to_matrix(rec.truth_q[0]).T @ (0.4 * np.array([math.cos(a), math.sin(a), 0.0]))  # horizontal, m/s²
        rec.acc_m_s2[:3] += from_frd(push_frd[None], rec.frame)[0]
        rec.mag_uT[:] = np.nan  # the tilt alone
        dev = calibrated_device(S5)
        _, q, cov, _, _ = stream(dev, rec, size=1)
        assert isinstance(dev.filter, Mekf)
        if n == 0:  # right after the first sample, about North and East (NED), 1-σ 2.9°
            first = Mekf()
            first.process(rec.t_s[:1], to_frd(rec.acc_m_s2[:1], rec.frame), to_frd(rec.gyr_rad_s[:1], rec.frame), None)
            assert np.degrees(np.sqrt(np.diag(first.state.pb)[:2])) == pytest.approx([2.92, 2.92], abs=0.01), np.diag(first.state.pb)
        e = np.asarray(wrap_angle(quat_to_euler(q[1:2]) - quat_to_euler(rec.truth_q[1:2])))[0, :2]
        inside.append(float(e @ np.linalg.solve(cov[1, :2, :2], e)) <= 6.18)  # χ²₂ 95 %
    assert np.mean(inside) >= 0.9, np.mean(inside)


@pytest.mark.parametrize("first_field_row", [0, 4], ids=["field on the first row", "field from the fifth row"])
def test_a_first_heading_read_through_a_pushed_tilt_is_corrected_as_the_tilt_is(first_field_row: int) -> None:
    """A static, calibrated phone pushed by 0.4 m/s² along one axis for its first 3 samples (a
    hand putting it down): its first tilt is 2.2-2.5° off, and the field's heading read through
    that tilt 4-6° off (through the 68° dip). The first heading's variance and its covariance
    with the tilt come from the tilt's (``mekf_kernel._heading_taken``), so the accelerometer,
    as it levels the tilt within a second, corrects the heading too: at 2 s the yaw is where
    the same phone's is without the push, to 1.5°, and within 2σ. Before (a first heading with
    one measurement's variance, uncorrelated) it stayed 4.5-5° off at σ 0.77°, reading
    ``aligned``, and came back only at the field's τ (10 s)."""
    for seed in (3, 5):
        yaw_at_2s = {}
        for push in (0.0, 0.4, -0.4):
            rec = simulate(S5, 3.0, "static", seed=seed)
            rec.acc_m_s2[:3, 0] += push  # device x, m/s²
            rec.mag_uT[:first_field_row] = np.nan
            dev = calibrated_device(S5)
            t, q, cov, status, _ = stream(dev, rec)
            heading, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
            i = int(np.searchsorted(t - t[0], 2.0))
            if push:
                assert np.degrees(abs(tilt[2])) > 2.0 and np.degrees(abs(heading[first_field_row + 1])) > 3.0  # pushed
                assert abs(heading[i]) < 2.0 * math.sqrt(cov[i, 2, 2]), (seed, push, np.degrees(heading[i]), np.degrees(math.sqrt(cov[i, 2, 2])))
            assert np.degrees(abs(tilt[i])) < 0.05 and status[-1] == "aligned"
            yaw_at_2s[push] = np.degrees(heading[i])
        # (0.24-0.48° apart when written; 0.6-1.25° since the rest detector's turn test, which
        # holds rest back until the push's transient is gone, 0.1-0.3 s)
        assert abs(yaw_at_2s[0.4] - yaw_at_2s[0.0]) < 1.5 and abs(yaw_at_2s[-0.4] - yaw_at_2s[0.0]) < 1.5, (seed, yaw_at_2s)


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_sensors_extremes_never_break_the_stream(estimator: str) -> None:
    """A static, calibrated phone (it never turns) whose sensors read their extremes in turn:
    free fall (no specific force), shaking at the 16 g range, a magnet (1,500 µT more), a field
    that reads 0 and a field that stops reporting. Every row stays a rotation with a symmetric,
    positive semi-definite covariance, the status one of the protocol's, the disturbances are
    flagged (``mekf``), and 8 s after the last one the tilt is back within 0.1° (``mekf``; the
    paper's filter 0.3°) and ``mekf`` reads aligned."""
    rec = simulate(S5, 30.0, "static", seed=9)
    rng = np.random.default_rng(9)
    t = rec.t_s - rec.t_s[0]
    acc, mag = rec.acc_m_s2.copy(), rec.mag_uT.copy()
    fall, shake, magnet, zero, silent = ((t >= a) & (t < b) for a, b in ((6, 7), (9, 11), (13, 15), (17, 18), (19, 22)))
    acc[fall] = rng.normal(0.0, 0.05, (int(fall.sum()), 3))
    acc[shake] = np.clip(acc[shake] + rng.uniform(-150.0, 150.0, (int(shake.sum()), 3)), -156.9, 156.9)
    mag[magnet] += [1500.0, -800.0, 300.0]
    mag[zero] = 0.0
    mag[silent] = np.nan
    hostile = replace(rec, acc_m_s2=acc, mag_uT=mag)
    dev = Device("d", DeviceDefaults(filter=estimator))
    _calibrate_s5(dev)
    tt, q, cov, status, flags = stream(dev, hostile)
    tt = tt - tt[0]
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(cov))
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    assert np.allclose(cov, cov.transpose(0, 2, 1), atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    assert set(status) <= {"initializing", "aligning", "aligned", "degraded"}
    _, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
    end = tt > 30.0 - 0.5
    assert np.degrees(np.abs(tilt[end])).max() < (0.1 if estimator == "mekf" else 0.3)
    if estimator == "mekf":
        assert status[-1] == "aligned"
        assert any(f["accel_disturbed"] for f, s in zip(flags, shake, strict=True) if s)
        assert any(f["mag_disturbed"] for f, s in zip(flags, magnet, strict=True) if s)


def test_a_remembered_gyro_bias_shortens_the_heading_transient() -> None:
    """A hand-held phone whose raw gyro reads 4 °/s of bias about z (as the Nexus 5 of the tyrex
    recording does): a cold start turns the heading by it until the magnetometer has taught the
    bias; a start from a remembered bias that is 0.3 °/s off on every axis (within the run-to-run
    repeatability it is widened by) keeps the first 5 s' heading error at a fraction of that."""
    phone = SimulatedPhone(gyro_bias_rad_s=np.radians([0.5, -0.3, 4.0]))
    rec = simulate(phone, 10.0, "wave", seed=4)
    mag = to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame)
    first = int(5 * phone.rate_hz)
    rms = {}
    for label in ("cold", "warm"):
        f = Mekf(_hinted(phone))
        if label == "warm":
            f.start_from_bias(to_frd(phone.gyro_bias_rad_s, rec.frame) + math.radians(0.3), np.zeros(3))
            assert np.allclose(np.degrees(np.sqrt(np.diag(f.state.p)[3:])), 0.5)  # widened by the repeatability
        out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
        yaw_err = np.degrees(np.abs(np.angle(np.exp(1j * (out.rpy_rad[:first, 2] - rec.truth_rpy_rad[:first, 2])))))
        rms[label] = float(np.sqrt(np.mean(yaw_err**2)))
    assert rms["cold"] > 2.5, rms  # the transient is real (3.6° when written)
    assert rms["warm"] < 1.2 and rms["warm"] < 0.35 * rms["cold"], rms  # 0.75° when written


def test_a_remembered_bias_the_still_gyro_contradicts_is_forgotten() -> None:
    """A start from a remembered bias 3 °/s off on two axes (another gyro under the same name): the
    first time the device holds still, the gyro's mean contradicts it and the bias variance reopens
    to the cold prior, so rest teaches the bias afresh; without that check the error stayed above
    12° for the whole 20 s (measured when written)."""
    rec = simulate(S5, 20.0, "static", seed=27)
    wrong = to_frd(S5.gyro_bias_rad_s, rec.frame) + math.radians(3.0) * np.array([1.0, 0.0, 1.0])
    f = Mekf(_hinted(S5))
    f.start_from_bias(wrong, np.zeros(3))
    mag = to_frd(rec.mag_uT - S5.hard_iron_uT, rec.frame)
    out = f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), mag)
    err = np.degrees(np.abs(np.angle(np.exp(1j * (out.rpy_rad - rec.truth_rpy_rad)))))
    after = int(5 * S5.rate_hz)
    assert err[after:].max() < 1.0, err[after:].max(axis=0)
    assert np.degrees(np.abs(out.bias_rad_s[-1] - to_frd(S5.gyro_bias_rad_s, rec.frame))).max() < 0.05
    assert out.at_rest


def test_a_restart_begins_from_the_bias_the_device_learned() -> None:
    """A device that learned its gyro bias at rest restarts (seq 0): its first AttitudeBatch
    already carries that bias, with the 1-σ of a remembered one; a fresh device starts from 0."""
    rec = simulate(S5, 6.0, "static", seed=25)
    dev = Device("d", DeviceDefaults(filter="mekf"))
    for i, start in enumerate(range(0, len(rec.t_s), 10)):
        sl = slice(start, start + 10)
        dev.process(RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], frame=rec.frame))
    known = dev.remember_bias()
    assert known is not None and np.all(np.degrees(known[1]) < 0.25)
    later = simulate(S5, 0.1, "static", seed=26, t0_s=100.0)
    first = dev.process(RawBatch(v=1, seq=0, t=later.t_s, acc=later.acc_m_s2, gyr=later.gyr_rad_s, frame=later.frame))
    assert np.degrees(np.abs(np.array(first["gyro_bias"]) - S5.gyro_bias_rad_s)).max() < 0.05, first["gyro_bias"]
    assert np.all(np.degrees(first["gyro_bias_sigma"]) > 0.45)  # remembered, not re-learned: widened
    fresh = Device("e", DeviceDefaults(filter="mekf")).process(RawBatch(v=1, seq=0, t=later.t_s, acc=later.acc_m_s2, gyr=later.gyr_rad_s, frame=later.frame))
    assert np.allclose(fresh["gyro_bias"], 0.0, atol=math.radians(0.05))


BROAD = DATA / "broad"
# Total RMSE (°), share of errors within 2σ (%) and mean NEES (ideal 3) reached when this test
# was written (benchmarks/accuracy.py). The RMSE must stay below 1.1 × these; the consistency
# must not fall more than 3 points; the NEES must stay within 0.7-1.5 × (a covariance blown up
# to pass the 2σ share fails the lower bound, an overconfident one the upper).
# Since the magnetometer's exact repeats (29 % of BROAD's rows) are read as nil rows
# (``batch_kernel.to_frd``); before, as new samples: 1.42, 3.69, 0.80, 1.98, 1.26, 1.81° and
# 97.2, 93.6, 99.8, 97.8, 99.4, 99.7 %. Before session 22's bias floor after a rest whose
# specific force turned, 32 read (1.76°, 99.5 %, 1.27).
REACHED = {
    "01_undisturbed_slow_rotation_A": (1.43, 96.7, 3.36),
    "06_undisturbed_fast_rotation_A": (3.73, 92.9, 4.58),
    "10_undisturbed_slow_translation_A": (0.79, 99.8, 0.84),
    "21_undisturbed_fast_combined": (2.03, 97.8, 2.38),
    "24_disturbed_tapping_A": (1.23, 99.4, 1.19),
    "32_disturbed_attached_magnet_1cm": (1.69, 99.6, 1.17),
}
# The same trials decimated to a phone's rates, 48 Hz with the magnetometer at 24 Hz
# (benchmarks/sample_rates.py): total RMSE (°) and share within 2σ (%) reached when written.
# Before the accelerometer was read in the attitude of the middle of its step, and while the
# design noise of the gyro's scale error was written per sample, these were 1.61, 3.88, 1.41,
# 7.04, 1.39 and 2.31°.
REACHED_48_HZ = {
    "01_undisturbed_slow_rotation_A": (1.37, 97.3),
    "06_undisturbed_fast_rotation_A": (4.03, 90.0),
    "10_undisturbed_slow_translation_A": (1.06, 99.9),
    "21_undisturbed_fast_combined": (2.16, 96.9),
    "24_disturbed_tapping_A": (1.20, 99.5),
    "32_disturbed_attached_magnet_1cm": (1.97, 99.8),
}


@pytest.mark.skipif(not BROAD.exists(), reason="../shared/data is not beside the project")
@pytest.mark.parametrize("trial", sorted(REACHED))
def test_broad_regression(trial: str) -> None:
    """BROAD's metric (total RMSE over the motion phases) stays below 1.1 × what we reached, and
    the published covariance stays as consistent (share of errors within 2σ, NEES)."""
    from benchmarks.accuracy import load_trials, run_ours, score

    (t,) = [x for x in load_trials(Path(DATA), quick=False) if trial.startswith(x.name[:2] + "_")]
    q, cov, _ = run_ours("mekf", t.log)
    result = score(t, q, cov)
    rmse, in2sigma, nees = REACHED[trial]
    assert result["total"] < 1.1 * rmse, result
    assert result["in2sigma"] >= in2sigma - 3.0, result
    assert 0.7 * nees <= result["nees"] <= 1.5 * nees, result


@pytest.mark.skipif(not BROAD.exists(), reason="../shared/data is not beside the project")
def test_broad_at_a_phones_sample_rate_regression() -> None:
    """Every BROAD trial averaged down from 286 Hz to 48 Hz, its field to 24 Hz: the total RMSE
    stays below 1.1 × what we reached and the covariance as consistent, so a noise model written
    per sample instead of per second, or a half-step timing slip, fails here first."""
    from benchmarks.accuracy import load_trials, run_ours, score
    from benchmarks.sample_rates import decimate

    trials = {x.name[:2]: x for x in load_trials(Path(DATA), quick=False) if x.fit_first_s is None}
    results = {}
    for trial in REACHED_48_HZ:
        t = decimate(trials[trial[:2]], 50.0, 25.0)
        assert abs(1.0 / np.median(np.diff(t.log.t_s)) - 47.7) < 0.5  # 286 Hz / 6
        assert abs(np.isfinite(t.log.mag_uT[:, 0]).mean() - 0.5) < 0.01  # a field every other row
        results[trial] = score(t, *run_ours("mekf", t.log)[:2])
    for trial, (rmse, in2sigma) in REACHED_48_HZ.items():
        assert results[trial]["total"] < 1.1 * rmse, (trial, results[trial])
        assert results[trial]["in2sigma"] >= in2sigma - 3.0, (trial, results[trial])


TYREX = DATA / "tyrex" / "Thibaud_Nexus5_NoDist_Texting"


@pytest.mark.skipif(not TYREX.exists(), reason="../shared/data is not beside the project")
def test_tyrex_texting_regression_cold_and_from_a_remembered_bias() -> None:
    """The tyrex texting trial scored as benchmarks/accuracy.py does (raw gyro, one phone → marker
    rotation fitted on the first 10 s): the total RMSE stays below 1.1 × what we reached, from a
    cold start, below Android's own fusion at 6.77° (6.20° since session 24's walker's turns and
    field; 8.14° since session 21's first heading and dip gate; 9.73° before), from the gyro
    bias Android started from (5.01°; 6.07°, 5.42° before), and from a cold start with the field
    calibrated by the service's own fit of the same phone's calibration recording instead of
    Android's starting offset (3.78°; 4.16°, 4.84° before; the fit the evidence picks there is
    the ellipsoid). The share of errors within 2σ stays within 3 points of what it reached
    (cold 84.4 %, warm 90.4 %, calibrated 97.9 %; 36.8 / 46.0 / 47.9 % before session 24), the
    calibrated one in issue #4's 90-98 % band."""
    from benchmarks.accuracy import load_trials, own_calibration, run_ours, score, with_own_calibration
    from clients.recordings import android_gyro_bias_rad_s

    (t,) = [x for x in load_trials(Path(DATA), quick=True) if x.name == "tyrex_texting"]
    cold = score(t, *run_ours("mekf", t.log)[:2])
    warm = score(t, *run_ours("mekf", t.log, android_gyro_bias_rad_s(TYREX)[0])[:2])
    assert cold["total"] < 6.77 and cold["in2sigma"] >= 84.4 - 3.0, cold  # 6.20°: below Android's own fusion
    assert warm["total"] < 1.1 * 5.01 and warm["in2sigma"] >= 90.4 - 3.0, warm
    cal, _ = own_calibration(Path(DATA))
    assert cal.model == "ellipsoid", cal
    own = score(t, *run_ours("mekf", with_own_calibration(Path(DATA), t, cal).log, mag_ref_norm_uT=cal.field_uT)[:2])
    assert own["total"] < 1.1 * 3.78, own
    assert 97.9 - 3.0 <= own["in2sigma"] <= 98.0, own  # in issue #4's band


@pytest.mark.skipif(not TYREX.exists() or not BROAD.exists(), reason="../shared/data is not beside the project")
def test_the_tyrex_walk_reads_as_walking_and_no_broad_trial_does() -> None:
    """The gait (``mekf_kernel._gait``) on real recordings: the tyrex texting trial (a walk, 120 s)
    reads as carried by a walker for 88.8 % of its time; the BROAD trials, a sensor moved,
    shaken and tapped by hand, for none of theirs (BROAD 10's slow back-and-forth translation
    for 1.3 % of its time, one window, before a walk took two in a row)."""
    from benchmarks.accuracy import FRD_FROM_FRAME, load_trials

    for t in load_trials(Path(DATA), quick=False):
        m = FRD_FROM_FRAME[t.log.frame]
        est = Mekf()
        est.process(t.log.t_s, t.log.acc_m_s2 @ m.T, t.log.gyr_rad_s @ m.T, t.log.mag_uT @ m.T)
        share = est.walking[1] / (t.log.t_s[-1] - t.log.t_s[0])
        assert share > 0.85 if t.name == "tyrex_texting" else share == 0.0, (t.name, share)


@pytest.mark.skipif(not BROAD.exists(), reason="../shared/data is not beside the project")
def test_broad_32_magnet_is_flagged_and_handling_lowers_the_heading_error() -> None:
    """BROAD trial 32 (a magnet 1 cm from the sensor) through a device with automatic calibration
    on: the disturbance is flagged for a good part of the run, and the heading error while
    flagged is lower than the same run's with the disturbance handling off (limits so wide that
    nothing is ever flagged)."""
    from benchmarks.accuracy import load_trials, to_enu_sensor

    (t,) = [x for x in load_trials(Path(DATA), quick=False) if x.name.startswith("32")]
    log = t.log
    heading: dict[str, np.ndarray] = {}
    flagged = np.zeros(len(log.t_s), dtype=bool)
    for label, params in (("on", MekfParams()), ("off", MekfParams(mag_norm_limit=1e9, mag_dip_limit_rad=1e9))):
        defaults = DeviceDefaults(mekf_params=params)
        defaults.filter = "mekf"
        dev = Device("broad32", defaults)
        dev.auto = True
        qs = []
        for i, start in enumerate(range(0, len(log.t_s), 50)):
            sl = slice(start, start + 50)
            att = dev.process(RawBatch(v=1, seq=i, t=log.t_s[sl], acc=log.acc_m_s2[sl], gyr=log.gyr_rad_s[sl], mag=log.mag_uT[sl], frame=log.frame))
            qs.append(np.asarray(att["q"]))
            if label == "on":
                flagged[sl] = att["flags"]["mag_disturbed"]
            if dev.pending_auto is not None:  # what the service would store
                dev.set_calibration(StoredCalibration(dev.pending_auto, dev.revision + 1, 0.0, "auto"), dev.revision + 1)
                dev.pending_auto = None
        e = quat_multiply(to_enu_sensor(np.concatenate(qs), log.frame), quat_conjugate(t.truth_q))
        heading[label] = np.degrees(heading_and_tilt(e)[0])
    use = flagged & np.isfinite(heading["on"])
    assert use.mean() > 0.2
    rms = {k: float(np.sqrt(np.mean(v[use] ** 2))) for k, v in heading.items()}
    assert rms["on"] < 0.7 * rms["off"], rms


def _batches(dev: Device, rec: object, lo: int, hi: int, every: int = 10) -> list[dict[str, object]]:
    out = []
    for i in range(lo, hi, every):
        sl = slice(i, min(i + every, hi))
        out.append(dev.process_arrays(i // every, rec.frame, rec.t_s[sl], rec.acc_m_s2[sl], rec.gyr_rad_s[sl], rec.mag_uT[sl]))  # type: ignore[attr-defined]
    return out


def test_a_walk_under_way_is_handed_over_with_the_device() -> None:
    """The gait's window (``mekf_kernel._gait``) is in the handover state: a walker's phone
    handed over 6 s into its walk, while it reads as walking, goes on bit for bit in the aligner
    that takes it, and reads as walking there at once."""
    import msgpack

    from clients.simulation import walking

    attitude, acceleration = walking()
    rec = simulate(S5, 10.0, attitude=attitude, acceleration_ned=acceleration, seed=2)
    defaults = DeviceDefaults(filter="mekf")

    def device() -> Device:
        dev = Device("d", defaults)
        _calibrate_s5(dev)
        return dev

    stay, moved, taker = device(), device(), device()
    n, half = len(rec.t_s), 600
    ref = _batches(stay, rec, 0, n)
    _batches(moved, rec, 0, half)
    assert moved.state()["walking"]
    assert taker.resume(msgpack.unpackb(msgpack.packb(moved.handover_state()))) is None
    assert taker.state()["walking"]
    assert _batches(taker, rec, half, n) == ref[half // 10 :]


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_device_resumed_from_its_handover_state_goes_on_bit_for_bit(estimator: str) -> None:
    """``Device.handover_state`` through MessagePack, ``resume`` in another ``Device``: every
    later AttitudeBatch equals that of the device that never moved (a calibration being
    collected and the automatic calibration's buffer come along). A snapshot made with another calibration revision, estimator or
    layout is refused with its reason and leaves the device as it was."""
    import msgpack

    phone = SimulatedPhone()
    rec = simulate(phone, 8.0, "wave", seed=4)
    cal = StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0)
    defaults = DeviceDefaults(filter=estimator)

    def device() -> Device:
        dev = Device("d", defaults)
        dev.apply_info(DeviceInfo(v=1, frame=rec.frame, gyr_noise_rad_s=0.004, auto_calibration=True))
        dev.set_calibration(cal, 1)
        return dev

    stay, moved = device(), device()
    n, half = len(rec.t_s), 400
    ref = _batches(stay, rec, 0, n)
    _batches(moved, rec, 0, half)
    moved.collect = [np.ones((3, 6))]
    moved.collect_n = 3
    snap = msgpack.unpackb(msgpack.packb(moved.handover_state()))
    taker = Device("d", defaults)  # has heard no DeviceInfo: it comes with the state
    taker.set_calibration(cal, 1)
    assert taker.resume(snap) is None
    taker_flags_at_resume = taker.flags
    assert taker.filter_name == estimator and taker.collect_n == 3
    assert _batches(taker, rec, half, n) == ref[half // 10 :]
    assert taker.samples == n and taker.batches == len(ref)

    def auto_state(dev: Device) -> list[object]:
        buffer = sorted((r, [(t, row.tolist()) for t, row in entries]) for r, entries in dev.auto_buffer.items())
        return [buffer, dev.auto_new, None if dev.auto_centre is None else dev.auto_centre.tolist(), dev.auto_live_residual, dev.auto_misfit_since]

    assert stay.auto_buffer and auto_state(taker) == auto_state(stay)  # the automatic calibration went on too

    # from an aligner of the version before flags.attitude_reset (five flags) and the rest
    # detector's turn test (40 scalars), of the one before the bias floor a rest's turn sets
    # (46), of the ones before the field's heading over a rest (54) and its split (71) and of
    # the one before the gait (78):
    # resumed, the sixth flag false, the slots appended since fresh
    for scalars, flag_bits in ((40, 5), (46, 6), (54, 6), (71, 6), (78, 6)):
        older = Device("d", defaults)
        older.set_calibration(cal, 1)
        old_estimator = {**snap["estimator"], "sc": snap["estimator"]["sc"][:scalars]} if estimator == "mekf" else snap["estimator"]
        assert older.resume({**snap, "flag_bits": snap["flag_bits"][:flag_bits], "estimator": old_estimator}) is None
        assert older.flags == ({**taker_flags_at_resume, "attitude_reset": False} if flag_bits == 5 else taker_flags_at_resume)
        assert _batches(older, rec, half, n) == ref[half // 10 :]
    assert "flags" in str(device().resume({**snap, "flag_bits": snap["flag_bits"][:4]}))

    other = device()
    other.set_calibration(StoredCalibration(cal.calibration, 2, 0.0), 2)
    assert "revision" in str(other.resume(snap))
    assert "filter" in str(device().resume({**snap, "filter": "paper" if estimator == "mekf" else "mekf"}))
    broken = device()
    assert "malformed" in str(broken.resume({**snap, "estimator": {**snap["estimator"], next(iter(snap["estimator"])): [1.0]}}))
    assert "format" in str(broken.resume({**snap, "v": 99}))
    assert not broken.streamed and broken.status == "initializing" and _batches(broken, rec, 0, n) == ref
    assert Device("d", defaults).handover_state() is None  # nothing streamed: nothing to hand over


@pytest.mark.parametrize(("batch", "rows_per_batch"), [(10, [2]), (50, [10]), (3, [1])])
def test_decimated_attitude_batches_carry_the_due_rows_of_the_full_stream(batch: int, rows_per_batch: list[int]) -> None:
    """``publish_rate_hz`` 20 on a 100 Hz stream: the AttitudeBatches carry the rows due every
    50 ms (a batch of 3 samples, 30 ms, has at most one due row and otherwise its last), each
    equal to that sample's row of the undecimated stream (the estimator runs on every sample),
    and the device's state (status, bias) is the same."""
    rec = simulate(S5, 6.0, "wave", seed=8)
    full, thin = Device("d", DeviceDefaults(filter="mekf")), Device("d", DeviceDefaults(filter="mekf", publish_rate_hz=20.0))
    rows = {}
    thin_batches = []
    for k, i in enumerate(range(0, len(rec.t_s) - batch + 1, batch)):
        sl = slice(i, i + batch)
        a = full.process_arrays(k, rec.frame, rec.t_s[sl], rec.acc_m_s2[sl], rec.gyr_rad_s[sl], rec.mag_uT[sl])
        b = thin.process_arrays(k, rec.frame, rec.t_s[sl], rec.acc_m_s2[sl], rec.gyr_rad_s[sl], rec.mag_uT[sl])
        rows.update({t: (q, c) for t, q, c in zip(a["t"], a["q"], a["cov"], strict=True)})
        thin_batches.append(b)
        assert (b["status"], b["gyro_bias"], b["flags"]) == (a["status"], a["gyro_bias"], a["flags"])
    assert {len(b["t"]) for b in thin_batches} == set(rows_per_batch)
    times = np.array([t for b in thin_batches for t in b["t"]])
    assert all(rows[t] == (q, c) for b in thin_batches for t, q, c in zip(b["t"], b["q"], b["cov"], strict=True))
    on_grid = np.abs(times / 0.05 - np.round(times / 0.05)) < 1e-6  # the rows due every 50 ms
    if batch >= 5:  # a due row in every batch: exactly one every 50 ms, nothing else
        assert np.allclose(np.diff(times), 0.05) and on_grid.all()
    else:  # 30 ms batches: each has a due row or else its last row
        assert abs(on_grid.sum() / 6.0 - 20.0) <= 1.0 and np.all(np.diff(times) > 0.0)
        batch_ends = {float(rec.t_s[i + batch - 1]) for i in range(0, len(rec.t_s) - batch + 1, batch)}
        assert all(g or t in batch_ends for t, g in zip(times, on_grid, strict=True))
        assert not all(t in batch_ends for t in times)


@pytest.mark.parametrize("estimator", ["mekf", "paper"])
def test_a_sample_and_hold_magnetometer_is_read_as_its_new_samples(estimator: str) -> None:
    """A device that repeats its last field sample in every row until the next (x-io's data:
    new values at ≈8 Hz in 100 Hz rows) gives, to the bit, the attitude of the same stream with
    nil rows, also where a held value spans two batches (batches of 7 rows, field at 10 Hz), and
    (``mekf``) the truth within 0.5° on a phone tumbling at up to 60 °/s. Read as new samples, the held
    values are fields of the past at later attitudes: 0.83° total RMSE there (0.33° with nil
    rows), before the aligner read repeats as nil (``batch_kernel.to_frd``)."""
    phone = replace(S5, mag_rate_hz=10.0)
    rec = simulate(phone, 30.0, "tumble", seed=1)
    rows = {}
    for label, mag in (("nil", rec.mag_uT), ("held", held_mag(rec.mag_uT))):
        dev = Device("d", DeviceDefaults())
        dev.apply_info(DeviceInfo(v=1, frame="RFU", acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT, filter=estimator))
        dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)
        out = []
        for i, start in enumerate(range(0, len(rec.t_s), 7)):
            sl = slice(start, start + 7)
            att = dev.process(RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=mag[sl], frame=rec.frame))
            out.append(np.hstack([att["q"], att["cov"]]))
        rows[label] = np.vstack(out)
    assert np.array_equal(rows["held"], rows["nil"])
    if estimator == "paper":
        return  # its Euler-rate design does not follow a tumble (the accuracy table); the input is the point here
    q = rows["held"][:, :4]
    err = np.degrees(quat_angle(quat_multiply(q, quat_conjugate(rec.truth_q))))[int(5 * phone.rate_hz) :]
    assert np.sqrt(np.mean(err**2)) < 0.5, np.sqrt(np.mean(err**2))


def test_a_calibration_collected_from_a_sample_and_hold_stream_takes_each_sample_once() -> None:
    """Collecting (``start``) from a held field takes the samples the estimator reads, the same
    as from the stream with nil rows: each held value once, not once per row it is repeated in."""
    phone = replace(S5, mag_rate_hz=10.0)
    rec = simulate(phone, 20.0, "tumble", seed=3)
    collected = {}
    for label, mag in (("nil", rec.mag_uT), ("held", held_mag(rec.mag_uT))):
        dev = Device("d", DeviceDefaults())
        dev.collect, dev.collect_n = [], 0  # what the service's ``start`` does
        for i, start in enumerate(range(0, len(rec.t_s), 7)):
            sl = slice(start, start + 7)
            dev.process(RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=mag[sl], frame=rec.frame))
        collected[label] = dev.collected_with_acc()
    assert len(collected["nil"]) == int(np.isfinite(rec.mag_uT[:, 0]).sum()) == 200
    assert np.array_equal(collected["held"], collected["nil"])
