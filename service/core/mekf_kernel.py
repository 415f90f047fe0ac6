"""The ``mekf`` recursion, compiled with numba: one call runs a whole batch.

This is the only implementation of the filter's per-sample steps; ``service.core.mekf``
holds its settings and state and documents the design. Everything here is plain arrays so
that numba compiles it (``cache=True``: compiled once per machine, then loaded).

State arrays (owned by ``MekfState``):
    q (4)            ned_from_body quaternion w, x, y, z
    bias (3)         gyro bias, rad/s, FRD
    p (6, 6)         covariance of (δθ in NED, δb)
    acc_lp_n (3)     low-passed specific force in NED, m/s²
    gyr_lp, acc_lp   rest detector low-passes (body)
    sc (N_SCALARS)   the scalars below, by index; NaN means "none"
Params: ``PARAMS`` names, in order, the float array the kernel takes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core.batch_kernel import N_ROW, ROW_ACCD, ROW_BIAS, ROW_BSIG, ROW_COV, ROW_INIT, ROW_MAGU, ROW_Q, ROW_RESTART, ROW_RPY, to_frd
from service.core.params import GRAVITY_M_S2
from service.core.wire_kernel import OK, close_batch, no_batch, open_batch

# scalar slots of the state
INITIALISED, YAW_KNOWN, KEEP_BIAS, LAST_T, ACC_VAR, REST_SINCE, AT_REST, MAG_DISTURBED = range(8)
MAG_REF_NORM, MAG_REF_DIP, MAG_REF_N, MAG_CAND_NORM, MAG_CAND_DIP, MAG_CAND_SINCE, MAG_LAST_T, FIXED_REF = range(8, 16)
WARM, STILL_SINCE = 16, 17  # started from a remembered bias, not yet checked; still since
# the magnetometer's delay behind the gyro (s) and its estimator (``_mag``): high-passed
# heading innovation and its sensitivity to the delay, and their running sums
MAG_DELAY, MAG_HP_Y, MAG_HP_G, MAG_SGG, MAG_SGY = 18, 19, 20, 21, 22
# the device's sample period (a running median of its steps: DT_NOM_STEP up or down per step)
# and the raw gyro of the previous row, for a step that spans rows the device dropped
DT_NOM, W_PREV = 23, 24  # W_PREV .. W_PREV + 2
# the device's last magnetometer sample, raw µT in its own axes (``batch_kernel.to_frd``: a row
# that repeats it is no new sample)
LAST_MAG = 27  # LAST_MAG .. LAST_MAG + 2
# the heading check (``_mag``): the field's heading against the filter's, low-passed as a unit
# vector (cos, sin), since when it has disagreed beyond the gate, how often the filter has
# taken the field's heading again because of it, and by how much the last time (rad)
HEAD_C, HEAD_S, HEAD_SINCE, HEAD_FAULTS, HEAD_JUMP = 30, 31, 32, 33, 34
# the level check (``_level_check``): since when the low-passed specific force has disagreed with
# the filter's vertical beyond the gate, how often the filter has been leveled again, and by how much
LEVEL_SINCE, LEVEL_FAULTS, LEVEL_JUMP = 35, 36, 37
# while a check's gate is exceeded and it has not yet acted: the disagreement squared (rad²),
# which the published covariance carries meanwhile; within the heading check's gate, the heading
# disagreement's excess over ``heading_excess_sigmas`` σ (0 otherwise)
HEAD_PEND, LEVEL_PEND = 38, 39
# the rest detector: the direction of the low-passed specific force (body) when the device
# began to read steady, which must hold while it is at rest
REST_F = 40  # REST_F .. REST_F + 2
REST_FLP = 43  # REST_FLP .. REST_FLP + 2: the specific force low-passed over REST_DIR_TAU_S (body)
# the direction of that low-pass (body) when the device came to be at rest: its turn since, over
# the time since, is the mean rate the at-rest updates took for the bias
REST_F_AT = 46  # REST_F_AT .. REST_F_AT + 2
REST_AT_SINCE = 49  # since when the device has been at rest (NaN: not at rest)
# the low-pass at the last sample at rest (the sample that ends a rest may carry the push that ends it)
REST_F_LAST = 50  # REST_F_LAST .. REST_F_LAST + 2
REST_P0 = 53  # the trace of the bias's variance (``p``) when the device came to be at rest, rad²/s²
# the field's heading over a rest (``_rest_yaw``): the attitude and the time the fit is against,
# the sums of the line fitted to the field's heading against the time since, of the filter's own
# rate about the body's vertical at each of its samples, and (while turning) the fit's length due
REST_Q0 = 54  # REST_Q0 .. REST_Q0 + 3
REST_YN, REST_YT, REST_YTT, REST_YP, REST_YTP, REST_YPP, REST_Y0, REST_YT0, REST_YR, REST_YW = range(58, 68)
# the field showed the rest turning about the vertical: not at rest until the filter's own rate
# about the vertical, with the bias corrected, is within 3σ of none; how often, the last rate (rad/s)
YAW_TURNING, YAW_TURNS, YAW_TURN_RATE = 68, 69, 70
# the fit's sums as they were at its last split (the fit's early part), and when the next split is due
REST_YE = 71  # REST_YE .. REST_YE + 5: n, Σt, Σt², Σψ, Σtψ, Σψ² of the early part
REST_YSPLIT = 77
# gait (``_gait``): the specific force's strength averaged in bins of GAIT_BIN_S (the bin under
# way: its start, sum and count), the last GAIT_BINS of them in a ring (how many have gone in
# since the window began: the next goes to that count modulo GAIT_BINS), the mean square of
# the rate about the horizontal axes, when the last window read as a walk, the rate about the
# vertical low-passed over ``acc_lp_tau_s`` (rad/s), how long the device has read as walking
# (s), and how many windows in a row have read as a walk
GAIT_BIN_T, GAIT_BIN_SUM, GAIT_BIN_N, GAIT_FILL, GAIT_H2, GAIT_LAST, GAIT_VLP, GAIT_WALK_S, GAIT_RUN = range(78, 87)
GAIT_RING = 87  # GAIT_RING .. GAIT_RING + GAIT_BINS - 1
GAIT_BINS = 125  # 2.5 s of bins: four steps or more at any walking cadence
# the variance of the rate about the vertical that the field's heading fitted over the rest so
# far allows (``_rest_yaw``; rad²/s², infinite from the rest's start until its fit gives one,
# and while no field is fitted over it); until when a device the field has shown turning about
# the vertical through a rest publishes a later rest's bias along the vertical no better than
# that rest's own fit bounds it (0: none), and up to what variance
REST_YVR, YAW_DOUBT, YAW_DOUBT_VAR = GAIT_RING + GAIT_BINS, GAIT_RING + GAIT_BINS + 1, GAIT_RING + GAIT_BINS + 2
N_SCALARS = YAW_DOUBT_VAR + 1
GAIT_BIN_S = 0.02  # the strength is read at 50 Hz, whatever the device's rate
GAIT_HOP = 25  # a window is judged every 0.5 s
GAIT_LAG_MIN, GAIT_LAG_MAX = 15, 40  # a step (or stride) takes 0.3-0.8 s: cadences of 1.25-3.3 Hz
GAIT_AC_MIN = 0.5  # the strength's autocorrelation at that lag: a periodic load
GAIT_SD_MIN = 0.5  # m/s²: the load of a step (a walker's phone: 1-2 m/s² RMS)
GAIT_SWAY_MAX = math.radians(60.0)  # rad/s RMS about the horizontal: a device carried, not waved or swung
GAIT_HOLD_S = 2.5  # a walk read holds this long (a turn, a stumble: a window or four that miss)
GAIT_RUN_MIN = 2  # windows in a row (3 s): a walk is many steps, a hand's few swings are not
REST_DIR_TAU_S = 0.05  # fast, so that a push's transient is gone within 0.1 s
MAG_FAULT_LP_S = 0.5  # the low-pass of the heading disagreement, s
MAG_WHITE_HZ = 50.0  # at most this many independent field samples a second (``_rest_yaw``)
YAW_FIT_MIN_S = 1.0  # the shortest line fitted to the field's heading that is judged, s
YAW_DOUBT_S = 30.0  # how long a rest the field showed turning makes later rests doubtful, s
YAW_FIT_CHI2 = 11.8  # χ² with 2 degrees of freedom beyond which two lines fit it better than one (p 0.27 %)
# the device's, not the attitude's: kept through a restart (``_reset``, ``Mekf.reset``)
KEPT_ON_RESET = (MAG_REF_NORM, MAG_REF_DIP, MAG_REF_N, FIXED_REF, MAG_DELAY, MAG_SGG, MAG_SGY, DT_NOM)
# one odd step (a stamp 10 µs after the last, a gap) moves the median by 2 %, and a device that
# changes its rate for good is followed within 35 steps per halving or doubling
DT_NOM_STEP = 0.02
DROPPED_STEP = 1.75  # a step longer than this many sample periods spans dropped rows
_KEPT_MASK = np.array([i in KEPT_ON_RESET for i in range(N_SCALARS)])
# "none" (NaN) in a fresh block; the others start at 0 (``new_scalars``, ``_reset``)
NONE_WHEN_FRESH = (
    LEVEL_SINCE,
    HEAD_SINCE,
    LAST_T,
    REST_SINCE,
    MAG_CAND_SINCE,
    MAG_LAST_T,
    STILL_SINCE,
    REST_AT_SINCE,
    REST_YT0,
    GAIT_BIN_T,
    GAIT_LAST,
    MAG_DELAY,
    MAG_HP_Y,
    DT_NOM,
    W_PREV,
    W_PREV + 1,
    W_PREV + 2,
    LAST_MAG,
    LAST_MAG + 1,
    LAST_MAG + 2,
)
_NONE_MASK = np.array([i in NONE_WHEN_FRESH for i in range(N_SCALARS)])
MAG_DELAY_HP_S = 1.0  # the high-pass that keeps slowly varying field errors out of the delay's estimate, s
MAG_DELAY_MEMORY_S = 120.0  # the estimate's memory (a sensor's delay is a property of the part), s
MAG_DELAY_MAX_S = 0.1  # the delay estimated stays within 0 … this, s

PARAMS = (
    "acc_noise_m_s2",
    "gyr_noise_rad_s",
    "mag_noise_uT",
    "gyr_scale_error",
    "bias_prior_rad_s",
    "bias_random_walk_rad_s2",
    "acc_lp_tau_s",
    "acc_lp_velocity_m_s",
    "acc_release_s",
    "mag_heading_sys_rad",
    "mag_tau_s",
    "mag_norm_limit",
    "mag_dip_limit_rad",
    "mag_new_field_s",
    "rest_gyr_rad_s",
    "rest_acc_m_s2",
    "rest_rate_rad_s",
    "rest_min_s",
    "rest_tau_s",
    "max_gap_s",
    "budget_gyr_scale_error",
    "budget_scale_horizon_s",
    "budget_rotation_walk",
    "budget_mag_heading_rad",
    "mag_delay_s",
    "mag_delay_sigma_s",
    "gyr_scale_white_s",
    "earth_field_min_uT",
    "earth_field_max_uT",
    "acc_bias_m_s2",
    "mag_fault_sigmas",
    "mag_fault_min_rad",
    "mag_fault_s",
    "level_fault_sigmas",
    "level_fault_min_rad",
    "level_fault_s",
    "level_fault_norm",
    "bias_repeatability_rad_s",
    "mag_dip_sigmas",
    "rest_turn_rad",
    "heading_excess_sigmas",
    "rest_yaw_sigmas",
    "rest_yaw_rate_rad_s",
    "walk_speed_m_s",
    "walk_field_m",
)
(
    P_ACC,
    P_GYR,
    P_MAG,
    P_KSF,
    P_BPRIOR,
    P_BRW,
    P_LPTAU,
    P_LPVEL,
    P_RELEASE,
    P_MAGSYS,
    P_MAGTAU,
    P_MAGNORM,
    P_MAGDIP,
    P_MAGNEW,
    P_RESTGYR,
    P_RESTACC,
    P_RESTRATE,
    P_RESTMIN,
    P_RESTTAU,
    P_MAXGAP,
    P_BKSF,
    P_BHOR,
    P_BWALK,
    P_BMAG,
    P_MAGDELAY,
    P_MAGDELAYSIG,
    P_KSFWHITE,
    P_EARTHMIN,
    P_EARTHMAX,
    P_ACCBIAS,
    P_FAULTSIG,
    P_FAULTMIN,
    P_FAULTS,
    P_LFSIG,
    P_LFMIN,
    P_LFS,
    P_LFNORM,
    P_BREPEAT,
    P_MAGDIPSIG,
    P_RESTTURN,
    P_HEADEXCESS,
    P_RESTYAWSIG,
    P_RESTYAWRATE,
    P_WALKSPEED,
    P_WALKFIELD,
) = range(len(PARAMS))


def new_scalars() -> np.ndarray:
    """A fresh scalar block: nothing initialised, no times, no references."""
    sc = np.zeros(N_SCALARS)
    sc[_NONE_MASK] = math.nan
    return sc


@njit(cache=True)
def _mv(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a @ v for a small matrix and a vector."""
    out = np.zeros(a.shape[0])
    for i in range(a.shape[0]):
        acc = 0.0
        for m_ in range(a.shape[1]):
            acc += a[i, m_] * v[m_]
        out[i] = acc
    return out


