"""The paper filter's recursion (eq. 12-17 as three 2-state filters), compiled with numba.

The only implementation of the per-sample steps; ``service.core.paper_filter`` holds the
settings and the state, prepares the measurements (vectorised) and documents the design.

State vector ``st`` (float64[27]); axis order (roll, pitch, yaw):
    0-2 angle, 3-5 drift, 6-8 P00, 9-11 P01, 12-14 P11, 15-17 Σω, 18-20 Σω² (init window),
    21 tilt initialised, 22 yaw initialised, 23 init done, 24 init start t, 25 init n,
    26 last t (NaN: none)
Params ``par``: gyr_noise_rad_s, bias_random_walk_rad_s2, bias_prior_rad_s, init_window_s,
    rest_gyro_std_rad_s, max_gap_s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

ANGLE, DRIFT, P00, P01, P11, SUM, SUMSQ = 0, 3, 6, 9, 12, 15, 18
TILT_INIT, YAW_INIT, INIT_DONE, INIT_START, INIT_N, LAST_T = 21, 22, 23, 24, 25, 26
N_STATE = 27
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
    if i == 2:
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
    roll_m: np.ndarray,
    pitch_m: np.ndarray,
    yaw_m: np.ndarray,
    var_roll: np.ndarray,
    var_pitch: np.ndarray,
    var_yaw: np.ndarray,
    disturbed: np.ndarray,
    use_mag: np.ndarray,
    out_rpy: np.ndarray,
    out_var: np.ndarray,
    out_bias: np.ndarray,
    out_bvar: np.ndarray,
    flags: np.ndarray,
) -> None:
    """One batch; ``flags`` (N, 2) bool: initializing, restarted."""
    q_ang = par[0] ** 2  # gyro noise: angle variance per dt²
    q_b = par[1] ** 2  # drift random walk: variance per s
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
            if not disturbed[k]:
                # eq. 11 initial state from the first measurement; P0 = its variance
                st[ANGLE], st[ANGLE + 1] = roll_m[k], pitch_m[k]
                st[P00], st[P00 + 1] = var_roll[k], var_pitch[k]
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
            st[ANGLE + 2] = _wrap(st[ANGLE + 2])
            if not disturbed[k]:
                _update_angle(st, 0, roll_m[k], var_roll[k], False)
                _update_angle(st, 1, pitch_m[k], var_pitch[k], False)
        if use_mag[k] and st[TILT_INIT] > 0:
            if st[YAW_INIT] == 0:
                st[ANGLE + 2] = yaw_m[k]
                st[P00 + 2] = var_yaw[k]
                st[P01 + 2] = 0.0
                st[YAW_INIT] = 1.0
            else:
                _update_angle(st, 2, yaw_m[k], var_yaw[k], True)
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
            out_var[k, i] = st[P00 + i]
            out_bias[k, i] = st[DRIFT + i]
            out_bvar[k, i] = st[P11 + i]
        if not (math.isfinite(st[ANGLE] + st[ANGLE + 1] + st[ANGLE + 2]) and math.isfinite(st[P00] + st[P00 + 1] + st[P00 + 2])):
            # numerical failure: start again from the next sample, keep nothing
            reset(st, False)
            st[LAST_T] = tk
            flags[k, 1] = True
