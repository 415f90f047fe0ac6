"""``mekf``: a multiplicative (error-state) Kalman filter on the unit quaternion.

Why a second estimator: the paper's filter (``paper_filter``) keeps Euler angles in the state
and feeds gyro rates in as Euler-angle rates; that is exact only near level and singular at
pitch ±90°, and its covariance ignores every error the gyro makes besides white noise.

Frames: NED navigation, FRD body. Nominal state: ``q`` (ned_from_body) and gyro bias ``b``
(rad/s, FRD). Error state (6): ``δθ`` — a small rotation in NED, ``q_true = exp(δθ) ⊗ q`` —
and ``δb``. With ``C = C(q)``:

    prediction   q ← q ⊗ exp((ω - b) dt)                     (exact rotation, any angle)
                 F = [[I, -C dt], [0, I]]
                 Q = diag((σ_g² dt² + (k_sf |ω| dt)²) I, q_b² dt I)
                 P ← F P Fᵀ + Q
    accelerometer  a = LP_τ(C f) in NED (updated every sample, rotated with every correction),
                 z = a / |a|,  h = e = (0, 0, -1),  H = [[e]×, 0]
    magnetometer   heading of C m in NED: z = -atan2(m_n,E, m_n,N) is δθ_z: H = [0 0 1 | 0 0 0]
                 (yaw only: a disturbed field can never tilt roll and pitch)
    at rest      z = ω (the raw gyro): H = [0, I]   (tightens the bias)
    update       K = P Hᵀ (H P Hᵀ + R)⁻¹, x = K y, P = (I-KH) P (I-KH)ᵀ + K R Kᵀ (Joseph)
    reset        q ← exp(δθ) ⊗ q, b ← b + δb

Noise by evidence, not by fixed thresholds alone:
- Why a low-passed accelerometer in NED: linear acceleration is the derivative of a velocity
  that stays bounded for anything held or worn, so its low-pass over τ is at most about
  ``v/τ``, while a tilt error passes the low-pass unchanged (the idea of VQF, Laidig & Seel
  2023, here as a Kalman measurement). Its noise is coloured (correlation time ≈ τ); a
  coloured noise of variance σ² and correlation time τ is equivalent to a white noise of
  per-sample variance ``σ² · 2τ/dt``, which is the R it gets. σ² comes from the evidence:
  the linear-acceleration variance ``|f - Cᵀ(0,0,-g)|²`` (fast attack, slow release), capped
  at ``(acc_lp_velocity_m_s/τ)²``; at rest it is the sensor noise alone, so a still device
  converges at once and a tapped one is de-weighted at once.
- The magnetometer's heading error after calibration is also slowly varying (residual
  calibration, local fields); it enters the same way (``mag_heading_sys_rad``, ``mag_tau_s``).
- Magnetic disturbance: field strength and dip angle are compared with a reference (the
  calibrated strength, or learned from the first undisturbed samples); beyond the limits the
  magnetometer is not used (``mag_disturbed``), and the yaw covariance grows by the gyro model
  meanwhile. A new field that stays steady for ``mag_new_field_s`` becomes the reference.
- Rest: the gyro deviates from its own low-pass by less than ``rest_gyr_rad_s`` and the
  accelerometer from its low-pass by less than ``rest_acc_m_s2`` for ``rest_min_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.core.measurements import heading_from_mag, tilt_from_accel
from service.core.paper_filter import BatchOutput
from service.core.rotations import euler_to_quat, quat_to_euler

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665


@dataclass
class MekfParams:
    """Settings of the ``mekf`` estimator (1-σ values; rates per sample).

    Attributes:
        acc_noise_m_s2, gyr_noise_rad_s, mag_noise_uT: white sensor noise.
        gyr_scale_error: scale-factor and axis-misalignment error of the gyro, as a fraction of
            the rate (MEMS gyros: 0.5-3 %); it dominates the attitude error in fast motion.
        bias_prior_rad_s: gyro-bias 1-σ before any evidence.
        bias_random_walk_rad_s2: bias instability, rad/s per √s.
        acc_lp_tau_s: low-pass time constant of the NED specific force, s.
        acc_lp_velocity_m_s: velocity scale that bounds what linear acceleration leaves after
            the low-pass, m/s.
        acc_release_s: release time of the linear-acceleration evidence, s.
        mag_heading_sys_rad, mag_tau_s: slowly varying heading error of the (calibrated)
            magnetometer and its correlation time.
        mag_norm_limit, mag_dip_limit_rad: disturbance limits on field strength (fraction of
            the reference) and dip angle.
        mag_new_field_s: a steady new field becomes the reference after this long, s.
        rest_gyr_rad_s, rest_acc_m_s2, rest_rate_rad_s, rest_min_s, rest_tau_s: rest detection.
        max_gap_s: a gap between samples longer than this re-initialises the attitude, s.
    """

    acc_noise_m_s2: float = 0.02
    gyr_noise_rad_s: float = 0.005
    mag_noise_uT: float = 0.5
    gyr_scale_error: float = 0.02
    bias_prior_rad_s: float = math.radians(5.0)
    bias_random_walk_rad_s2: float = 2e-5
    acc_lp_tau_s: float = 1.0
    acc_lp_velocity_m_s: float = 0.1
    acc_release_s: float = 1.0
    mag_heading_sys_rad: float = math.radians(1.0)
    mag_tau_s: float = 10.0
    mag_norm_limit: float = 0.12
    mag_dip_limit_rad: float = math.radians(8.0)
    mag_new_field_s: float = 20.0
    rest_gyr_rad_s: float = math.radians(2.0)
    rest_acc_m_s2: float = 0.5
    rest_rate_rad_s: float = math.radians(0.3)
    rest_min_s: float = 0.5
    rest_tau_s: float = 0.25
    max_gap_s: float = 0.5


@dataclass
class MekfState:
    """Snapshot of the filter (nominal state, covariance and the detectors' memories)."""

    q: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    bias: FloatArray = field(default_factory=lambda: np.zeros(3))
    p: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))
    initialised: bool = False
    yaw_known: bool = False
    keep_bias: bool = False
    last_t: float | None = None
    acc_var: float = 0.0
    acc_lp_n: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    gyr_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    acc_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    rest_since: float | None = None
    at_rest: bool = False
    mag_disturbed: bool = False
    mag_ref_norm: float = 0.0
    mag_ref_dip: float = 0.0
    mag_ref_n: int = 0
    mag_cand_norm: float = 0.0
    mag_cand_dip: float = 0.0
    mag_cand_since: float | None = None
    mag_last_t: float | None = None


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


