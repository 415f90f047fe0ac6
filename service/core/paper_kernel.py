"""The paper filter's recursion (eq. 12-17 as three 2-state filters), compiled with numba.

The only implementation of the filter's steps: the measurements (``prepare``), the recursion
(``run_batch``) and a whole batch in a device's axes (``run_device``). ``service.core.paper_filter``
holds the settings and the state and documents the design.

State vector ``st`` (float64[30]); axis order (roll, pitch, yaw):
    0-2 angle, 3-5 drift, 6-8 P00, 9-11 P01, 12-14 P11, 15-17 Σω, 18-20 Σω² (init window),
    21 tilt initialised, 22 yaw initialised, 23 init done, 24 init start t, 25 init n,
    26 last t (NaN: none), 27-29 the last magnetometer sample (raw µT, device axes; NaN: none)
Params ``par``: gyr_noise_rad_s, bias_random_walk_rad_s2, bias_prior_rad_s, init_window_s,
    rest_gyro_std_rad_s, max_gap_s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core.batch_kernel import N_ROW, ROW_ACCD, ROW_BIAS, ROW_BSIG, ROW_COV, ROW_INIT, ROW_MAGU, ROW_Q, ROW_RESTART, ROW_RPY, to_frd
from service.core.params import GRAVITY_M_S2
from service.core.wire_kernel import OK, close_batch, no_batch, open_batch

ANGLE, DRIFT, P00, P01, P11, SUM, SUMSQ = 0, 3, 6, 9, 12, 15, 18
TILT_INIT, YAW_INIT, INIT_DONE, INIT_START, INIT_N, LAST_T = 21, 22, 23, 24, 25, 26
LAST_MAG = 27  # .. 29: the device's last magnetometer sample (raw, its axes; ``batch_kernel.to_frd``)
N_STATE = 30
# prepare(): parameters ``mpar`` and the per-sample measurement columns of ``meas``
M_ACC_NOISE, M_MAG_NOISE, M_ACC_DIST, M_MAG_NORM, M_MAG_DIP, M_EARTH_MIN, M_EARTH_MAX = range(7)
C_ROLL, C_PITCH, C_YAW, C_VROLL, C_VPITCH, C_VYAW, C_DIST, C_USE_MAG = range(8)
N_MEAS = 8
TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(a: float) -> float:
    a = np.fmod(a + math.pi, TWO_PI)  # C fmod, as math.fmod (which numba lacks)
    if a <= 0.0:
        a += TWO_PI
    return a - math.pi


@njit(cache=True)
def _update_angle(st: np.ndarray, i: int, z: float, r: float, wrap: bool) -> None:
    """Measurement of angle i (H = [1, 0], eq. 17) with variance r."""
    p00, p01, p11 = st[P00 + i], st[P01 + i], st[P11 + i]
    innov = z - st[ANGLE + i]  # y = z - H x⁻
    if wrap:
        innov = _wrap(innov)
    sk = p00 + r  # S = H P⁻ Hᵀ + R
    k0, k1 = p00 / sk, p01 / sk  # K = P⁻ Hᵀ S⁻¹
    st[ANGLE + i] += k0 * innov  # x = x⁻ + K y
    st[DRIFT + i] += k1 * innov
    if wrap:
        st[ANGLE + i] = _wrap(st[ANGLE + i])
    # P = (I-KH) P⁻ (I-KH)ᵀ + K R Kᵀ, I-KH = [[1-k0, 0], [-k1, 1]]
    a = 1.0 - k0
    st[P00 + i] = a * a * p00 + k0 * k0 * r
    st[P01 + i] = a * (p01 - k1 * p00) + k0 * k1 * r
    st[P11 + i] = k1 * k1 * p00 - 2.0 * k1 * p01 + p11 + k1 * k1 * r


@njit(cache=True)
def _update_drift(st: np.ndarray, i: int, z: float, r: float) -> None:
    """Measurement of drift i (H = [0, 1]) with variance r: the stationary-gyro mean."""
    p00, p01, p11 = st[P00 + i], st[P01 + i], st[P11 + i]
    innov = z - st[DRIFT + i]
    sk = p11 + r
    k0, k1 = p01 / sk, p11 / sk
    st[ANGLE + i] += k0 * innov
    st[DRIFT + i] += k1 * innov
    if i != 1:  # roll and yaw: circular
        st[ANGLE + i] = _wrap(st[ANGLE + i])
    # P = (I-KH) P⁻ (I-KH)ᵀ + K R Kᵀ, I-KH = [[1, -k0], [0, 1-k1]]
    b = 1.0 - k1
    st[P00 + i] = p00 - 2.0 * k0 * p01 + k0 * k0 * p11 + k0 * k0 * r
    st[P01 + i] = b * (p01 - k0 * p11) + k0 * k1 * r
    st[P11 + i] = b * b * p11 + k1 * k1 * r


@njit(cache=True)
def _finish_init(par: np.ndarray, st: np.ndarray) -> None:
    n = max(st[INIT_N], 1.0)
    worst = 0.0
    for i in range(3):
        mean = st[SUM + i] / n
        worst = max(worst, max(st[SUMSQ + i] / n - mean * mean, 0.0))
    if n >= 2 and worst <= par[4] ** 2:
        for i in range(3):
            mean = st[SUM + i] / n
            var = max(st[SUMSQ + i] / n - mean * mean, 0.0)
            # variance of a mean of n samples; never below the stated gyro noise
            _update_drift(st, i, mean, max(var, par[0] ** 2) / n)
    # not at rest: no stationary estimate; the drifts keep their prior and are learned
    st[INIT_DONE] = 1.0


@njit(cache=True)
def reset(st: np.ndarray, keep_drift: bool) -> None:
    """Forget the attitude; with ``keep_drift`` (and a finished init) keep drifts and their variance."""
    keep = keep_drift and st[INIT_DONE] > 0
    drift = st[DRIFT : DRIFT + 3].copy()
    p11 = st[P11 : P11 + 3].copy()
    st[:] = 0.0
    st[LAST_T] = math.nan
    st[LAST_MAG : LAST_MAG + 3] = math.nan
    if keep:
        st[DRIFT : DRIFT + 3] = drift
        st[P11 : P11 + 3] = p11
        st[INIT_DONE] = 1.0


@njit(cache=True)
def run_batch(
    par: np.ndarray,
    st: np.ndarray,
    t_s: np.ndarray,
    gyr: np.ndarray,
    meas: np.ndarray,
    out_rpy: np.ndarray,
    out_var: np.ndarray,
    out_bias: np.ndarray,
    out_bvar: np.ndarray,
    flags: np.ndarray,
) -> None:
    """One batch over the measurements of ``prepare`` (``meas`` columns C_*); ``flags`` (N, 2)
    bool: initializing, restarted."""
    q_ang = par[0] ** 2  # gyro noise: angle variance per dt²
    q_b = par[1] ** 2  # drift random walk: variance per s
    acc_bias_var = (par[6] / GRAVITY_M_S2) ** 2  # the tilt an accelerometer bias leaves (SensorParams.acc_bias_m_s2), rad²
    for k in range(t_s.shape[0]):
        tk = t_s[k]
        dt = 0.0 if math.isnan(st[LAST_T]) else tk - st[LAST_T]
        if dt > par[5]:
            # the gyro cannot bridge a gap: start the angles again, keep the drifts
            reset(st, True)
            flags[k, 1] = True
            dt = 0.0
        st[LAST_T] = tk
        if st[TILT_INIT] == 0:
            if meas[k, C_DIST] == 0.0:
                # eq. 11 initial state from the first measurement; P0 = its variance
                st[ANGLE], st[ANGLE + 1] = meas[k, C_ROLL], meas[k, C_PITCH]
                st[P00], st[P00 + 1] = meas[k, C_VROLL], meas[k, C_VPITCH]
                st[P01] = st[P01 + 1] = 0.0
                st[P00 + 2] = math.pi**2  # yaw unknown until the magnetometer speaks
                st[P01 + 2] = 0.0
                if st[INIT_DONE] == 0:
                    for i in range(3):
                        st[P11 + i] = par[2] ** 2
                    st[INIT_START] = tk
                st[TILT_INIT] = 1.0
        else:
            # prediction (eq. 12-14): x⁻ = A x + B u, P⁻ = A P Aᵀ + Q, per axis
            dt2 = dt * dt
            for i in range(3):
                st[ANGLE + i] += dt * (gyr[k, i] - st[DRIFT + i])
                st[P00 + i] = st[P00 + i] - 2.0 * dt * st[P01 + i] + dt2 * st[P11 + i] + q_ang * dt2
                st[P01 + i] = st[P01 + i] - dt * st[P11 + i]
                st[P11 + i] = st[P11 + i] + q_b * dt
            st[ANGLE + 0] = _wrap(st[ANGLE + 0])  # roll and yaw are circular (atan2 measures them in (-π, π])
            st[ANGLE + 2] = _wrap(st[ANGLE + 2])
            if meas[k, C_DIST] == 0.0:
                _update_angle(st, 0, meas[k, C_ROLL], meas[k, C_VROLL], True)
                _update_angle(st, 1, meas[k, C_PITCH], meas[k, C_VPITCH], False)
        if meas[k, C_USE_MAG] != 0.0 and st[TILT_INIT] > 0:
            if st[YAW_INIT] == 0:
                st[ANGLE + 2] = meas[k, C_YAW]
                st[P00 + 2] = meas[k, C_VYAW]
                st[P01 + 2] = 0.0
                st[YAW_INIT] = 1.0
            else:
                _update_angle(st, 2, meas[k, C_YAW], meas[k, C_VYAW], True)
        if st[TILT_INIT] > 0 and st[INIT_DONE] == 0:
            for i in range(3):
                st[SUM + i] += gyr[k, i]
                st[SUMSQ + i] += gyr[k, i] * gyr[k, i]
            st[INIT_N] += 1.0
            if tk - st[INIT_START] >= par[3]:
                _finish_init(par, st)
            flags[k, 0] = st[INIT_DONE] == 0
        for i in range(3):
            out_rpy[k, i] = st[ANGLE + i]
            out_var[k, i] = st[P00 + i] + (acc_bias_var if i < 2 else 0.0)
            out_bias[k, i] = st[DRIFT + i]
            out_bvar[k, i] = st[P11 + i]
        if not (math.isfinite(st[ANGLE] + st[ANGLE + 1] + st[ANGLE + 2]) and math.isfinite(st[P00] + st[P00 + 1] + st[P00 + 2])):
            # numerical failure: start again from the next sample, keep nothing
            reset(st, False)
            st[LAST_T] = tk
            flags[k, 1] = True


@njit(cache=True)
def prepare(mpar: np.ndarray, ref: np.ndarray, acc: np.ndarray, mag: np.ndarray, has_mag: np.ndarray, mag_present: bool, meas: np.ndarray) -> bool:
    """The measurements of a batch (eq. 1, 2, 10, corrected as in ``measurements``, whose
    vectorised functions they equal, and their variances), the accelerometer disturbance and
    the magnetic disturbance against ``ref`` (field strength µT, dip rad; NaN: learned here
    as the median of this batch's usable samples) and against the strengths the Earth's field
    can have (``SensorParams``). Returns whether any field sample was disturbed. ``meas``
    (N × N_MEAS) gets the C_* columns."""
    n = acc.shape[0]
    norm_m = np.empty(n)
    dip_m = np.empty(n)
    learn = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        fx, fy, fz = acc[k, 0], acc[k, 1], acc[k, 2]
        roll = math.atan2(-fy, -fz)  # eq. 2, atan2 form
        pitch = math.atan2(fx, math.sqrt(fy * fy + fz * fz))  # eq. 1, corrected
        norm_a = math.sqrt(fx * fx + fy * fy + fz * fz)
        sig_roll = mpar[M_ACC_NOISE] / max(math.hypot(fy, fz), 1e-9)
        sig_pitch = mpar[M_ACC_NOISE] / max(norm_a, 1e-9)
        disturbed = abs(norm_a - GRAVITY_M_S2) > mpar[M_ACC_DIST]
        meas[k, C_ROLL], meas[k, C_PITCH] = roll, pitch
        meas[k, C_VROLL], meas[k, C_VPITCH] = sig_roll * sig_roll, sig_pitch * sig_pitch
        meas[k, C_DIST] = 1.0 if disturbed else 0.0
        meas[k, C_YAW], meas[k, C_VYAW], meas[k, C_USE_MAG] = 0.0, 0.0, 0.0
        if mag_present:
            m0, m1, m2 = (mag[k, 0], mag[k, 1], mag[k, 2]) if has_mag[k] else (1.0, 1.0, 1.0)
            sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
            x_h = m0 * cp + m1 * sp * sr + m2 * sp * cr  # eq. 10, corrected (AN4248 eq. 22)
            y_h = m1 * cr - m2 * sr
            meas[k, C_YAW] = math.atan2(-y_h, x_h)
            b_h = max(math.hypot(x_h, y_h), 1e-9)
            mm = m0 * m0 + m1 * m1 + m2 * m2
            b_v = math.sqrt(max(mm - b_h * b_h, 0.0))
            # heading noise: field noise over the horizontal field, plus roll error tilting it
            meas[k, C_VYAW] = (mpar[M_MAG_NOISE] / b_h) ** 2 + (b_v / b_h) ** 2 * sig_roll * sig_roll
            # dip = angle between the field and the horizontal, from the accelerometer's "up"
            norm_m[k] = math.sqrt(mm)
            na = max(norm_a, 1e-9)
            up_dot_m = -(fx * m0 + fy * m1 + fz * m2) / na
            dip_m[k] = math.asin(max(-1.0, min(1.0, -up_dot_m / max(norm_m[k], 1e-9))))
            learn[k] = has_mag[k] and not disturbed and mpar[M_EARTH_MIN] <= norm_m[k] <= mpar[M_EARTH_MAX]
    if not mag_present:
        return False
    if learn.any():
        if math.isnan(ref[0]):
            ref[0] = np.median(norm_m[learn])
        if math.isnan(ref[1]):
            ref[1] = np.median(dip_m[learn])
    any_bad = False
    for k in range(n):
        bad = not mpar[M_EARTH_MIN] <= norm_m[k] <= mpar[M_EARTH_MAX]  # not the Earth's field (SensorParams)
        if not bad and not (math.isnan(ref[0]) or math.isnan(ref[1])):
            bad = abs(norm_m[k] - ref[0]) > mpar[M_MAG_NORM] * ref[0] or abs(dip_m[k] - ref[1]) > mpar[M_MAG_DIP]
        if bad and has_mag[k]:
            any_bad = True
        meas[k, C_USE_MAG] = 1.0 if has_mag[k] and meas[k, C_DIST] == 0.0 and not bad else 0.0
    return any_bad


@njit(cache=True)
def run_device(
    par: np.ndarray,
    mpar: np.ndarray,
    st: np.ndarray,
    ref: np.ndarray,
    frame_m: np.ndarray,
    cal: np.ndarray,
    calibrated: bool,
    t_s: np.ndarray,
    acc: np.ndarray,
    gyr: np.ndarray,
    mag: np.ndarray,
    mag_present: bool,
    rows: np.ndarray,
    status: np.ndarray,
) -> None:
    """One batch in the device's axes (as ``mekf_kernel.run_device``): frame and calibration,
    ``prepare``, ``run_batch``, then ``rows`` (``batch_kernel`` layout; the quaternion from
    the Euler angles, the covariance diagonal). ``status`` (the filter's, kept from batch to
    batch) gets [at rest, magnetic disturbance seen]; a batch without a magnetometer leaves the
    second as it was. At rest means every rate is explained by the drift within ``par[4]`` and
    no sample was accelerometer-disturbed."""
    n = t_s.shape[0]
    acc_f, gyr_f, mag_f = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    has_mag = np.empty(n, dtype=np.bool_)
    to_frd(frame_m, cal, calibrated, acc, gyr, mag, acc_f, gyr_f, mag_f, has_mag, st[LAST_MAG : LAST_MAG + 3])
    meas = np.empty((n, N_MEAS))
    bad = prepare(mpar, ref, acc_f, mag_f, has_mag, mag_present, meas)
    out_rpy, out_var, out_bias, out_bvar = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    flags = np.zeros((n, 2), dtype=np.bool_)
    run_batch(par, st, t_s, gyr_f, meas, out_rpy, out_var, out_bias, out_bvar, flags)
    rest = True
    for k in range(n):
        r = rows[k]
        roll, pitch, yaw = out_rpy[k, 0], out_rpy[k, 1], out_rpy[k, 2]
        cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
        cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
        cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        q0 = cr * cp * cy + sr * sp * sy
        sign = -1.0 if q0 < 0.0 else 1.0  # w >= 0 on the wire
        r[ROW_Q] = sign * q0
        r[ROW_Q + 1] = sign * (sr * cp * cy - cr * sp * sy)
        r[ROW_Q + 2] = sign * (cr * sp * cy + sr * cp * sy)
        r[ROW_Q + 3] = sign * (cr * cp * sy - sr * sp * cy)
        finite = True
        e2 = 0.0
        for i in range(3):
            r[ROW_RPY + i] = out_rpy[k, i]
            r[ROW_COV + 4 * i] = out_var[k, i]  # the angle covariance is diagonal
            r[ROW_BIAS + i] = out_bias[k, i]
            r[ROW_BSIG + i] = math.sqrt(out_bvar[k, i])
            finite = finite and math.isfinite(out_rpy[k, i])
            d = gyr_f[k, i] - out_bias[k, i]
            e2 += d * d
        r[ROW_INIT] = 1.0 if flags[k, 0] or not finite else 0.0
        r[ROW_RESTART] = 1.0 if flags[k, 1] else 0.0
        r[ROW_ACCD] = meas[k, C_DIST]
        r[ROW_MAGU] = meas[k, C_USE_MAG]
        if not math.sqrt(e2) < par[4] or meas[k, C_DIST] != 0.0:
            rest = False
    status[0] = 1.0 if rest else 0.0
    if mag_present:
        status[1] = 1.0 if bad else 0.0


@njit(cache=True)
def run_wire(
    par: np.ndarray,
    mpar: np.ndarray,
    st: np.ndarray,
    ref: np.ndarray,
    cal: np.ndarray,
    calibrated: bool,
    frame: int,
    buf: np.ndarray,
    has_last: bool,
    last_seq: int,
    last_t: float,
    thr: np.ndarray,
    align: np.ndarray,
    summary: np.ndarray,
    last: np.ndarray,
    out: np.ndarray,
    status: np.ndarray,
) -> tuple[int, int, int, int, float, float, int]:
    """RawBatch bytes to the AttitudeBatch's float arrays in one call, as
    ``mekf_kernel.run_wire`` (``status`` as ``run_device``'s)."""
    code, seq, frame_m, t, acc, gyr, mag, has_mag = open_batch(buf, has_last, last_seq, last_t, frame, out)
    if code != OK:
        return no_batch(code, seq)
    n = t.shape[0]
    rows = np.zeros((n, N_ROW))
    run_device(par, mpar, st, ref, frame_m, cal, calibrated, t, acc, gyr, mag if has_mag else acc, has_mag, rows, status)
    st_code, size = close_batch(rows, t, thr, calibrated, True, frame_m, align, summary, last, out)
    return code, seq, st_code, size, t[0], t[n - 1], n
