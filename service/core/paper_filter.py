"""The paper's 6-state Kalman filter (eq. 11-18), with its printed errors corrected.

State (eq. 11): three Euler angles and three gyro drifts. The paper orders them
(θ, φ, ψ, dθ, dφ, dψ); we keep (roll φ, pitch θ, yaw ψ) so that index i pairs with gyro
axis i in FRD. A, B, H, Q and R (eq. 12-18) are block-diagonal in the angle/drift pairs,
so the 6-state filter is *exactly* three independent 2-state filters (angle_i, drift_i):

    x = [angle, drift]                      A = [[1, -dt], [0, 1]]  (eq. 12)
    x⁻ = A x + B u,  B u = [dt·u, 0]         u = gyro rate on that axis (eq. 13-14)
    P⁻ = A P Aᵀ + Q                          Q = diag(σ_g² dt², q_b dt)
    z = accelerometer tilt / magnetometer yaw (eq. 16),  H = [1, 0] (eq. 17)
    K = P⁻Hᵀ (H P⁻ Hᵀ + R)⁻¹
    x = x⁻ + K (z - H x⁻)                    (yaw innovation wrapped to (-π, π])
    P = (I - KH) P⁻ (I - KH)ᵀ + K R Kᵀ       (Joseph form)

and we run the recursion that way: the same numbers as the 6×6 matrices, without the zeros.

Departures from the print, each deliberate:
- eq. 14 feeds ``u = (-g_y, -g_x, -g_z)`` for the paper's phone axes. In body FRD the
  small-angle Euler rates are ``(φ̇, θ̇, ψ̇) ≈ (ω_x, ω_y, ω_z)``, so u = gyro in FRD. The
  paper's design (raw rates as Euler rates, exact only near level) is kept on purpose:
  this is the paper's estimator. Near pitch ±90° the roll measurement is undefined; the
  service reports ``degraded`` there (``pitch_guard_deg``).
- eq. 15 sets ``P0 = Q``: a per-step process noise as the initial uncertainty would declare
  alignment on the first sample. P0 is the measurement variance of the angles the state is
  initialised from (the paper initialises angles from the first measurement) and a prior
  for the drifts (``bias_prior_rad_s``).
- eq. 18 is printed as a second ``H``; it is R. R is computed per sample by propagating
  the accelerometer and magnetometer noise through eq. 1, 2 and 10 (``measurements``).
- Initial drifts "from the first stationary samples": at the end of the first
  ``init_window_s``, if the gyro was at rest, its mean is applied as a measurement of the
  drift states with variance ``var(ω)/N`` (a Kalman update, so angles and drifts stay
  consistent); until then the status is ``initializing``.
- The yaw measurement uses the same sample's accelerometer tilt (eq. 16 as printed). It and
  the tilt measurement are skipped while the specific-force magnitude departs from g by more
  than ``accel_disturbance_m_s2`` (a shaken device), and flagged ``accel_disturbed``.
- Not in the paper: the yaw measurement is also skipped while the field's strength or dip
  departs from its reference (``mag_disturbed``); the yaw variance then grows by Q alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.core.measurements import heading_from_mag, level_components, tilt_from_accel, tilt_sigma_rad

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665
TWO_PI = 2.0 * math.pi


@dataclass
class PaperFilterParams:
    """Settings of the paper's filter; all 1-σ per sample unless noted.

    Attributes:
        acc_noise_m_s2: accelerometer white noise per axis, m/s².
        gyr_noise_rad_s: gyroscope white noise per axis, rad/s.
        mag_noise_uT: magnetometer white noise per axis, µT.
        bias_prior_rad_s: 1-σ of the gyro drift before any estimate, rad/s.
        bias_random_walk_rad_s2: drift random walk, rad/s per √s.
        init_window_s: duration of the initial stationary drift estimate, s.
        rest_gyro_std_rad_s: max per-axis gyro std over the window to count as at rest, rad/s.
        accel_disturbance_m_s2: | |f| - g | above which accelerometer angles are not used, m/s².
        max_gap_s: a gap between samples longer than this re-initialises the angles, s.
        mag_norm_limit, mag_dip_limit_rad: magnetic disturbance limits: field strength (share
            of the reference: the calibrated strength, else learned) and dip angle (learned).
    """

    acc_noise_m_s2: float = 0.02
    gyr_noise_rad_s: float = 0.005
    mag_noise_uT: float = 0.5
    bias_prior_rad_s: float = math.radians(1.0)
    bias_random_walk_rad_s2: float = 1e-4
    init_window_s: float = 0.5
    rest_gyro_std_rad_s: float = 0.02
    accel_disturbance_m_s2: float = 1.0
    max_gap_s: float = 0.5
    mag_norm_limit: float = 0.12
    mag_dip_limit_rad: float = math.radians(8.0)


@dataclass
class PaperFilterState:
    """Snapshot of the three 2-state filters; lists of 3 floats, axis order (roll, pitch, yaw)."""

    angle: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    drift: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    p00: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    p01: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    p11: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    tilt_initialised: bool = False
    yaw_initialised: bool = False
    init_done: bool = False
    init_start_t: float = 0.0
    init_n: int = 0
    init_sum: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    init_sumsq: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    last_t: float | None = None
    mag_ref_norm: float | None = None
    mag_ref_dip: float | None = None


@dataclass
class BatchOutput:
    """Per-sample results of one batch; angles in (roll, pitch, yaw) order.

    Attributes:
        rpy_rad: (N, 3). var_rad2: (N, 3) diagonal of the angle covariance (the filter's
        angle covariance is diagonal by construction). bias_rad_s, bias_sigma_rad_s: (N, 3),
        FRD. initializing, degraded, accel_disturbed, mag_used: (N,) bool.
    """

    rpy_rad: FloatArray
    var_rad2: FloatArray
    bias_rad_s: FloatArray
    bias_sigma_rad_s: FloatArray
    initializing: NDArray[np.bool_]
    restarted: NDArray[np.bool_]
    accel_disturbed: NDArray[np.bool_]
    mag_used: NDArray[np.bool_]
    q: FloatArray | None = None
    cov_rad2: FloatArray | None = None
    at_rest: bool | None = None
    mag_disturbed: bool = False


def _wrap(a: float) -> float:
    a = math.fmod(a + math.pi, TWO_PI)
    if a <= 0.0:
        a += TWO_PI
    return a - math.pi


class PaperFilter:
    """The paper's filter over whole batches; see the module docstring for the equations."""

    name = "paper"

    def __init__(self, params: PaperFilterParams | None = None) -> None:
        self.params = params or PaperFilterParams()
        self.state = PaperFilterState()
        self.mag_disturbed = False

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the drift estimate and its variance."""
        old = self.state
        self.state = PaperFilterState(mag_ref_norm=old.mag_ref_norm, mag_ref_dip=old.mag_ref_dip)
        if keep_drift and old.init_done:
            self.state.drift = list(old.drift)
            self.state.p11 = list(old.p11)
            self.state.init_done = True

    def process(
        self,
        t_s: FloatArray,
        acc_frd_m_s2: FloatArray,
        gyr_frd_rad_s: FloatArray,
        mag_frd_uT: FloatArray | None,
    ) -> BatchOutput:
        """Run the filter over one batch.

        Args:
            t_s: sample times, s, shape (N,), strictly increasing and after the previous batch.
            acc_frd_m_s2: specific force, m/s², FRD, (N, 3).
            gyr_frd_rad_s: angular rate, rad/s, FRD, (N, 3).
            mag_frd_uT: calibrated (or raw) field, µT, FRD, (N, 3), NaN rows where no new
                sample; or None when the batch carries no magnetometer.
        """
        p = self.params
        n = len(t_s)
        # Measurements for the whole batch at once (eq. 16): they depend only on the sample.
        roll_m, pitch_m = tilt_from_accel(acc_frd_m_s2)
        sig_roll, sig_pitch = tilt_sigma_rad(acc_frd_m_s2, p.acc_noise_m_s2)
        acc_norm = np.linalg.norm(acc_frd_m_s2, axis=1)
        disturbed = np.abs(acc_norm - GRAVITY_M_S2) > p.accel_disturbance_m_s2
        if mag_frd_uT is not None:
            has_mag = np.all(np.isfinite(mag_frd_uT), axis=1)
            mag = np.where(has_mag[:, None], mag_frd_uT, 1.0)
            yaw_m = heading_from_mag(mag, roll_m, pitch_m)
            x_h, y_h = level_components(mag, roll_m, pitch_m)
            b_h = np.maximum(np.hypot(x_h, y_h), 1e-9)
            b_v = np.sqrt(np.maximum(np.sum(mag * mag, axis=1) - b_h * b_h, 0.0))
            # heading noise: field noise over the horizontal field, plus roll error tilting it
            var_yaw_m = (p.mag_noise_uT / b_h) ** 2 + (b_v / b_h) ** 2 * sig_roll**2
            # magnetic disturbance (a departure from this addition to the paper): field strength,
            # and dip = angle between the field and the horizontal, from the accelerometer's "up"
            norm = np.linalg.norm(mag, axis=1)
            up = -acc_frd_m_s2 / np.maximum(acc_norm, 1e-9)[:, None]  # specific force points up at rest
            dip = np.arcsin(np.clip(-np.sum(up * mag, axis=1) / np.maximum(norm, 1e-9), -1.0, 1.0))
            s = self.state
            learn = has_mag & ~disturbed
            if s.mag_ref_norm is None and learn.any():
                s.mag_ref_norm = float(np.median(norm[learn]))
            if s.mag_ref_dip is None and learn.any():
                s.mag_ref_dip = float(np.median(dip[learn]))
            if s.mag_ref_norm is not None and s.mag_ref_dip is not None:
                mag_bad = (np.abs(norm - s.mag_ref_norm) > p.mag_norm_limit * s.mag_ref_norm) | (np.abs(dip - s.mag_ref_dip) > p.mag_dip_limit_rad)
            else:
                mag_bad = np.zeros(n, dtype=bool)
            self.mag_disturbed = bool((mag_bad & has_mag).any())
            use_mag = has_mag & ~disturbed & ~mag_bad
        else:
            yaw_m = np.zeros(n)
            var_yaw_m = np.zeros(n)
            use_mag = np.zeros(n, dtype=bool)
        var_tilt = (sig_roll**2, sig_pitch**2)

        out_rpy = np.empty((n, 3))
        out_var = np.empty((n, 3))
        out_bias = np.empty((n, 3))
        out_bvar = np.empty((n, 3))
        initializing = np.zeros(n, dtype=bool)
        restarted = np.zeros(n, dtype=bool)

        s = self.state
        ang, dr, p00, p01, p11 = s.angle, s.drift, s.p00, s.p01, s.p11
        q_ang_per_dt2 = p.gyr_noise_rad_s**2
        q_b_per_dt = p.bias_random_walk_rad_s2**2
        t_list = t_s.tolist()
        gyr = gyr_frd_rad_s.tolist()
        roll_l, pitch_l, yaw_l = roll_m.tolist(), pitch_m.tolist(), yaw_m.tolist()
        vr_l, vp_l, vy_l = var_tilt[0].tolist(), var_tilt[1].tolist(), var_yaw_m.tolist()
        dist_l = disturbed.tolist()
        mag_l = use_mag.tolist()

        for k in range(n):
            tk = t_list[k]
            g = gyr[k]
            dt = 0.0 if s.last_t is None else tk - s.last_t
            if dt > p.max_gap_s:
                # the gyro cannot bridge a gap: start the angles again, keep the drifts
                self.reset(keep_drift=True)
                s = self.state
                ang, dr, p00, p01, p11 = s.angle, s.drift, s.p00, s.p01, s.p11
                restarted[k] = True
                dt = 0.0
            s.last_t = tk

            if not s.tilt_initialised:
                if not dist_l[k]:
                    # eq. 11 initial state from the first measurement; P0 = its variance
                    ang[0], ang[1] = roll_l[k], pitch_l[k]
                    p00[0], p00[1] = vr_l[k], vp_l[k]
                    p01[0] = p01[1] = 0.0
                    p00[2] = math.pi**2  # yaw unknown until the magnetometer speaks
                    p01[2] = 0.0
                    if not s.init_done:
                        p11[0] = p11[1] = p11[2] = p.bias_prior_rad_s**2
                        s.init_start_t = tk
                    s.tilt_initialised = True
            else:
                # prediction (eq. 12-14), the three 2-state filters
                dt2 = dt * dt
                for i in range(3):
                    ang[i] += dt * (g[i] - dr[i])
                    p00[i] = p00[i] - 2.0 * dt * p01[i] + dt2 * p11[i] + q_ang_per_dt2 * dt2
                    p01[i] = p01[i] - dt * p11[i]
                    p11[i] = p11[i] + q_b_per_dt * dt
                ang[2] = _wrap(ang[2])
                if not dist_l[k]:
                    self._update_angle(0, roll_l[k], vr_l[k], wrap=False)
                    self._update_angle(1, pitch_l[k], vp_l[k], wrap=False)

            if mag_l[k] and s.tilt_initialised:
                if not s.yaw_initialised:
                    ang[2] = yaw_l[k]
                    p00[2] = vy_l[k]
                    p01[2] = 0.0
                    s.yaw_initialised = True
                else:
                    self._update_angle(2, yaw_l[k], vy_l[k], wrap=True)

            if s.tilt_initialised and not s.init_done:
                for i in range(3):
                    s.init_sum[i] += g[i]
                    s.init_sumsq[i] += g[i] * g[i]
                s.init_n += 1
                if tk - s.init_start_t >= p.init_window_s:
                    self._finish_init()
                initializing[k] = not s.init_done

            out_rpy[k] = ang
            out_var[k] = p00
            out_bias[k] = dr
            out_bvar[k] = p11
            if not (math.isfinite(ang[0] + ang[1] + ang[2]) and math.isfinite(p00[0] + p00[1] + p00[2])):
                # numerical failure: start again from the next sample, keep nothing
                self.reset(keep_drift=False)
                s = self.state
                ang, dr, p00, p01, p11 = s.angle, s.drift, s.p00, s.p01, s.p11
                s.last_t = tk
                restarted[k] = True

        return BatchOutput(
            rpy_rad=out_rpy,
            var_rad2=out_var,
            bias_rad_s=out_bias,
            bias_sigma_rad_s=np.sqrt(out_bvar),
            initializing=initializing | ~np.isfinite(out_rpy).all(axis=1),
            restarted=restarted,
            accel_disturbed=disturbed,
            mag_used=use_mag,
            mag_disturbed=self.mag_disturbed,
        )

    def _update_angle(self, i: int, z: float, r: float, wrap: bool) -> None:
        """Measurement of angle i (H = [1, 0], eq. 17) with variance r."""
        s = self.state
        p00, p01, p11 = s.p00[i], s.p01[i], s.p11[i]
        innov = z - s.angle[i]  # y = z - H x⁻
        if wrap:
            innov = _wrap(innov)
        sk = p00 + r  # S = H P⁻ Hᵀ + R
        k0, k1 = p00 / sk, p01 / sk  # K = P⁻ Hᵀ S⁻¹
        s.angle[i] += k0 * innov  # x = x⁻ + K y
        s.drift[i] += k1 * innov
        if wrap:
            s.angle[i] = _wrap(s.angle[i])
        # P = (I-KH) P⁻ (I-KH)ᵀ + K R Kᵀ, I-KH = [[1-k0, 0], [-k1, 1]]
        a = 1.0 - k0
        s.p00[i] = a * a * p00 + k0 * k0 * r
        s.p01[i] = a * (p01 - k1 * p00) + k0 * k1 * r
        s.p11[i] = k1 * k1 * p00 - 2.0 * k1 * p01 + p11 + k1 * k1 * r

    def _update_drift(self, i: int, z: float, r: float) -> None:
        """Measurement of drift i (H = [0, 1]) with variance r: the stationary-gyro mean."""
        s = self.state
        p00, p01, p11 = s.p00[i], s.p01[i], s.p11[i]
        innov = z - s.drift[i]
        sk = p11 + r
        k0, k1 = p01 / sk, p11 / sk
        s.angle[i] += k0 * innov
        s.drift[i] += k1 * innov
        if i == 2:
            s.angle[i] = _wrap(s.angle[i])
        # P = (I-KH) P⁻ (I-KH)ᵀ + K R Kᵀ, I-KH = [[1, -k0], [0, 1-k1]]
        b = 1.0 - k1
        s.p00[i] = p00 - 2.0 * k0 * p01 + k0 * k0 * p11 + k0 * k0 * r
        s.p01[i] = b * (p01 - k0 * p11) + k0 * k1 * r
        s.p11[i] = b * b * p11 + k1 * k1 * r

    def _finish_init(self) -> None:
        s, p = self.state, self.params
        n = max(s.init_n, 1)
        means = [v / n for v in s.init_sum]
        variances = [max(s.init_sumsq[i] / n - means[i] ** 2, 0.0) for i in range(3)]
        if n >= 2 and max(variances) <= p.rest_gyro_std_rad_s**2:
            for i in range(3):
                # variance of a mean of n samples; never below the stated gyro noise
                r = max(variances[i], p.gyr_noise_rad_s**2) / n
                self._update_drift(i, means[i], r)
        # Not at rest: no stationary estimate; the drifts keep their prior and the filter
        # learns them from the angle measurements as it runs (slower to align).
        s.init_done = True