E_DOWN = np.array([0.0, 0.0, -1.0])  # unit specific force of a device at rest, NED
SKEW_E = _skew(E_DOWN)
EYE3 = np.eye(3)
H_ACC = np.hstack([SKEW_E, np.zeros((3, 3))])
H_REST = np.hstack([np.zeros((3, 3)), EYE3])
H_YAW = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _quat_exp(v: FloatArray) -> FloatArray:
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * v[0], s * v[1], s * v[2]])


def _dcm(q: FloatArray) -> FloatArray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_jacobian(q: FloatArray) -> FloatArray:
    """∂(roll, pitch, yaw)/∂δθ for a rotation error δθ in NED (ZYX Euler), 3×3.

    The NED angular velocity is ``E (φ̇, θ̇, ψ̇)`` with columns ``C_z C_y e_x``, ``C_z e_y``,
    ``e_z``; J = E⁻¹. Singular at pitch ±90° (the Euler representation, not the filter).
    """
    w, x, y, z = q
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    cp = max(math.sqrt(max(1.0 - sp * sp, 0.0)), 1e-6)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    cy, sy = math.cos(yaw), math.sin(yaw)
    # E⁻¹ for E = [[cy cp, -sy, 0], [sy cp, cy, 0], [-sp, 0, 1]]
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [cy * sp / cp, sy * sp / cp, 1.0]])