@njit(cache=True)
def _dcm(q: np.ndarray) -> np.ndarray:
    c = np.empty((3, 3))
    _dcm_into(q, c)
    return c


@njit(cache=True)
def _normalise(q: np.ndarray) -> None:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n


@njit(cache=True)
def _mul_exp(q: np.ndarray, v0: float, v1: float, v2: float, left: bool) -> None:
    """q ← exp(v) ⊗ q (``left``) or q ⊗ exp(v), in place and normalised: no allocation on the
    per-sample path."""
    angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle < 1e-12:
        e0, e1, e2, e3 = 1.0, 0.5 * v0, 0.5 * v1, 0.5 * v2
    else:
        sn = math.sin(0.5 * angle) / angle
        e0, e1, e2, e3 = math.cos(0.5 * angle), sn * v0, sn * v1, sn * v2
    if left:
        a0, a1, a2, a3, b0, b1, b2, b3 = e0, e1, e2, e3, q[0], q[1], q[2], q[3]
    else:
        a0, a1, a2, a3, b0, b1, b2, b3 = q[0], q[1], q[2], q[3], e0, e1, e2, e3
    q[0] = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    q[1] = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    q[2] = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    q[3] = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
    _normalise(q)


@njit(cache=True)
def _dcm_into(q: np.ndarray, c: np.ndarray) -> None:
    """C(q) (ned_from_body) into ``c`` (3×3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    c[0, 0] = 1 - 2 * (y * y + z * z)
    c[0, 1] = 2 * (x * y - w * z)
    c[0, 2] = 2 * (x * z + w * y)
    c[1, 0] = 2 * (x * y + w * z)
    c[1, 1] = 1 - 2 * (x * x + z * z)
    c[1, 2] = 2 * (y * z - w * x)
    c[2, 0] = 2 * (x * z - w * y)
    c[2, 1] = 2 * (y * z + w * x)
    c[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def _rotate_by(v: np.ndarray, d0: float, d1: float, d2: float) -> None:
    """v ← C(exp(δθ)) v in place: a vector kept in NED follows a correction δθ."""
    angle = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if angle < 1e-12:
        w, x, y, z = 1.0, 0.5 * d0, 0.5 * d1, 0.5 * d2
    else:
        sn = math.sin(0.5 * angle) / angle
        w, x, y, z = math.cos(0.5 * angle), sn * d0, sn * d1, sn * d2
    v0, v1, v2 = v[0], v[1], v[2]
    v[0] = (1 - 2 * (y * y + z * z)) * v0 + 2 * (x * y - w * z) * v1 + 2 * (x * z + w * y) * v2
    v[1] = 2 * (x * y + w * z) * v0 + (1 - 2 * (x * x + z * z)) * v1 + 2 * (y * z - w * x) * v2
    v[2] = 2 * (x * z - w * y) * v0 + 2 * (y * z + w * x) * v1 + (1 - 2 * (x * x + y * y)) * v2


@njit(cache=True)
def euler_j(q: np.ndarray) -> np.ndarray:
    """J = E⁻¹ (singular at pitch ±90°, where the Euler angles are; cos θ is floored at 1e-6)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    cp = max(math.sqrt(max(1.0 - sp * sp, 0.0)), 1e-6)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    cy, sy = math.cos(yaw), math.sin(yaw)
    j = np.zeros((3, 3))
    j[0, 0], j[0, 1] = cy / cp, sy / cp
    j[1, 0], j[1, 1] = -sy, cy
    j[2, 0], j[2, 1], j[2, 2] = cy * sp / cp, sy * sp / cp, 1.0
    return j


@njit(cache=True)
def _euler_j_into(q: np.ndarray, j: np.ndarray) -> None:
    """``euler_j`` into ``j`` (3×3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    cp = max(math.sqrt(max(1.0 - sp * sp, 0.0)), 1e-6)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    cy, sy = math.cos(yaw), math.sin(yaw)
    j[0, 0], j[0, 1], j[0, 2] = cy / cp, sy / cp, 0.0
    j[1, 0], j[1, 1], j[1, 2] = -sy, cy, 0.0
    j[2, 0], j[2, 1], j[2, 2] = cy * sp / cp, sy * sp / cp, 1.0


@njit(cache=True)
def _propagate(p: np.ndarray, c: np.ndarray, dt: float, q_th: float, q_b: float, gdd: np.ndarray, ptb: np.ndarray) -> None:
    """P = F P Fᵀ + Q, F = [[I, -G], [0, I]], G = C dt, by blocks (A = Pθθ, B = Pθb, D = Pbb):
    Pθb' = B - G D,  Pθθ' = A - G Bᵀ - B Gᵀ + G D Gᵀ + q_θ I,  Pbb' = D + q_b I.
    ``gdd``, ``ptb`` (3×3) are scratch space."""
    for i in range(3):
        for j in range(3):
            acc_ = 0.0
            for l_ in range(3):
                acc_ += c[i, l_] * dt * p[3 + l_, 3 + j]
            gdd[i, j] = acc_  # G D
    for i in range(3):
        for j in range(3):
            ptb[i, j] = p[i, 3 + j] - gdd[i, j]
    for i in range(3):
        for j in range(i, 3):
            acc_ = p[i, j]
            for l_ in range(3):
                acc_ += -c[i, l_] * dt * p[j, 3 + l_] - p[i, 3 + l_] * c[j, l_] * dt + gdd[i, l_] * c[j, l_] * dt
            if i == j:
                acc_ += q_th
            p[i, j] = acc_
            p[j, i] = acc_
    for i in range(3):
        for j in range(3):
            p[i, 3 + j] = ptb[i, j]
            p[3 + j, i] = ptb[i, j]
        p[3 + i, 3 + i] += q_b


@njit(cache=True)
def _gain_update(p: np.ndarray, k: np.ndarray, a: np.ndarray, s_: np.ndarray, m: int, ks: np.ndarray) -> None:
    """P ← P - K Aᵀ - A Kᵀ + K S Kᵀ for any gain K (6×m), A = P Hᵀ (6×m), S = H P Hᵀ + R (m×m):
    the Joseph form expanded (the same matrix), symmetric by construction. ``ks`` is scratch."""
    for i in range(6):
        for j in range(m):
            acc = 0.0
            for l_ in range(m):
                acc += k[i, l_] * s_[l_, j]
            ks[i, j] = acc  # K S
    for i in range(6):
        for j in range(i, 6):
            acc = p[i, j]
            for l_ in range(m):
                acc += -k[i, l_] * a[j, l_] - a[i, l_] * k[j, l_] + ks[i, l_] * k[j, l_]
            p[i, j] = acc
            p[j, i] = acc


@njit(cache=True)
def _update(q: np.ndarray, bias: np.ndarray, p: np.ndarray, h: np.ndarray, y: np.ndarray, r: np.ndarray, freeze_tilt: bool, wk: np.ndarray, dth: np.ndarray, pb: np.ndarray, rb: np.ndarray) -> None:
    """Kalman update with the Joseph form; δθ into ``dth``. ``h`` (m×6), ``y`` (m), ``r`` (m):
    the diagonal of R (every measurement here has independent components). ``freeze_tilt``:
    zero gain on δθ_x, δθ_y (a Schmidt "consider" update; the Joseph form stays exact for any
    gain). ``wk`` (6×32) is scratch space: no allocation on the per-sample path.

    ``pb`` is the error budget: the covariance of the same estimator (this gain) under the
    budget's noise (``rb`` and the budget's Q); the Joseph form is exact for any gain, so
    ``pb`` is the error covariance of what is published when the budget describes the
    sensors, whatever the gain was designed for."""
    m = h.shape[0]
    ph, k, ikh, tmp = wk[:, 0:3], wk[:, 3:6], wk[:, 6:12], wk[:, 12:18]
    s_, si, dx = wk[0:3, 18:21], wk[0:3, 21:24], wk[:, 24]
    for i in range(6):  # P Hᵀ
        for j in range(m):
            acc = 0.0
            for l_ in range(6):
                acc += p[i, l_] * h[j, l_]
            ph[i, j] = acc
    for i in range(m):  # S = H P Hᵀ + R
        for j in range(m):
            acc = 0.0
            for l_ in range(6):
                acc += h[i, l_] * ph[l_, j]
            s_[i, j] = acc
        s_[i, i] += r[i]
    if m == 1:
        si[0, 0] = 1.0 / s_[0, 0]
    else:
        a, b, c = s_[0, 0], s_[0, 1], s_[0, 2]
        d, e, f = s_[1, 0], s_[1, 1], s_[1, 2]
        g, hh, ii = s_[2, 0], s_[2, 1], s_[2, 2]
        det = a * (e * ii - f * hh) - b * (d * ii - f * g) + c * (d * hh - e * g)
        si[0, 0], si[0, 1], si[0, 2] = (e * ii - f * hh) / det, (c * hh - b * ii) / det, (b * f - c * e) / det
        si[1, 0], si[1, 1], si[1, 2] = (f * g - d * ii) / det, (a * ii - c * g) / det, (c * d - a * f) / det
        si[2, 0], si[2, 1], si[2, 2] = (d * hh - e * g) / det, (b * g - a * hh) / det, (a * e - b * d) / det
    for i in range(6):  # K = P Hᵀ S⁻¹, δx = K y
        dxi = 0.0
        for j in range(m):
            acc = 0.0
            for l_ in range(m):
                acc += ph[i, l_] * si[l_, j]
            if freeze_tilt and i < 2:
                acc = 0.0
            k[i, j] = acc
            dxi += acc * y[j]
        dx[i] = dxi
    # P = (I-KH) P (I-KH)ᵀ + K R Kᵀ, expanded: P - K Aᵀ - A Kᵀ + K S Kᵀ with A = P Hᵀ and
    # S = H P Hᵀ + R; algebraically the Joseph form, so exact for any gain (the frozen and the
    # budget's), at two thirds of the products
    _gain_update(p, k, ph, s_, m, tmp)
    # the budget, same K: Pb = (I-KH) Pb (I-KH)ᵀ + K Rb Kᵀ
    ab, sb = ikh[:, 0:3], ikh[0:3, 3:6]
    for i_ in range(6):
        for j in range(m):
            acc = 0.0
            for l_ in range(6):
                acc += pb[i_, l_] * h[j, l_]
            ab[i_, j] = acc
    for i_ in range(m):
        for j in range(m):
            acc = 0.0
            for l_ in range(6):
                acc += h[i_, l_] * ab[l_, j]
            sb[i_, j] = acc
        sb[i_, i_] += rb[i_]
    _gain_update(pb, k, ab, sb, m, tmp)
    _mul_exp(q, dx[0], dx[1], dx[2], True)  # reset: q ← exp(δθ) ⊗ q
    for i in range(3):
        bias[i] += dx[3 + i]
        dth[i] = dx[i]


@njit(cache=True)
def _initialise(
    par: np.ndarray, sc: np.ndarray, q: np.ndarray, p: np.ndarray, pb: np.ndarray, acc_lp_n: np.ndarray, gyr_lp: np.ndarray, acc_lp: np.ndarray, t: float, f: np.ndarray, m: np.ndarray, has_m: bool
) -> None:
    roll = math.atan2(-f[1], -f[2])  # paper eq. 2, corrected (measurements.tilt_from_accel)
    pitch = math.atan2(f[0], math.sqrt(f[1] * f[1] + f[2] * f[2]))  # paper eq. 1, corrected
    has_m = has_m and _earth_field(par, math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]))
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    q[0], q[1], q[2], q[3] = cr * cp, sr * cp, cr * sp, -sr * sp  # yaw 0: ZYX with ψ = 0
    # one sample's vertical: its error is a rotation about a horizontal axis, the same about
    # North and East whatever the attitude (built in the Euler angles, as before session 21, a
    # phone held upright got the variance of its pitch about one axis and nearly none about the
    # other: 0.5° instead of 2.9° at 80° of pitch); the heading unknown until the field gives one
    var_tilt = _one_sample_tilt_var(par)
    pbb = p[3:, 3:].copy()
    p[:, :] = 0.0
    p[0, 0], p[1, 1], p[2, 2] = var_tilt, var_tilt, math.pi**2
    if sc[KEEP_BIAS] > 0:
        p[3:, 3:] = pbb
    else:
        for i in range(3):
            p[3 + i, 3 + i] = par[P_BPRIOR] ** 2
    sc[KEEP_BIAS] = 0.0
    pb[:, :] = p  # the budget starts from the same uncertainty
    if has_m:
        # the heading of the tilt-compensated field (paper eq. 10, corrected as in AN4248:
        # ψ = atan2(-y_h, x_h)) is the field's heading in the leveled frame, -atan2(n_E, n_N)
        mn = _mv(_dcm(q), m)
        horiz = math.hypot(mn[0], mn[1])
        if horiz > 1e-6:
            _heading_taken(par, q, p, pb, -math.atan2(mn[1], mn[0]), mn, horiz, (par[P_MAG] / horiz) ** 2)
        else:
            has_m = False
    sc[ACC_VAR] = 0.25
    acc_lp[:] = f
    sc[REST_FLP], sc[REST_FLP + 1], sc[REST_FLP + 2] = f[0], f[1], f[2]
    acc_lp_n[:] = _mv(_dcm(q), f)
    gyr_lp[:] = 0.0
    sc[INITIALISED] = 1.0
    sc[YAW_KNOWN] = 1.0 if has_m else 0.0
    sc[LAST_T] = t


@njit(cache=True)
def _one_sample_tilt_var(par: np.ndarray) -> float:
    """The tilt variance one accelerometer sample gives, allowing 0.5 m/s² of motion, rad²
    (the first tilt, and the level check's act)."""
    return (par[P_ACC] ** 2 + 0.25) / GRAVITY_M_S2**2


@njit(cache=True)
def _heading_h(mn: tuple[float, float, float], horiz: float) -> tuple[float, float]:
    """(hx, hy): how the heading read from the field ``mn`` (NED, µT; ``horiz`` its horizontal
    strength) moves with a tilt error about North and East (``_mag``)."""
    h2 = horiz * horiz
    return -mn[0] * mn[2] / h2, -mn[1] * mn[2] / h2


@njit(cache=True)
def _hph(cv: np.ndarray, hx: float, hy: float) -> float:
    """H P Hᵀ for a heading measurement read through the tilt, H = (hx, hy, 1, 0, 0, 0) (``_mag``)."""
    return hx * (hx * cv[0, 0] + 2.0 * hy * cv[0, 1] + 2.0 * cv[0, 2]) + hy * (hy * cv[1, 1] + 2.0 * cv[1, 2]) + cv[2, 2]


@njit(cache=True)
def _unit_into(sc: np.ndarray, to: int, frm: int) -> None:
    """sc[to : to + 3] = the unit vector of sc[frm : frm + 3]."""
    n = max(math.sqrt(sc[frm] ** 2 + sc[frm + 1] ** 2 + sc[frm + 2] ** 2), 1e-9)
    for i in range(3):
        sc[to + i] = sc[frm + i] / n


@njit(cache=True)
def _turn_from(sc: np.ndarray, unit: int, vec: int) -> float:
    """The angle between the unit vector sc[unit : unit + 3] and sc[vec : vec + 3], rad."""
    n = max(math.sqrt(sc[vec] ** 2 + sc[vec + 1] ** 2 + sc[vec + 2] ** 2), 1e-9)
    c = (sc[vec] * sc[unit] + sc[vec + 1] * sc[unit + 1] + sc[vec + 2] * sc[unit + 2]) / n
    return math.acos(max(min(c, 1.0), -1.0))


@njit(cache=True)
def _bias_var_along(cv: np.ndarray, e0: float, e1: float, e2: float) -> float:
    """eᵀ Cbb e: the variance of the bias block of ``cv`` along the unit vector e (body)."""
    e = (e0, e1, e2)
    v = 0.0
    for i in range(3):
        for j in range(3):
            v += e[i] * cv[3 + i, 3 + j] * e[j]
    return v


@njit(cache=True)
def _bias_floor_along(cv: np.ndarray, e0: float, e1: float, e2: float, var: float) -> None:
    """The bias block of ``cv`` with at least ``var`` along the unit vector e (body):
    cv + (var - eᵀ Cbb e) e eᵀ when that is positive, still a covariance."""
    e = (e0, e1, e2)
    add = var - _bias_var_along(cv, e0, e1, e2)
    if add > 0.0:
        for i in range(3):
            for j in range(3):
                cv[3 + i, 3 + j] += add * e[i] * e[j]


@njit(cache=True)
def _reset(sc: np.ndarray, q: np.ndarray, bias: np.ndarray, p: np.ndarray, pb: np.ndarray, keep_drift: bool) -> None:
    keep = keep_drift and sc[INITIALISED] > 0
    for i in range(len(sc)):
        if not _KEPT_MASK[i]:
            sc[i] = math.nan if _NONE_MASK[i] else 0.0  # as in a fresh block
    q[:] = 0.0
    q[0] = 1.0
    for cv in (p, pb):
        cv[:3, :] = 0.0
        cv[:, :3] = 0.0
    if keep:
        sc[KEEP_BIAS] = 1.0
    else:
        bias[:] = 0.0
        p[:, :] = 0.0
        pb[:, :] = 0.0


@njit(cache=True)
def _mag_delay(par: np.ndarray, sc: np.ndarray, y0: float, g: float, dt_mag: float, var_y: float) -> float:
    """The magnetometer's delay behind the gyro, s, learned from the heading innovations.

    A field sampled ``Δ`` late reads the heading ``ψ(t - Δ)``: its innovation ``y(0)``
    (uncompensated) is ``y(Δ) - Δ g`` with ``g = ∂y/∂Δ`` (the heading rate the rotation gives
    the field) and ``y(Δ)`` the noise and the field's own errors. Both high-passed over
    ``MAG_DELAY_HP_S`` (the field's slowly varying errors, which a steady one-way turn would
    otherwise mistake for delay, drop out), a weighted least-squares fit of ``y(0)`` on ``-g``
    with a Gaussian prior (``mag_delay_s`` ± ``mag_delay_sigma_s``) and a memory of
    ``MAG_DELAY_MEMORY_S``; each innovation weighs ``1 / var_y``, its variance from the sensor
    noise, the field's short-term error and the filter's own heading uncertainty, so the
    start (a heading still settling) teaches nothing. ``mag_delay_sigma_s`` 0: the delay stays
    ``mag_delay_s``."""
    if par[P_MAGDELAYSIG] <= 0.0:
        return sc[MAG_DELAY]
    if math.isnan(sc[MAG_HP_Y]):
        sc[MAG_HP_Y], sc[MAG_HP_G] = y0, g
        return sc[MAG_DELAY]
    a = min(dt_mag / MAG_DELAY_HP_S, 1.0)
    sc[MAG_HP_Y] += a * (y0 - sc[MAG_HP_Y])
    sc[MAG_HP_G] += a * (g - sc[MAG_HP_G])
    hy, hg = y0 - sc[MAG_HP_Y], g - sc[MAG_HP_G]
    keep = math.exp(-dt_mag / MAG_DELAY_MEMORY_S)
    sc[MAG_SGG] = keep * sc[MAG_SGG] + hg * hg / var_y
    sc[MAG_SGY] = keep * sc[MAG_SGY] + hg * hy / var_y
    prior = 1.0 / par[P_MAGDELAYSIG] ** 2
    est = (par[P_MAGDELAY] * prior - sc[MAG_SGY]) / (sc[MAG_SGG] + prior)
    sc[MAG_DELAY] = min(max(est, 0.0), MAG_DELAY_MAX_S)
    return sc[MAG_DELAY]


@njit(cache=True)
def _earth_field(par: np.ndarray, norm: float) -> bool:
    """Whether a field of this strength (µT) can be the Earth's (``SensorParams``)."""
    return par[P_EARTHMIN] <= norm <= par[P_EARTHMAX]


@njit(cache=True)
def _fault_wait(sc: np.ndarray, since: int, pend: int, beyond: bool, d: float, t: float, wait_s: float) -> bool:
    """A fault check's gate (``_level_check``, ``_heading_check``): whether a disagreement ``d``
    (rad) beyond it (``beyond``) has been so for ``wait_s`` on end, so that the check acts now.
    Meanwhile ``sc[pend]`` holds d², which the published covariance carries, and ``sc[since]``
    when it began; a sample within the gate clears both (``_fault_clear``)."""
    if not beyond:
        _fault_clear(sc, since, pend)
        return False
    if math.isnan(sc[since]):
        sc[since] = t
    if t - sc[since] < wait_s:
        sc[pend] = d * d
        return False
    _fault_clear(sc, since, pend)
    return True


@njit(cache=True)
def _fault_clear(sc: np.ndarray, since: int, pend: int) -> None:
    """A fault check's wait ends: no disagreement beyond its gate, nothing pending."""
    sc[since] = math.nan
    sc[pend] = 0.0


@njit(cache=True)
def _heading_afresh(sc: np.ndarray) -> None:
    """The heading check starts afresh: its wait ends and its low-pass forgets (the next
    undisturbed sample starts it), after a disturbed field, a first heading or its own act;
    so does the line fitted to the field's heading over a rest (``_rest_yaw``): a field that
    comes back from a disturbance need not come back to the same heading."""
    _fault_clear(sc, HEAD_SINCE, HEAD_PEND)
    sc[HEAD_C], sc[HEAD_S] = 0.0, 0.0
    sc[REST_YT0] = math.nan


@njit(cache=True)
def _reopen_bias(par: np.ndarray, p: np.ndarray, pb: np.ndarray) -> None:
    """After a fault check acted: the bias the filter learned while its attitude was wrong is
    as suspect (a glitch on a waving phone moved it by 0.26 / 0.57 °/s on two axes at a σ of
    0.05 / 0.15 °/s), so its variance reopens to the run-to-run repeatability at least, and
    rest or the field teach it again (P + a diagonal ≥ 0: still a covariance)."""
    v = par[P_BREPEAT] ** 2
    for cv in (p, pb):
        for i in range(3, 6):
            cv[i, i] = max(cv[i, i], v)


@njit(cache=True)
def _level_check(par: np.ndarray, sc: np.ndarray, q: np.ndarray, p: np.ndarray, pb: np.ndarray, acc_lp_n: np.ndarray, ln: float, t: float, cos_min: float) -> bool:
    """Whether the filter's vertical is what is wrong, in motion: the low-passed specific force
    (NED, ``acc_lp_n``, of magnitude ``ln``) as strong as gravity alone (within
    ``level_fault_norm``) but turned from the filter's vertical by more than
    ``level_fault_sigmas`` times the published tilt σ and by at least ``level_fault_min_rad``,
    for ``level_fault_s`` on end. A linear acceleration that tilts the specific force by d makes
    it stronger (g / cos d for a horizontal one: 10 % at 25°); a vertical the gyro carried wrong
    (a knock, a drop beyond its range, a rate glitch) leaves it as strong as gravity. Then the
    attitude is leveled to the specific force about a horizontal axis (the heading stays), with
    the tilt variance of one sample allowing 0.5 m/s² of motion, as at the start; returns
    whether it was."""
    # the cheap tests first (every sample in motion runs this): the strength, then the floor as
    # a cosine (``cos_min``, once per batch), the arc cosine and the σ gate only beyond it
    cos_d = -acc_lp_n[2] / ln if ln > 1e-3 else 1.0
    beyond = abs(ln - GRAVITY_M_S2) <= par[P_LFNORM] * GRAVITY_M_S2 and cos_d < cos_min
    d = 0.0
    if beyond:
        d = math.acos(max(-1.0, cos_d))
        beyond = d > par[P_LFSIG] * math.sqrt(max(max(pb[0, 0], pb[1, 1]), 0.0))
    if not _fault_wait(sc, LEVEL_SINCE, LEVEL_PEND, beyond, d, t, par[P_LFS]):
        return False
    # the correction δθ with C(exp(δθ)) v = e for v = acc_lp_n / ln and e = (0, 0, -1) (the
    # specific force of gravity alone, NED): axis v × e = (-v1, v0, 0) / sin d, angle d
    v0, v1 = acc_lp_n[0] / ln, acc_lp_n[1] / ln
    sd = math.sqrt(v0 * v0 + v1 * v1)
    k = d / sd if sd > 1e-12 else 0.0
    d0, d1 = -v1 * k, v0 * k
    _mul_exp(q, d0, d1, 0.0, True)
    _rotate_by(acc_lp_n, d0, d1, 0.0)
    var_tilt = _one_sample_tilt_var(par)
    for cv in (p, pb):
        for i in range(2):
            for j in range(cv.shape[1]):
                cv[i, j] = 0.0
                cv[j, i] = 0.0
            cv[i, i] = var_tilt
    _reopen_bias(par, p, pb)
    sc[LEVEL_FAULTS] += 1.0
    sc[LEVEL_JUMP] = d
    return True


@njit(cache=True)
def _heading_taken(par: np.ndarray, q: np.ndarray, p: np.ndarray, pb: np.ndarray, jump: float, mn: tuple[float, float, float] | np.ndarray, horiz: float, noise: float) -> None:
    """The heading taken from the field as it is (a first heading, or the heading check's act):
    ``q`` turned by ``jump`` (rad, the field's heading less the filter's) about the vertical;
    ``mn`` is the field in NED before the turn, ``horiz`` its horizontal strength (µT) and
    ``noise`` the variance of the heading's own noise (rad²).

    The heading is read through the filter's tilt: the innovation is ``H δx + v`` with
    ``H = (hx, hy, 1, 0, 0, 0)`` as in ``_mag`` (the field turned onto north, ``hx = -tan(dip)``,
    ``hy = 0``), so the yaw error afterwards is ``-(hx δθ_N + hy δθ_E) - v``: its variance and
    its covariances with the tilt and the bias follow from the tilt's, plus the field's slowly
    varying error and ``noise`` for ``v``. Through a 68° dip, 2.9° of tilt (one accelerometer
    sample that allows 0.5 m/s² of motion) is 7° of heading; with these covariances the
    accelerometer's next samples, as they level the tilt, correct that heading too. The turn
    moves the tilt's error with the estimate: the error's horizontal components, and their
    covariances, turn by ``jump`` as well."""
    _mul_exp(q, 0.0, 0.0, jump, True)
    cj, sj = math.cos(jump), math.sin(jump)
    hx = -mn[2] / horiz  # the field after the turn points north, (horiz, 0, mn[2]): -tan(dip)
    for cv, sys in ((p, par[P_MAGSYS]), (pb, par[P_BMAG])):
        for j in range(6):  # rows 0, 1 turned by jump (T P with T = R_z(jump) on the tilt)
            a0, a1 = cv[0, j], cv[1, j]
            cv[0, j], cv[1, j] = cj * a0 - sj * a1, sj * a0 + cj * a1
        for i in range(6):  # columns too (T P Tᵀ)
            a0, a1 = cv[i, 0], cv[i, 1]
            cv[i, 0], cv[i, 1] = cj * a0 - sj * a1, sj * a0 + cj * a1
        for j in range(6):
            if j != 2:
                cv[2, j] = -hx * cv[0, j]
                cv[j, 2] = cv[2, j]
        cv[2, 2] = hx * hx * cv[0, 0] + sys * sys + noise


@njit(cache=True)
def _heading_check(par: np.ndarray, sc: np.ndarray, q: np.ndarray, p: np.ndarray, pb: np.ndarray, t: float, y: float, mn: tuple[float, float, float], horiz: float, dt_mag: float) -> bool:
    """Whether the filter's heading is what is wrong: an undisturbed field (strength and dip
    as the reference's) whose heading disagrees with the filter's, low-passed over
    ``MAG_FAULT_LP_S``, by more than ``mag_fault_sigmas`` times what the published covariance and
    the field's own slowly varying error allow, and by at least ``mag_fault_min_rad``, for
    ``mag_fault_s`` on end. A heading the gyro carried wrong (a knock or a drop beyond the
    gyro's range, a rate glitch) is then taken from the field again (the low-passed heading,
    whose variance is the field's slowly varying error and the average's noise), instead of
    being followed at the field's τ while the published σ claims it is right; returns whether
    it was. While the gate is exceeded, ``HEAD_PEND`` holds the disagreement squared; within
    it, what the disagreement squared exceeds ``heading_excess_sigmas``² times that variance by
    (the published yaw variance carries it: a heading the filter holds wrong by less than the
    gate, a z bias a slow turn about the vertical taught at rest, is not published as right)."""
    a = min(dt_mag / MAG_FAULT_LP_S, 1.0)
    if sc[HEAD_C] == 0.0 and sc[HEAD_S] == 0.0:
        sc[HEAD_C], sc[HEAD_S] = math.cos(y), math.sin(y)
    else:
        sc[HEAD_C] += a * (math.cos(y) - sc[HEAD_C])
        sc[HEAD_S] += a * (math.sin(y) - sc[HEAD_S])
    jump = math.atan2(sc[HEAD_S], sc[HEAD_C])  # the low-passed disagreement, signed as y
    dis = abs(jump)
    hx, hy_ = _heading_h(mn, horiz)
    v = _hph(pb, hx, hy_) + par[P_BMAG] ** 2
    v = max(v, 0.0)
    beyond = dis > max(par[P_FAULTSIG] * math.sqrt(v), par[P_FAULTMIN])
    acted = _fault_wait(sc, HEAD_SINCE, HEAD_PEND, beyond, dis, t, par[P_FAULTS])
    if not beyond and par[P_HEADEXCESS] > 0.0:
        # within the gate: what the covariance does not explain at ``heading_excess_sigmas`` σ
        sc[HEAD_PEND] = max(dis * dis - par[P_HEADEXCESS] ** 2 * v, 0.0)
    if not acted:
        return False
    # the heading taken from the field again: the low-passed disagreement, its noise averaged
    # over ``MAG_FAULT_LP_S`` (where one sample's would be the first heading's); its variance
    # through the tilt's as for a first heading (``_heading_taken``: after a leveling, 2.9° of
    # tilt is 7° of heading through a 68° dip)
    _heading_taken(par, q, p, pb, jump, mn, horiz, (par[P_MAG] / horiz) ** 2 * min(dt_mag / (2.0 * MAG_FAULT_LP_S), 1.0))
    _reopen_bias(par, p, pb)
    _heading_afresh(sc)
    sc[HEAD_FAULTS] += 1.0
    sc[HEAD_JUMP] = dis
    return True


@njit(cache=True)
def _wrap(a: float) -> float:
    """An angle in [-π, π), rad."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _yaw_fit_start(sc: np.ndarray, q: np.ndarray, t: float) -> None:
    """The line fitted to the field's heading starts afresh at ``t``, against the attitude now
    (``REST_YT0`` NaN: at the next undisturbed field sample)."""
    for i in range(4):
        sc[REST_Q0 + i] = q[i]
    for i in (REST_YN, REST_YT, REST_YTT, REST_YP, REST_YTP, REST_YPP, REST_Y0, REST_YR):
        sc[i] = 0.0
    for i in range(6):
        sc[REST_YE + i] = 0.0
    sc[REST_YT0] = t
    sc[REST_YSPLIT] = YAW_FIT_MIN_S / 2.0
    sc[REST_YVR] = math.inf


@njit(cache=True)
def _line(n: float, st: float, stt: float, sp: float, stp: float, spp: float) -> tuple[float, float, float]:
    """A line ψ = a + r t fitted to n samples from their sums (Σt, Σt², Σψ, Σtψ, Σψ²): the rate r,
    Σ(t - t̄)² and the residual variance (0, 0, 0 when the samples do not fix a line)."""
    if n < 3.0:
        return 0.0, 0.0, 0.0
    s_tt = stt - st * st / n
    if s_tt <= 0.0:
        return 0.0, 0.0, 0.0
    s_tp = stp - st * sp / n
    r = s_tp / s_tt
    return r, s_tt, max(spp - sp * sp / n - r * s_tp, 0.0) / (n - 2.0)


@njit(cache=True)
def _rest_yaw(
    par: np.ndarray,
    sc: np.ndarray,
    q: np.ndarray,
    bias: np.ndarray,
    p: np.ndarray,
    pb: np.ndarray,
    t: float,
    y: float,
    mn: tuple[float, float, float],
    horiz: float,
    w_raw: np.ndarray,
    c: np.ndarray,
    hm: np.ndarray,
    wk: np.ndarray,
    dth: np.ndarray,
) -> bool:
    """At rest, whether the field shows the device turning about the vertical all the same (it
    then corrects the bias and the heading and returns True); while so, what the field says of
    the bias about the vertical.

    The specific force does not see a turn about the vertical, and from a cold start the
    bias's 3σ (15 °/s) explains any slow one: the at-rest updates take its rate for the bias
    and hold the heading still while the field turns (a turntable, a slow vehicle, a phone
    turned slowly on a table). The field's heading, ``y`` (the filter's heading error, rad)
    plus how far the filter itself has turned about the vertical since the fit began (the
    twist of q ⊗ q0* about down), is the true heading up to noise. A line fitted to it against
    time gives the true rate r about the vertical; its noise, from the field's own (or the
    fit's residual, if larger), gives σ_r = σ_ψ / √Σ(t - t̄)². The field's slowly varying error
    (calibration residue, local fields) is a function of the attitude and the place, both fixed
    at rest, so only its white noise enters σ_r. Against r: the filter's own mean rate about the
    body's vertical u over the same samples, ω̄_u; e = r - ω̄_u is what the bias along u has
    wrong (b_u less e would make the filter turn as the field does).
    - At rest, |r| beyond ``rest_yaw_sigmas`` σ_r and ``rest_yaw_rate_rad_s`` refutes the rest
      about the vertical: what the rest taught the bias along u is void, so the bias takes e
      out along u (b ← b - e u) with variance σ_r² along u at least, the heading is taken from
      the line at t (through the tilt as in ``_heading_taken``), and the device is not at rest
      (``YAW_TURNING``) until the filter's rate about u is within 3σ of none.
    - While turning, each fit as long as the last one and more (doubling) is a measurement of
      the bias along u, b_u - e with variance σ_r², a Kalman update (the tilt frozen)."""
    # the field's heading is read through the filter's tilt (``_mag``): while the tilt is still
    # settling (a rest's first samples from a cold start) its change would read as a turn, so
    # the fit begins once what the tilt's error makes of the heading is below one sample's noise
    hx, hy = _heading_h(mn, horiz)
    if math.isnan(sc[REST_YT0]) or hx * hx * p[0, 0] + 2.0 * hx * hy * p[0, 1] + hy * hy * p[1, 1] > (par[P_MAG] / horiz) ** 2:
        _yaw_fit_start(sc, q, t)
        return False
    q0w, q0x, q0y, q0z = sc[REST_Q0], -sc[REST_Q0 + 1], -sc[REST_Q0 + 2], -sc[REST_Q0 + 3]
    # q ⊗ q0*: the filter's turn since the fit began (NED); its twist about down
    rw = q[0] * q0w - q[1] * q0x - q[2] * q0y - q[3] * q0z
    rz = q[0] * q0z + q[1] * q0y - q[2] * q0x + q[3] * q0w
    turned = 2.0 * math.atan2(rz, rw)
    if sc[REST_YN] == 0.0:
        sc[REST_Y0] = y + turned
    psi = _wrap(y + turned - sc[REST_Y0])
    # the body's vertical, u = Cᵀ e_down (``c`` = C(q), ``_mag``'s), and the filter's rate about it
    u0, u1, u2 = c[2, 0], c[2, 1], c[2, 2]
    tt = t - sc[REST_YT0]
    sc[REST_YN] += 1.0
    sc[REST_YT] += tt
    sc[REST_YTT] += tt * tt
    sc[REST_YP] += psi
    sc[REST_YTP] += tt * psi
    sc[REST_YPP] += psi * psi
    sc[REST_YR] += u0 * (w_raw[0] - bias[0]) + u1 * (w_raw[1] - bias[1]) + u2 * (w_raw[2] - bias[2])
    n = sc[REST_YN]
    if tt >= sc[REST_YSPLIT]:
        # the fit so far becomes its early part; the next split when it is twice as long
        for i in range(6):
            sc[REST_YE + i] = sc[REST_YN + i]
        sc[REST_YSPLIT] = 2.0 * tt
    turning = sc[YAW_TURNING] > 0
    rate, stt, resid = _line(n, sc[REST_YT], sc[REST_YTT], sc[REST_YP], sc[REST_YTP], sc[REST_YPP])
    if stt <= 0.0:
        return False
    var_psi = max((par[P_MAG] / horiz) ** 2, resid)
    # a magnetometer's noise is not white at its own rate (its low-pass; a sample held and
    # repeated): no more than MAG_WHITE_HZ independent samples a second
    white = max(n / (MAG_WHITE_HZ * max(tt, 1e-3)), 1.0)
    var_rate = var_psi / stt * white
    sc[REST_YVR] = var_rate  # what the fit so far bounds a turn to (judged or not)
    if sc[AT_REST] > 0 and t < sc[YAW_DOUBT]:
        # a device the field showed turning about the vertical through a rest not long ago:
        # what this rest teaches the bias along the vertical is published no better than the
        # field bounds it so far, up to that turn's rate (the estimate's own variance unchanged)
        _bias_floor_along(pb, u0, u1, u2, min(var_rate, sc[YAW_DOUBT_VAR]))
    if n < 10.0 or tt < YAW_FIT_MIN_S or (turning and tt < sc[REST_YW]):
        return False
    e = rate - sc[REST_YR] / n
    if not turning and abs(rate) <= max(par[P_RESTYAWSIG] * math.sqrt(var_rate), par[P_RESTYAWRATE]):
        return False
    # a turn at a steady rate turns the field's heading along one line through the fit; a field
    # that steps (a magnet, a current switched on near the device) or wanders does not: the
    # early part (to the last split) and the late part fitted apart must not explain it better
    # than the one line does by more than noise would (a Chow test: the residual sum saved by
    # two lines, in units of the noise, is χ² with 2 degrees of freedom for a steady turn)
    ne = sc[REST_YE]
    _, stt_e, res_e = _line(ne, sc[REST_YE + 1], sc[REST_YE + 2], sc[REST_YE + 3], sc[REST_YE + 4], sc[REST_YE + 5])
    _, stt_l, res_l = _line(n - ne, sc[REST_YT] - sc[REST_YE + 1], sc[REST_YTT] - sc[REST_YE + 2], sc[REST_YP] - sc[REST_YE + 3], sc[REST_YTP] - sc[REST_YE + 4], sc[REST_YPP] - sc[REST_YE + 5])
    if stt_e <= 0.0 or stt_l <= 0.0 or tt - 0.5 * sc[REST_YSPLIT] < tt / 3.0:
        return False  # judged once the late part spans a third of the fit at least
    saved = resid * (n - 2.0) - res_e * (ne - 2.0) - res_l * (n - ne - 2.0)
    if saved > YAW_FIT_CHI2 * var_psi * white:
        _yaw_fit_start(sc, q, t)  # not a steady turn: fitted afresh from here
        return False
    if turning:
        # the fit as a measurement of the bias along u: z = b_u - e, H = (0, uᵀ), R = σ_r²
        h = hm[0:1, :]
        h[0, 0], h[0, 1], h[0, 2], h[0, 3], h[0, 4], h[0, 5] = 0.0, 0.0, 0.0, u0, u1, u2
        yy = hm[1, 0:1]
        yy[0] = -e
        rr = hm[2, 0:1]
        rr[0] = var_rate
        _update(q, bias, p, h, yy, rr, True, wk, dth, pb, rr)
        sc[YAW_TURN_RATE] = rate
        sc[REST_YW] *= 2.0
        _yaw_fit_start(sc, q, t)
        return False
    bias[0] -= e * u0
    bias[1] -= e * u1
    bias[2] -= e * u2
    for cv in (p, pb):
        _bias_floor_along(cv, u0, u1, u2, var_rate)
    # the heading on the line, now: its variance var_psi (1/n + (t - t̄)²/Σ(t - t̄)²)
    t_mean = sc[REST_YT] / n
    line = sc[REST_YP] / n + rate * (tt - t_mean)
    jump = _wrap(line - (psi - y))
    _heading_taken(par, q, p, pb, jump, mn, horiz, var_psi * (1.0 / n + (tt - t_mean) ** 2 / stt))
    # later rests are doubtful for a while: a device that turned through one may through the next
    sc[YAW_DOUBT_VAR] = max(e * e, sc[YAW_DOUBT_VAR]) if t < sc[YAW_DOUBT] else e * e
    sc[YAW_DOUBT] = t + YAW_DOUBT_S
    sc[YAW_TURNING] = 1.0
    sc[YAW_TURNS] += 1.0
    sc[YAW_TURN_RATE] = rate
    sc[REST_YW] = max(tt, YAW_FIT_MIN_S)
    return True  # and the fit starts afresh (``_heading_afresh``)


@njit(cache=True)
def _mag(
    par: np.ndarray,
    sc: np.ndarray,
    q: np.ndarray,
    bias: np.ndarray,
    p: np.ndarray,
    t: float,
    m_raw: np.ndarray,
    w_raw: np.ndarray,
    c: np.ndarray,
    hm: np.ndarray,
    wk: np.ndarray,
    dth: np.ndarray,
    pb: np.ndarray,
    walking: bool,
) -> bool:
    """Heading from the field, yaw only; returns whether the field was used. ``m_raw`` is the
    field as sampled, ``w_raw`` the gyro at the same time stamp, ``walking`` what the gait
    (``_gait``) read at this sample. ``c`` (3×3), ``hm`` (3×6) and ``wk``, ``dth`` (as
    ``_update``) are scratch space.

    A magnetometer reads the field late behind the gyro (its own low-pass and read-out): by
    ``Δ`` a body turning at ``ω`` saw it rotated by ``ωΔ``, so the field at the time stamp is
    ``exp(-[ω]× Δ) m ≈ m - Δ ω × m``. With ``Δ`` learned (``_mag_delay``); on the BROAD
    recordings the field matches the motion-capture attitude best 10-15 ms earlier than its
    stamp, while the accelerometer matches it at its stamp."""
    _dcm_into(q, c)
    w0, w1, w2 = w_raw[0] - bias[0], w_raw[1] - bias[1], w_raw[2] - bias[2]
    # the field as sampled in NED (n) and what Δ changes of it per second (dn = -C (ω × m))
    wm0, wm1, wm2 = w1 * m_raw[2] - w2 * m_raw[1], w2 * m_raw[0] - w0 * m_raw[2], w0 * m_raw[1] - w1 * m_raw[0]
    n0 = c[0, 0] * m_raw[0] + c[0, 1] * m_raw[1] + c[0, 2] * m_raw[2]
    n1 = c[1, 0] * m_raw[0] + c[1, 1] * m_raw[1] + c[1, 2] * m_raw[2]
    n2 = c[2, 0] * m_raw[0] + c[2, 1] * m_raw[1] + c[2, 2] * m_raw[2]
    dn0 = -(c[0, 0] * wm0 + c[0, 1] * wm1 + c[0, 2] * wm2)
    dn1 = -(c[1, 0] * wm0 + c[1, 1] * wm1 + c[1, 2] * wm2)
    dn2 = -(c[2, 0] * wm0 + c[2, 1] * wm1 + c[2, 2] * wm2)
    h2_0 = n0 * n0 + n1 * n1
    dt_mag = 0.02 if math.isnan(sc[MAG_LAST_T]) else t - sc[MAG_LAST_T]
    if math.isnan(sc[MAG_DELAY]):
        sc[MAG_DELAY] = par[P_MAGDELAY]
    delay = sc[MAG_DELAY]
    if sc[YAW_KNOWN] > 0 and h2_0 > 1e-12 and sc[MAG_DISTURBED] == 0:
        # y(0) = -atan2(n1, n0) and g = ∂y/∂Δ = (n1 dn0 - n0 dn1) / h²; the variance of y(0):
        # the sensor noise, the field's short-term heading error and H P Hᵀ (H as below)
        hph = _hph(p, -n0 * n2 / h2_0, -n1 * n2 / h2_0)
        var_y = par[P_MAG] ** 2 / h2_0 + par[P_MAGSYS] ** 2 + max(hph, 0.0)
        delay = _mag_delay(par, sc, -math.atan2(n1, n0), (n1 * dn0 - n0 * dn1) / h2_0, max(dt_mag, 1e-3), var_y)
    mn = (n0 + delay * dn0, n1 + delay * dn1, n2 + delay * dn2)  # C (m - Δ ω × m): the field at the stamp
    norm = math.sqrt(mn[0] * mn[0] + mn[1] * mn[1] + mn[2] * mn[2])
    horiz = math.hypot(mn[0], mn[1])
    dip = math.atan2(mn[2], horiz)
    sc[MAG_LAST_T] = t
    if not _earth_field(par, norm):
        # not the Earth's field (an uncalibrated offset, a magnet): neither used nor learned as
        # the reference; its false heading would also teach the gyro bias, and tilt through it
        sc[MAG_DISTURBED] = 1.0
        _heading_afresh(sc)  # it says nothing of the heading
        return False
    if sc[MAG_REF_N] == 0 and sc[FIXED_REF] > 0:
        sc[MAG_REF_NORM], sc[MAG_REF_DIP], sc[MAG_REF_N] = sc[FIXED_REF], dip, 1.0
    if sc[MAG_REF_N] < 50:
        # learn the reference from the first samples (the dip needs the tilt, which we have)
        sc[MAG_REF_N] += 1.0
        if sc[FIXED_REF] <= 0:
            sc[MAG_REF_NORM] += (norm - sc[MAG_REF_NORM]) / sc[MAG_REF_N]
        sc[MAG_REF_DIP] += (dip - sc[MAG_REF_DIP]) / sc[MAG_REF_N]
    # the dip is read through the filter's tilt, so its gate widens by what the tilt's error
    # (about the horizontal axis across the field, u) can make of it
    u0, u1 = (-mn[1] / horiz, mn[0] / horiz) if horiz > 1e-9 else (0.0, 0.0)
    var_dip = u0 * u0 * pb[0, 0] + 2.0 * u0 * u1 * pb[0, 1] + u1 * u1 * pb[1, 1]
    dip_gate = par[P_MAGDIP] + par[P_MAGDIPSIG] * math.sqrt(max(var_dip, 0.0))
    disturbed = abs(norm - sc[MAG_REF_NORM]) > par[P_MAGNORM] * sc[MAG_REF_NORM] or abs(dip - sc[MAG_REF_DIP]) > dip_gate
    if disturbed:
        # a new field that stays steady long enough becomes the reference
        steady = not math.isnan(sc[MAG_CAND_SINCE]) and abs(norm - sc[MAG_CAND_NORM]) < 0.5 * par[P_MAGNORM] * sc[MAG_CAND_NORM] and abs(dip - sc[MAG_CAND_DIP]) < 0.5 * par[P_MAGDIP]
        if not steady:
            sc[MAG_CAND_NORM], sc[MAG_CAND_DIP], sc[MAG_CAND_SINCE] = norm, dip, t
        elif t - sc[MAG_CAND_SINCE] > par[P_MAGNEW]:
            sc[MAG_REF_NORM], sc[MAG_REF_DIP] = sc[MAG_CAND_NORM], sc[MAG_CAND_DIP]
            sc[MAG_CAND_SINCE] = math.nan
            disturbed = False
    else:
        sc[MAG_CAND_SINCE] = math.nan
    sc[MAG_DISTURBED] = 1.0 if disturbed else 0.0
    if disturbed or horiz < 1e-6:
        _heading_afresh(sc)
        return False
    y = hm[1, 0:1]
    y[0] = -math.atan2(mn[1], mn[0])  # heading of the field in NED is -δθ_z
    tau = par[P_MAGTAU]
    if walking and par[P_WALKSPEED] > 0.0:
        # carried through a building, the field's error changes with where the device is, over
        # ``walk_field_m`` at the walker's speed (``service.core.mekf``, "A walker's field")
        tau = min(tau, par[P_WALKFIELD] / par[P_WALKSPEED])
    white = 2.0 * tau / max(dt_mag, 1e-3)  # the slowly varying heading error as white noise per sample
    r = (par[P_MAG] / horiz) ** 2 + par[P_MAGSYS] ** 2 * white
    rb = (par[P_MAG] / horiz) ** 2 + par[P_BMAG] ** 2 * white
    if sc[YAW_KNOWN] > 0 and par[P_FAULTS] > 0.0 and _heading_check(par, sc, q, p, pb, t, y[0], mn, horiz, dt_mag):
        return True  # this sample's innovation was against the heading before
    if sc[YAW_KNOWN] == 0:
        # first heading: take it as it is, with the variance of one measurement through the tilt's
        _heading_taken(par, q, p, pb, y[0], mn, horiz, (par[P_MAG] / horiz) ** 2)
        sc[YAW_KNOWN] = 1.0
        _heading_afresh(sc)
        return True
    if (sc[AT_REST] > 0 or sc[YAW_TURNING] > 0) and par[P_RESTYAWSIG] > 0.0 and _rest_yaw(par, sc, q, bias, p, pb, t, y[0], mn, horiz, w_raw, c, hm, wk, dth):
        _heading_afresh(sc)
        return True
    # dψ = δθ_z - (m_N δθ_x + m_E δθ_y) m_D / h²: the tilt uncertainty enters S, but the gain
    # on tilt is frozen: a field never tilts roll and pitch
    hx, hy = _heading_h(mn, horiz)
    h = hm[0:1, :]
    h[0, 0], h[0, 1], h[0, 2], h[0, 3], h[0, 4], h[0, 5] = hx, hy, 1.0, 0.0, 0.0, 0.0
    rr = hm[2, 0:1]
    rr[0] = r
    rrb = hm[2, 1:2]
    rrb[0] = rb
    _update(q, bias, p, h, y, rr, True, wk, dth, pb, rrb)
    return True


@njit(cache=True)
def _acc_bias_floor(par: np.ndarray, sc: np.ndarray, fl: np.ndarray) -> None:
    """The attitude error (NED, rad²) an accelerometer bias of 1-σ ``acc_bias_m_s2`` per axis
    leaves, into ``fl`` (3×3); the filter does not estimate the bias (``SensorParams``).

    A bias b (body) turns the measured vertical by δθ = ĝ × C b / g, whose covariance for
    b ~ N(0, σ² I) is (σ/g)² (I - ĝĝᵀ) whatever the attitude C: σ/g about North and about
    East. A heading taken from the field through that tilt is off too: the field m = (m_N, 0,
    m_D) seen through δθ reads east by -δθ_N m_D, and the yaw update turns it back, δθ_D =
    tan(dip) δθ_N (the field's H in ``_mag``). So the tilt about North and the yaw share one
    error once the heading is the field's. Exact at rest, where this is all the accelerometer
    cannot tell; an upper bound in motion, where the filter's tilt follows a bias that turns
    with the body and so averages part of it away."""
    f2 = (par[P_ACCBIAS] / GRAVITY_M_S2) ** 2
    k = math.tan(sc[MAG_REF_DIP]) if sc[YAW_KNOWN] > 0 and sc[MAG_REF_N] > 0 and abs(sc[MAG_REF_DIP]) < 1.5 else 0.0
    fl[0, 0], fl[0, 1], fl[0, 2] = f2, 0.0, k * f2
    fl[1, 0], fl[1, 1], fl[1, 2] = 0.0, f2, 0.0
    fl[2, 0], fl[2, 1], fl[2, 2] = k * f2, 0.0, k * k * f2


@njit(cache=True)
def _gait(sc: np.ndarray, t: float, fn: float, h2: float, dt: float, lin: np.ndarray) -> bool:
    """Is the device carried by a walker? ``fn`` the specific force's strength (m/s²), ``h2``
    the squared rate about the horizontal axes (rad²/s², bias removed), at ``t``; ``dt`` the
    step. A walk loads the device once a step: the strength, read at 50 Hz, is periodic at a
    step's (or a stride's) lag over 2.5 s (autocorrelation beyond GAIT_AC_MIN at 0.3-0.8 s),
    by more than GAIT_SD_MIN, while the device turns about the horizontal by less than
    GAIT_SWAY_MAX RMS (a hand that waves or shakes a device periodically turns it fast), in
    GAIT_RUN_MIN windows in a row. The answer holds for GAIT_HOLD_S after the last window that
    read so. ``lin`` (GAIT_BINS): scratch for the window, oldest bin first."""
    a = min(dt / (0.5 * GAIT_BINS * GAIT_BIN_S), 1.0)
    sc[GAIT_H2] += a * (h2 - sc[GAIT_H2])
    if math.isnan(sc[GAIT_BIN_T]):
        sc[GAIT_BIN_T] = t
    elif t - sc[GAIT_BIN_T] >= GAIT_BIN_S and sc[GAIT_BIN_N] > 0:
        m = int((t - sc[GAIT_BIN_T]) / GAIT_BIN_S)  # bins ended: a slower device fills several
        if m > GAIT_HOP:
            sc[GAIT_FILL] = sc[GAIT_RUN] = 0.0  # a gap: the window starts again
            m = 1
        v = sc[GAIT_BIN_SUM] / sc[GAIT_BIN_N]
        for _ in range(m):
            sc[GAIT_RING + int(sc[GAIT_FILL]) % GAIT_BINS] = v
            sc[GAIT_FILL] += 1.0
            fill = int(sc[GAIT_FILL])
            if fill >= GAIT_BINS and fill % GAIT_HOP == 0:
                start = fill % GAIT_BINS  # the oldest bin
                mean = 0.0
                for i in range(GAIT_BINS):
                    lin[i] = sc[GAIT_RING + (start + i) % GAIT_BINS]
                    mean += lin[i]
                mean /= GAIT_BINS
                s0 = 0.0
                for i in range(GAIT_BINS):
                    lin[i] -= mean
                    s0 += lin[i] * lin[i]
                periodic = False
                if s0 / GAIT_BINS > GAIT_SD_MIN**2 and sc[GAIT_H2] < GAIT_SWAY_MAX**2:
                    for lag in range(GAIT_LAG_MIN, GAIT_LAG_MAX + 1):
                        s1 = 0.0
                        for i in range(GAIT_BINS - lag):
                            s1 += lin[i] * lin[i + lag]
                        if s1 / s0 * GAIT_BINS / (GAIT_BINS - lag) > GAIT_AC_MIN:  # one lag is enough
                            periodic = True
                            break
                sc[GAIT_RUN] = sc[GAIT_RUN] + 1.0 if periodic else 0.0
                if sc[GAIT_RUN] >= GAIT_RUN_MIN:
                    sc[GAIT_LAST] = t
        sc[GAIT_BIN_T] += m * GAIT_BIN_S
        sc[GAIT_BIN_SUM] = 0.0
        sc[GAIT_BIN_N] = 0.0
    sc[GAIT_BIN_SUM] += fn
    sc[GAIT_BIN_N] += 1.0
    return is_walking(sc, t)


@njit(cache=True)
def is_walking(sc: np.ndarray, t: float) -> bool:
    """Does the device read as carried by a walker at ``t`` (``_gait``)?"""
    return not math.isnan(sc[GAIT_LAST]) and t - sc[GAIT_LAST] <= GAIT_HOLD_S


@njit(cache=True)
def run_batch(
    par: np.ndarray,
    sc: np.ndarray,
    q: np.ndarray,
    bias: np.ndarray,
    p: np.ndarray,
    pb: np.ndarray,
    acc_lp_n: np.ndarray,
    gyr_lp: np.ndarray,
    acc_lp: np.ndarray,
    t_s: np.ndarray,
    acc: np.ndarray,
    gyr: np.ndarray,
    mag: np.ndarray,
    has_mag: np.ndarray,
    out_q: np.ndarray,
    out_rpy: np.ndarray,
    out_cov: np.ndarray,
    out_bias: np.ndarray,
    out_bsig: np.ndarray,
    flags: np.ndarray,
) -> None:
    """One batch. ``flags`` (N, 4) bool: initializing, restarted, accel_disturbed, mag_used."""
    n = t_s.shape[0]
    # scratch space for the whole batch: the per-sample path allocates nothing
    h_acc = np.zeros((3, 6))  # H = [[e]×, 0] for e = (0, 0, -1): the unit specific force at rest, NED
    h_acc[0, 1], h_acc[1, 0] = 1.0, -1.0
    h_rest = np.zeros((3, 6))
    for i in range(3):
        h_rest[i, 3 + i] = 1.0
    h_body = np.zeros((3, 6))
    wk = np.zeros((6, 32))
    hm = np.zeros((3, 6))
    c = np.empty((3, 3))
    jm = np.empty((3, 3))
    fl = np.zeros((3, 3))  # stays 0 unless the device declares an accelerometer bias
    bias_floor = par[P_ACCBIAS] > 0.0
    fl_dirty = False  # ``fl`` holds a pending fault's variance of the last sample
    cos_level_min = math.cos(par[P_LFMIN])
    gdd = np.empty((3, 3))
    ptb = np.empty((3, 3))
    vec = np.empty(3)
    r3 = np.empty(3)
    rb3 = np.empty(3)
    gait_lin = np.empty(GAIT_BINS)
    dth = np.zeros(3)
    f_mid = np.empty(3)
    g2 = GRAVITY_M_S2**2
    for k in range(n):
        tk = t_s[k]
        f = acc[k]
        w_raw = gyr[k]
        if sc[INITIALISED] > 0 and not math.isnan(sc[LAST_T]) and tk - sc[LAST_T] > par[P_MAXGAP]:
            _reset(sc, q, bias, p, pb, True)  # the gyro cannot bridge a gap: keep only the bias
            flags[k, 1] = True
        if sc[INITIALISED] == 0:
            _initialise(par, sc, q, p, pb, acc_lp_n, gyr_lp, acc_lp, tk, f, mag[k], has_mag[k])
            flags[k, 0] = True
        else:
            dt = tk - sc[LAST_T]
            sc[LAST_T] = tk
            # ---- prediction: q ← q ⊗ exp((ω - b) dt), exact for any angle
            w0, w1, w2 = w_raw[0] - bias[0], w_raw[1] - bias[1], w_raw[2] - bias[2]
            _dcm_into(q, c)
            # a step that spans dropped rows: this row's rate covers its own sample period; over
            # the rows missing before it the rate is taken halfway between the last row's and
            # this one's (a straight line between the two: what it did besides is second order,
            # and a noise of the rate's change times the missing time, (|Δω| t_m)² / 12, tried,
            # costs more heading accuracy than it buys consistency)
            if math.isnan(sc[DT_NOM]):
                sc[DT_NOM] = dt
            else:
                sc[DT_NOM] *= (1.0 + DT_NOM_STEP) if dt > sc[DT_NOM] else (1.0 - DT_NOM_STEP)
            t_m = dt - sc[DT_NOM]
            own = dt  # the period this row's samples average over
            if t_m > (DROPPED_STEP - 1.0) * sc[DT_NOM] and not math.isnan(sc[W_PREV]):
                own = sc[DT_NOM]
                d0, d1, d2 = w_raw[0] - sc[W_PREV], w_raw[1] - sc[W_PREV + 1], w_raw[2] - sc[W_PREV + 2]
                _mul_exp(q, (w0 - 0.5 * d0) * t_m, (w1 - 0.5 * d1) * t_m, (w2 - 0.5 * d2) * t_m, False)
                _mul_exp(q, w0 * sc[DT_NOM], w1 * sc[DT_NOM], w2 * sc[DT_NOM], False)
            else:
                _mul_exp(q, w0 * dt, w1 * dt, w2 * dt, False)
            for i in range(3):
                sc[W_PREV + i] = w_raw[i]
            wn = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            # the scale error as a white rate noise of correlation time ``gyr_scale_white_s``: its
            # variance per step, (k|ω|)² dt T, adds up to the same over a second at any sample rate
            # (a per-sample (k|ω| dt)² would trust the gyro less the slower the device samples)
            q_th = par[P_GYR] ** 2 * dt * dt + (par[P_KSF] * wn) ** 2 * dt * par[P_KSFWHITE]
            _propagate(p, c, dt, q_th, par[P_BRW] ** 2 * dt, gdd, ptb)
            # the error budget: the same dynamics with the gyro's scale error as it really acts,
            # coherently over ``budget_scale_horizon_s`` rather than as white noise per sample
            q_th_b = par[P_GYR] ** 2 * dt * dt + (par[P_BKSF] * wn) ** 2 * dt * max(par[P_BHOR], dt) + par[P_BWALK] ** 2 * wn * dt
            _propagate(pb, c, dt, q_th_b, par[P_BRW] ** 2 * dt, gdd, ptb)
            # ---- rest: the gyro steady *and* its mean explained by the bias
            alpha = min(dt / par[P_RESTTAU], 1.0)
            steady = True
            bias_sigma = math.sqrt(max(max(p[3, 3], p[4, 4]), p[5, 5]))
            for i in range(3):
                gyr_lp[i] += alpha * (w_raw[i] - gyr_lp[i])
                acc_lp[i] += alpha * (f[i] - acc_lp[i])
            still = True  # gyro and accelerometer steady, whatever the bias
            for i in range(3):
                if abs(w_raw[i] - gyr_lp[i]) >= par[P_RESTGYR] or abs(f[i] - acc_lp[i]) >= par[P_RESTACC]:
                    still = False
                    steady = False
                if abs(gyr_lp[i] - bias[i]) >= par[P_RESTRATE] + 3.0 * bias_sigma:
                    steady = False
            if sc[WARM] > 0:
                # a start from a remembered bias is checked the first time the device holds still:
                # a steady gyro whose mean the bias does not explain (the gyro changed more than
                # its repeatability, or it is another gyro under the same name) reopens the bias
                # variance to the cold prior, so rest and the field teach it afresh
                if not still:
                    sc[STILL_SINCE] = math.nan
                elif math.isnan(sc[STILL_SINCE]):
                    sc[STILL_SINCE] = tk
                elif tk - sc[STILL_SINCE] >= par[P_RESTMIN]:
                    if not steady:
                        v = par[P_BPRIOR] ** 2
                        for i in range(3):
                            p[3 + i, 3 + i] = max(p[3 + i, 3 + i], v)  # P + a diagonal ≥ 0: still a covariance
                            pb[3 + i, 3 + i] = max(pb[3 + i, 3 + i], v)
                    sc[WARM] = 0.0
            a_dir = min(dt / REST_DIR_TAU_S, 1.0)
            for i in range(3):
                sc[REST_FLP + i] += a_dir * (f[i] - sc[REST_FLP + i])
            turn = 0.0  # how far the specific force has turned since the device began to read steady, rad
            # 2σ of that turn's noise (two samples of the 0.05 s low-pass, each σ_acc/g √(dt/τ))
            turn_noise = 2.0 * par[P_ACC] / GRAVITY_M_S2 * math.sqrt(max(dt, 1e-4) / REST_DIR_TAU_S)
            if not math.isnan(sc[REST_SINCE]):
                # the gravity the body sees holds its direction at rest: a slow turn that the
                # gyro's own steadiness and a still unknown bias cannot tell from rest (a cold
                # start, |ω| within 3σ of a 5 °/s prior) turns it
                turn = _turn_from(sc, REST_F, REST_FLP)
                if turn > par[P_RESTTURN]:
                    steady = False
            if not steady:
                sc[REST_SINCE] = math.nan
            elif math.isnan(sc[REST_SINCE]):
                sc[REST_SINCE] = tk
                _unit_into(sc, REST_F, REST_FLP)
            if sc[YAW_TURNING] > 0:
                # the field showed this rest turning about the vertical (``_rest_yaw``): that
                # ends when the device moves otherwise, or once the filter's rate about the
                # body's vertical, with the bias the field corrected, is within 3σ of none
                u0, u1, u2 = c[2, 0], c[2, 1], c[2, 2]
                var_u = _bias_var_along(p, u0, u1, u2)
                rate_u = u0 * (gyr_lp[0] - bias[0]) + u1 * (gyr_lp[1] - bias[1]) + u2 * (gyr_lp[2] - bias[2])
                if not still or abs(rate_u) < 3.0 * math.sqrt(max(var_u, 0.0)):
                    sc[YAW_TURNING] = 0.0
            at_rest = not math.isnan(sc[REST_SINCE]) and tk - sc[REST_SINCE] >= par[P_RESTMIN] and sc[YAW_TURNING] == 0
            if at_rest and math.isnan(sc[REST_AT_SINCE]):
                sc[REST_AT_SINCE] = tk
                sc[REST_P0] = p[3, 3] + p[4, 4] + p[5, 5]
                _unit_into(sc, REST_F_AT, REST_FLP)
                sc[REST_YT0] = math.nan  # the field's heading is fitted from its next sample
                sc[REST_YVR] = math.inf  # and bounds no turn until it has
            if at_rest:
                for i in range(3):
                    sc[REST_F_LAST + i] = sc[REST_FLP + i]
            elif not math.isnan(sc[REST_AT_SINCE]):
                # the rest is over. Its at-rest updates took the gyro's mean over it for the bias;
                # a turn the specific force showed over it, beyond its noise, is a mean rate of
                # turn / T in that mean, common to every sample: white noise is averaged down,
                # this is not (the pause at the end of a slow turn back and forth, whose specific
                # force turns away from where it was when the device began to read steady and
                # back through it: the turn test above sees little of it). The bias is (1 - w)
                # what it was and w the rest's mean, w the share of its information the rest gave
                # (a bias already known from a long rest before takes little of this one's error);
                # so its variance about the turn's axis is at least (w × that rate)², in the gains
                # and in what is published, and the accelerometer teaches the bias again. Within
                # the rest nothing changed: each sample levels.
                t_rest = max(tk - dt - sc[REST_AT_SINCE], par[P_RESTMIN])  # to the last sample at rest
                rate = max(_turn_from(sc, REST_F_AT, REST_F_LAST) - turn_noise, 0.0) / t_rest
                w = max(1.0 - (p[3, 3] + p[4, 4] + p[5, 5]) / max(sc[REST_P0], 1e-30), 0.0)
                # the turn's axis (body): the rate's component the specific force sees
                a0 = sc[REST_F_AT + 1] * sc[REST_F_LAST + 2] - sc[REST_F_AT + 2] * sc[REST_F_LAST + 1]
                a1 = sc[REST_F_AT + 2] * sc[REST_F_LAST] - sc[REST_F_AT] * sc[REST_F_LAST + 2]
                a2 = sc[REST_F_AT] * sc[REST_F_LAST + 1] - sc[REST_F_AT + 1] * sc[REST_F_LAST]
                an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
                if rate > 0.0 and w > 0.0 and an > 1e-12:
                    for cv in (pb, p):
                        _bias_floor_along(cv, a0 / an, a1 / an, a2 / an, (w * rate) ** 2)
                # about the vertical only the field sees a turn (``_rest_yaw``): a rest that gave
                # the bias most of what it knows (w at least a half) and whose field was too short
                # to bound a turn to ``rest_yaw_rate_rad_s`` at ``rest_yaw_sigmas`` σ leaves the
                # bias along the vertical as uncertain as w times what the field could not exclude
                # (the cold prior at most), in the gains and in what is published. A rest with no
                # field fitted (none, or disturbed) is taken at its word, as before
                var_yaw_rate = sc[REST_YVR]
                if w >= 0.5 and par[P_RESTYAWSIG] > 0.0 and math.isfinite(var_yaw_rate) and par[P_RESTYAWSIG] * math.sqrt(var_yaw_rate) > par[P_RESTYAWRATE]:
                    var_u = min(w * w * var_yaw_rate, par[P_BPRIOR] ** 2)
                    for cv in (pb, p):
                        _bias_floor_along(cv, c[2, 0], c[2, 1], c[2, 2], var_u)
                sc[REST_AT_SINCE] = math.nan
            sc[AT_REST] = 1.0 if at_rest else 0.0
            # ---- accelerometer, in the attitude half a step back: the prediction turned ``q`` by
            # the rate of the whole step (t_{k-1}, t_k], whose middle is where that rate belongs
            # (a point sample leads by dt/2; a sample averaged over the step, and the specific
            # force with it, is centred there). ``f`` is turned by exp(-(ω - b) dt/2) instead of
            # ``q``, which is the same: C(q ⊗ exp(-v)) f = C(q) (exp(-v) f). At 286 Hz this is
            # 1.75 ms; at 50 Hz, 10 ms, a 3° tilt of the specific force at 300 °/s.
            _dcm_into(q, c)
            for i in range(3):
                f_mid[i] = f[i]
            h = 0.5 * own  # half the sample's own period: a step over dropped rows is longer
            _rotate_by(f_mid, -h * w0, -h * w1, -h * w2)
            f = f_mid
            e2 = 0.0
            for i in range(3):
                d = f[i] + GRAVITY_M_S2 * c[2, i]  # f - Cᵀ (0, 0, -g)
                e2 += d * d
            release = math.exp(-dt / par[P_RELEASE])
            sc[ACC_VAR] = max(e2, sc[ACC_VAR] * release + (1.0 - release) * e2)  # fast attack, slow release
            lin_var = 0.0 if at_rest else max(sc[ACC_VAR] - par[P_ACC] ** 2, 0.0)
            fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
            rate_v = c[2, 0] * w0 + c[2, 1] * w1 + c[2, 2] * w2  # about down
            walking = _gait(sc, tk, fn, max(wn * wn - rate_v * rate_v, 0.0), dt, gait_lin)
            if walking:
                sc[GAIT_WALK_S] += dt
            sc[GAIT_VLP] += min(dt / par[P_LPTAU], 1.0) * (rate_v - sc[GAIT_VLP])
            if at_rest and fn > 1e-3:
                # no linear acceleration: each sample is a white measurement of the gravity direction
                for i in range(3):
                    acc_lp_n[i] = c[i, 0] * f[0] + c[i, 1] * f[1] + c[i, 2] * f[2]
                # h = Cᵀ e: ∂h/∂δθ = Cᵀ [e]×, with [e]× = [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]
                for i in range(3):
                    h_body[i, 0] = -c[1, i]
                    h_body[i, 1] = c[0, i]
                    h_body[i, 2] = 0.0
                    vec[i] = f[i] / fn + c[2, i]  # f/|f| - Cᵀ e
                    r3[i] = par[P_ACC] ** 2 / g2
                _update(q, bias, p, h_body, vec, r3, False, wk, dth, pb, r3)
                _rotate_by(acc_lp_n, dth[0], dth[1], dth[2])
            elif not at_rest:
                tau = par[P_LPTAU]
                a = min(dt / tau, 1.0)
                for i in range(3):
                    acc_lp_n[i] += a * (c[i, 0] * f[0] + c[i, 1] * f[1] + c[i, 2] * f[2] - acc_lp_n[i])
                ln = math.sqrt(acc_lp_n[0] ** 2 + acc_lp_n[1] ** 2 + acc_lp_n[2] ** 2)
                if par[P_LFS] > 0.0 and _level_check(par, sc, q, p, pb, acc_lp_n, ln, tk, cos_level_min):
                    pass  # leveled again to the low-passed specific force: no update from it this sample
                elif ln > 1e-3:
                    bound = (par[P_LPVEL] / tau) ** 2
                    noise = par[P_ACC] ** 2 * dt / (2.0 * tau)
                    lp_var = noise + min(lin_var, bound)
                    white = 2.0 * tau / max(dt, 1e-4) / g2  # coloured → white per sample
                    # the budget: a walker's turn accelerates the device by v ψ̇ toward its centre
                    # for as long as it lasts, which the gains' bound does not allow for
                    walk = (par[P_WALKSPEED] * sc[GAIT_VLP]) ** 2 if walking else 0.0
                    lp_var_b = noise + min(lin_var, bound + walk)
                    for i in range(3):
                        vec[i] = acc_lp_n[i] / ln
                        r3[i] = lp_var * white
                        rb3[i] = lp_var_b * white
                    vec[2] += 1.0  # z - e, e = (0, 0, -1)
                    _update(q, bias, p, h_acc, vec, r3, False, wk, dth, pb, rb3)
                    _rotate_by(acc_lp_n, dth[0], dth[1], dth[2])  # the low-pass lives in the corrected frame
            flags[k, 2] = lin_var > 0.25  # more than 0.5 m/s² of linear acceleration
            if at_rest:  # each sample levels the filter: the level check has nothing to wait for
                _fault_clear(sc, LEVEL_SINCE, LEVEL_PEND)
            if at_rest:
                # the gyro reads its bias, and whatever rotation the specific force's turn since
                # the rest began allows beyond its noise (2σ of two samples of the 0.05 s
                # low-pass), as a mean rate: a pause in a slow turn back and forth reads as
                # rest, and the rate around it would be taken for the bias
                r_rest = par[P_GYR] ** 2 + (max(turn - turn_noise, 0.0) / max(tk - sc[REST_SINCE], par[P_RESTMIN])) ** 2
                for i in range(3):
                    vec[i] = w_raw[i] - bias[i]
                    r3[i] = r_rest
                _update(q, bias, p, h_rest, vec, r3, False, wk, dth, pb, r3)
            if has_mag[k]:
                flags[k, 3] = _mag(par, sc, q, bias, p, tk, mag[k], w_raw, c, hm, wk, dth, pb, walking)
        _euler_j_into(q, jm)
        if bias_floor:
            _acc_bias_floor(par, sc, fl)
        elif fl_dirty:
            fl[:, :] = 0.0
            fl_dirty = False
        if sc[HEAD_PEND] > 0.0 or sc[LEVEL_PEND] > 0.0:
            # a fault check's gate exceeded, not yet acted on: the disagreement as a 1-σ of its own
            fl[0, 0] += sc[LEVEL_PEND]
            fl[1, 1] += sc[LEVEL_PEND]
            fl[2, 2] += sc[HEAD_PEND]
            fl_dirty = True
        for i in range(3):  # cov = J (Pθθ + the accelerometer bias' tilt + a pending fault) Jᵀ
            for j in range(3):
                acc_ = 0.0
                for l_ in range(3):
                    for m_ in range(3):
                        acc_ += jm[i, l_] * (pb[l_, m_] + fl[l_, m_]) * jm[j, m_]
                out_cov[k, i, j] = acc_
        sign = -1.0 if q[0] < 0.0 else 1.0  # w >= 0 on the wire
        for i in range(4):
            out_q[k, i] = sign * q[i]
        w, x, y, z = q[0], q[1], q[2], q[3]
        out_rpy[k, 0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        out_rpy[k, 1] = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        out_rpy[k, 2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        for i in range(3):
            out_bias[k, i] = bias[i]
            out_bsig[k, i] = math.sqrt(max(pb[3 + i, 3 + i], 0.0))
        finite = True
        for i in range(4):
            if not math.isfinite(q[i]):
                finite = False
        for i in range(6):
            if not (math.isfinite(p[i, i]) and math.isfinite(pb[i, i])):
                finite = False
        if not finite:
            _reset(sc, q, bias, p, pb, False)
            flags[k, 1] = True


@njit(cache=True)
def run_device(
    par: np.ndarray,
    sc: np.ndarray,
    q: np.ndarray,
    bias: np.ndarray,
    p: np.ndarray,
    pb: np.ndarray,
    acc_lp_n: np.ndarray,
    gyr_lp: np.ndarray,
    acc_lp: np.ndarray,
    frame_m: np.ndarray,
    cal: np.ndarray,
    calibrated: bool,
    t_s: np.ndarray,
    acc: np.ndarray,
    gyr: np.ndarray,
    mag: np.ndarray,
    rows: np.ndarray,
) -> None:
    """One batch in the device's own axes, raw magnetometer (NaN rows: none): the frame and the
    calibration (``batch_kernel.to_frd``), ``run_batch``, and the results into ``rows``
    (``batch_kernel`` layout; ``ROW_OK``/``ROW_GUARD`` are left to ``finish_rows``)."""
    n = t_s.shape[0]
    acc_f, gyr_f, mag_f = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    has_mag = np.empty(n, dtype=np.bool_)
    to_frd(frame_m, cal, calibrated, acc, gyr, mag, acc_f, gyr_f, mag_f, has_mag, sc[LAST_MAG : LAST_MAG + 3])
    out_q, out_rpy, out_cov = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 3, 3))
    out_bias, out_bsig = np.empty((n, 3)), np.empty((n, 3))
    flags = np.zeros((n, 4), dtype=np.bool_)
    run_batch(par, sc, q, bias, p, pb, acc_lp_n, gyr_lp, acc_lp, t_s, acc_f, gyr_f, mag_f, has_mag, out_q, out_rpy, out_cov, out_bias, out_bsig, flags)
    for k in range(n):
        r = rows[k]
        for i in range(4):
            r[ROW_Q + i] = out_q[k, i]
        for i in range(3):
            r[ROW_RPY + i] = out_rpy[k, i]
            r[ROW_BIAS + i] = out_bias[k, i]
            r[ROW_BSIG + i] = out_bsig[k, i]
            for j in range(3):
                r[ROW_COV + 3 * i + j] = out_cov[k, i, j]
        r[ROW_INIT] = 1.0 if flags[k, 0] else 0.0
        r[ROW_RESTART] = 1.0 if flags[k, 1] else 0.0
        r[ROW_ACCD] = 1.0 if flags[k, 2] else 0.0
        r[ROW_MAGU] = 1.0 if flags[k, 3] else 0.0


@njit(cache=True)
def run_wire(
    par: np.ndarray,
    sc: np.ndarray,
    q: np.ndarray,
    bias: np.ndarray,
    p: np.ndarray,
    pb: np.ndarray,
    acc_lp_n: np.ndarray,
    gyr_lp: np.ndarray,
    acc_lp: np.ndarray,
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
) -> tuple[int, int, int, int, float, float, int]:
    """RawBatch bytes to the AttitudeBatch's float arrays in one call (the service's hot path):
    ``open_batch``, ``run_device`` in the batch's frame (else ``frame``, the device's),
    ``close_batch`` (the summary and the last row into the device's ``summary`` and ``last``).
    The AttitudeBatch's float arrays go into ``out``. Returns (code, seq, status, byte count,
    first t, last t, samples); any code but OK has changed nothing (``wire_kernel.no_batch``;
    ``FALLBACK`` also when ``out`` is too small)."""
    code, seq, frame_m, t, acc, gyr, mag, _ = open_batch(buf, has_last, last_seq, last_t, frame, out)
    if code != OK:
        return no_batch(code, seq)
    n = t.shape[0]
    rows = np.zeros((n, N_ROW))
    run_device(par, sc, q, bias, p, pb, acc_lp_n, gyr_lp, acc_lp, frame_m, cal, calibrated, t, acc, gyr, mag, rows)
    status, size = close_batch(rows, t, thr, calibrated, False, frame_m, align, summary, last, out)
    return code, seq, status, size, t[0], t[n - 1], n