class Mekf:
    """Error-state Kalman filter on the quaternion; see the module docstring."""

    name = "mekf"

    def __init__(self, params: MekfParams | None = None, mag_ref_norm_uT: float | None = None) -> None:
        self.params = params or MekfParams()
        self.state = MekfState()
        self.mag_ref_norm_uT = mag_ref_norm_uT

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the bias estimate and its variance."""
        old = self.state
        self.state = MekfState()
        if keep_drift and old.initialised:
            self.state.bias = old.bias.copy()
            self.state.p[3:, 3:] = old.p[3:, 3:]
            self.state.keep_bias = True
        self.state.mag_ref_norm, self.state.mag_ref_dip, self.state.mag_ref_n = old.mag_ref_norm, old.mag_ref_dip, old.mag_ref_n

    # ------------------------------------------------------------------------------
    def _initialise(self, t: float, f: FloatArray, m: FloatArray | None) -> None:
        p, s = self.params, self.state
        roll, pitch = tilt_from_accel(f[None, :])
        yaw, var_yaw = 0.0, math.pi**2
        if m is not None:
            yaw = float(heading_from_mag(m[None, :], roll, pitch)[0])
            var_yaw = 4.0 * p.mag_heading_sys_rad**2 + (p.mag_noise_uT / 20.0) ** 2
        s.q = euler_to_quat(roll, pitch, np.array([yaw]))[0]
        var_tilt = (p.acc_noise_m_s2**2 + 0.25) / GRAVITY_M_S2**2  # one sample, allowing 0.5 m/s² of motion
        e = np.linalg.inv(euler_jacobian(s.q))
        pbb = s.p[3:, 3:].copy() if s.keep_bias else EYE3 * p.bias_prior_rad_s**2
        s.p = np.zeros((6, 6))
        s.p[:3, :3] = e @ np.diag([var_tilt, var_tilt, var_yaw]) @ e.T
        s.p[3:, 3:] = pbb
        s.keep_bias = False
        s.acc_var = 0.25
        s.acc_lp = f.copy()
        s.acc_lp_n = _dcm(s.q) @ f
        s.gyr_lp = np.zeros(3)
        s.initialised = True
        s.yaw_known = m is not None
        s.last_t = t

    def _update(self, h: FloatArray, y: FloatArray, r: FloatArray, frozen: slice | None = None) -> FloatArray:
        """Kalman update; returns the attitude correction δθ.

        States in ``frozen`` get zero gain (a Schmidt "consider" update: their uncertainty
        enters S, but this measurement never moves them); the Joseph form stays exact for
        any gain.
        """
        s = self.state
        ph = s.p @ h.T  # P Hᵀ
        sk = h @ ph + r  # S = H P Hᵀ + R
        k = np.linalg.solve(sk, ph.T).T  # K = P Hᵀ S⁻¹
        if frozen is not None:
            k[frozen] = 0.0
        dx = k @ y  # δx = K y
        ikh = np.eye(6) - k @ h
        s.p = ikh @ s.p @ ikh.T + k @ r @ k.T  # P = (I-KH) P (I-KH)ᵀ + K R Kᵀ
        s.q = _quat_mul(_quat_exp(dx[:3]), s.q)  # reset: q ← exp(δθ) ⊗ q
        s.q /= math.sqrt(float(s.q @ s.q))
        s.bias = s.bias + dx[3:]
        return dx[:3]

    def _predict(self, dt: float, w_raw: FloatArray) -> None:
        p, s = self.params, self.state
        w = w_raw - s.bias
        c = _dcm(s.q)
        s.q = _quat_mul(s.q, _quat_exp(w * dt))  # exact rotation over dt, no small-angle shortcut
        s.q /= math.sqrt(float(s.q @ s.q))
        wn = math.sqrt(float(w @ w))
        q_th = p.gyr_noise_rad_s**2 * dt * dt + (p.gyr_scale_error * wn * dt) ** 2
        pp = s.p
        cdt = c * dt
        # P = F P Fᵀ + Q with F = [[I, -C dt], [0, I]], by blocks
        pbb = pp[3:, 3:]
        ptb = pp[:3, 3:] - cdt @ pbb
        pp[:3, :3] = pp[:3, :3] - cdt @ pp[3:, :3] - pp[:3, 3:] @ cdt.T + cdt @ pbb @ cdt.T + q_th * EYE3
        pp[:3, 3:] = ptb
        pp[3:, :3] = ptb.T
        pp[3:, 3:] = pbb + (p.bias_random_walk_rad_s2**2 * dt) * EYE3

    def _detect_rest(self, t: float, dt: float, w_raw: FloatArray, f: FloatArray) -> None:
        p, s = self.params, self.state
        alpha = min(dt / p.rest_tau_s, 1.0)
        s.gyr_lp += alpha * (w_raw - s.gyr_lp)
        s.acc_lp += alpha * (f - s.acc_lp)
        # still: the gyro is steady *and* its mean is explained by the bias (a slow, smooth
        # rotation is steady too, but its mean exceeds the bias uncertainty)
        bias_sigma = math.sqrt(max(float(np.max(np.diag(s.p)[3:])), 0.0))
        steady = float(np.max(np.abs(w_raw - s.gyr_lp))) < p.rest_gyr_rad_s and float(np.max(np.abs(f - s.acc_lp))) < p.rest_acc_m_s2
        still = steady and float(np.max(np.abs(s.gyr_lp - s.bias))) < p.rest_rate_rad_s + 3.0 * bias_sigma
        if not still:
            s.rest_since = None
        elif s.rest_since is None:
            s.rest_since = t
        s.at_rest = s.rest_since is not None and t - s.rest_since >= p.rest_min_s

    def _accel(self, dt: float, f: FloatArray) -> bool:
        """Gravity from the low-passed NED specific force; returns whether the device accelerates."""
        p, s = self.params, self.state
        c = _dcm(s.q)
        resid = f + GRAVITY_M_S2 * c[2, :]  # f - Cᵀ (0, 0, -g)
        e2 = float(resid @ resid)
        release = math.exp(-dt / p.acc_release_s)
        s.acc_var = max(e2, s.acc_var * release + (1.0 - release) * e2)  # fast attack, slow release
        lin_var = 0.0 if s.at_rest else max(s.acc_var - p.acc_noise_m_s2**2, 0.0)
        if s.at_rest:
            # at rest there is no linear acceleration: each sample is an unbiased, white
            # measurement of the gravity direction (and the low-pass follows it)
            s.acc_lp_n = c @ f
            fn = math.sqrt(float(f @ f))
            h_body = np.hstack([c.T @ SKEW_E, np.zeros((3, 3))])  # h = Cᵀ e: ∂h/∂δθ = Cᵀ [e]×
            r = p.acc_noise_m_s2**2 / GRAVITY_M_S2**2
            dth = self._update(h_body, f / fn - c.T @ E_DOWN, r * EYE3)
            s.acc_lp_n = _dcm(_quat_exp(dth)) @ s.acc_lp_n
            return False
        tau = p.acc_lp_tau_s
        s.acc_lp_n += min(dt / tau, 1.0) * (c @ f - s.acc_lp_n)
        norm = math.sqrt(float(s.acc_lp_n @ s.acc_lp_n))
        if norm > 1e-3:
            lp_var = p.acc_noise_m_s2**2 * dt / (2.0 * tau) + min(lin_var, (p.acc_lp_velocity_m_s / tau) ** 2)
            r = lp_var / GRAVITY_M_S2**2 * (2.0 * tau / max(dt, 1e-4))  # coloured → white per sample
            dth = self._update(H_ACC, s.acc_lp_n / norm - E_DOWN, r * EYE3)
            s.acc_lp_n = _dcm(_quat_exp(dth)) @ s.acc_lp_n  # the low-pass lives in the corrected frame
        return lin_var > 0.25  # more than 0.5 m/s² of linear acceleration

    def process(
        self,
        t_s: FloatArray,
        acc_frd_m_s2: FloatArray,
        gyr_frd_rad_s: FloatArray,
        mag_frd_uT: FloatArray | None,
    ) -> BatchOutput:
        """Run over one batch (same contract as ``PaperFilter.process``)."""
        p = self.params
        n = len(t_s)
        out_q = np.empty((n, 4))
        out_cov = np.empty((n, 3, 3))
        out_bias = np.empty((n, 3))
        out_bsig = np.empty((n, 3))
        initializing = np.zeros(n, dtype=bool)
        restarted = np.zeros(n, dtype=bool)
        accel_disturbed = np.zeros(n, dtype=bool)
        mag_used = np.zeros(n, dtype=bool)
        has_mag = np.zeros(n, dtype=bool) if mag_frd_uT is None else np.all(np.isfinite(mag_frd_uT), axis=1)
        times = t_s.tolist()
        for k in range(n):
            s = self.state
            tk = times[k]
            f = acc_frd_m_s2[k]
            w_raw = gyr_frd_rad_s[k]
            m = mag_frd_uT[k] if (mag_frd_uT is not None and has_mag[k]) else None
            if s.initialised and s.last_t is not None and tk - s.last_t > p.max_gap_s:
                self.reset(keep_drift=True)
                s = self.state
                restarted[k] = True
            if not s.initialised:
                self._initialise(tk, f, m)
                s = self.state
                initializing[k] = True
            else:
                dt = tk - (s.last_t if s.last_t is not None else tk)
                s.last_t = tk
                self._predict(dt, w_raw)
                self._detect_rest(tk, dt, w_raw, f)
                accel_disturbed[k] = self._accel(dt, f)
                if s.at_rest:
                    self._update(H_REST, w_raw - s.bias, p.gyr_noise_rad_s**2 * EYE3)  # the gyro reads its bias
                if m is not None:
                    mag_used[k] = self._mag_update(tk, m)
            j = euler_jacobian(s.q)
            out_q[k] = s.q
            out_cov[k] = j @ s.p[:3, :3] @ j.T
            out_bias[k] = s.bias
            out_bsig[k] = np.sqrt(np.maximum(np.diag(s.p)[3:], 0.0))
            if not (np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.p))):
                self.reset(keep_drift=False)
                restarted[k] = True
        return BatchOutput(
            rpy_rad=quat_to_euler(out_q),
            var_rad2=np.stack([out_cov[:, 0, 0], out_cov[:, 1, 1], out_cov[:, 2, 2]], axis=1),
            bias_rad_s=out_bias,
            bias_sigma_rad_s=out_bsig,
            initializing=initializing,
            restarted=restarted,
            accel_disturbed=accel_disturbed,
            mag_used=mag_used,
            q=np.where(out_q[:, :1] < 0.0, -out_q, out_q),
            cov_rad2=out_cov,
            at_rest=self.state.at_rest,
            mag_disturbed=self.state.mag_disturbed,
        )

    def _mag_update(self, t: float, m: FloatArray) -> bool:
        """Heading from the field, yaw only; returns whether the field was used."""
        p, s = self.params, self.state
        mn = _dcm(s.q) @ m
        norm = math.sqrt(float(mn @ mn))
        horiz = math.hypot(mn[0], mn[1])
        dip = math.atan2(mn[2], horiz)
        dt_mag = t - s.mag_last_t if s.mag_last_t is not None else 0.02
        s.mag_last_t = t
        if s.mag_ref_n == 0 and self.mag_ref_norm_uT:
            s.mag_ref_norm, s.mag_ref_dip, s.mag_ref_n = self.mag_ref_norm_uT, dip, 1
        if s.mag_ref_n < 50:
            # learn the reference from the first samples (the dip needs the tilt, which we have)
            s.mag_ref_n += 1
            if not self.mag_ref_norm_uT:
                s.mag_ref_norm += (norm - s.mag_ref_norm) / s.mag_ref_n
            s.mag_ref_dip += (dip - s.mag_ref_dip) / s.mag_ref_n
        disturbed = abs(norm - s.mag_ref_norm) > p.mag_norm_limit * s.mag_ref_norm or abs(dip - s.mag_ref_dip) > p.mag_dip_limit_rad
        if disturbed:
            # a new field that stays steady long enough becomes the reference
            steady = s.mag_cand_since is not None and abs(norm - s.mag_cand_norm) < 0.5 * p.mag_norm_limit * s.mag_cand_norm and abs(dip - s.mag_cand_dip) < 0.5 * p.mag_dip_limit_rad
            if not steady:
                s.mag_cand_norm, s.mag_cand_dip, s.mag_cand_since = norm, dip, t
            elif s.mag_cand_since is not None and t - s.mag_cand_since > p.mag_new_field_s:
                s.mag_ref_norm, s.mag_ref_dip = s.mag_cand_norm, s.mag_cand_dip
                s.mag_cand_since = None
                disturbed = False
        else:
            s.mag_cand_since = None
        s.mag_disturbed = disturbed
        if disturbed or horiz < 1e-6:
            return False
        y = np.array([-math.atan2(mn[1], mn[0])])  # heading of the field in NED is -δθ_z
        white = 2.0 * p.mag_tau_s / max(dt_mag, 1e-3)
        r_white = (p.mag_noise_uT / horiz) ** 2
        h2 = horiz * horiz
        h = np.array([[-mn[0] * mn[2] / h2, -mn[1] * mn[2] / h2, 1.0, 0.0, 0.0, 0.0]])
        r = r_white + p.mag_heading_sys_rad**2 * white
        if not s.yaw_known:
            # first heading: take it as it is, with the variance of one measurement
            s.q = _quat_mul(_quat_exp(np.array([0.0, 0.0, float(y[0])])), s.q)
            s.p[2, :] = 0.0
            s.p[:, 2] = 0.0
            s.p[2, 2] = r / white
            s.yaw_known = True
            return True
        # heading of the field depends on the tilt too: dψ = δθ_z - (m_N δθ_x + m_E δθ_y) m_D / h²;
        # that enters S (tilt uncertainty makes the heading less certain), but the gain on tilt
        # is frozen: a field never tilts roll and pitch
        self._update(h, y, np.array([[r]]), frozen=slice(0, 2))
        return True
