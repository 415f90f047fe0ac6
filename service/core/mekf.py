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
    accelerometer  z = f / |f|,  h = Cᵀ (0, 0, -1),  H = [Cᵀ [e]×, 0],  e = (0, 0, -1)
    magnetometer   heading of C m in NED: z = -atan2(m_n,E, m_n,N) is δθ_z: H = [0 0 1 | 0 0 0]
                 (yaw only: a disturbed field can never tilt roll and pitch)
    at rest      z = ω (the raw gyro): H = [0, I]   (tightens the bias)
    update       K = P Hᵀ (H P Hᵀ + R)⁻¹, x = K y, P = (I-KH) P (I-KH)ᵀ + K R Kᵀ (Joseph)
    reset        q ← exp(δθ) ⊗ q, b ← b + δb

Noise by evidence, not by fixed thresholds alone:
- Linear acceleration is coloured noise. Its variance is tracked from the innovation
  ``|f - Cᵀ(0,0,-g)|²`` (fast attack, slow release), and a coloured noise of variance σ² and
  correlation time τ is equivalent to a white noise of per-sample variance ``σ² · 2τ/dt``;
  that is the R the accelerometer gets. A tap raises R at once; a still device gets σ_a² back.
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
from service.core.rotations import euler_to_quat

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665


@dataclass
class MekfParams:
    """Settings of the ``mekf`` estimator (1-σ values)."""

    acc_noise_m_s2: float = 0.02
    gyr_noise_rad_s: float = 0.005
    mag_noise_uT: float = 0.5
    gyr_scale_error: float = 0.01
    bias_prior_rad_s: float = math.radians(1.0)
    bias_random_walk_rad_s2: float = 2e-4
    acc_tau_s: float = 0.5
    acc_lp_tau_s: float = 0.0
    acc_lp_velocity_m_s: float = 0.3
    acc_release_s: float = 1.0
    mag_heading_sys_rad: float = math.radians(1.0)
    mag_tau_s: float = 2.0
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
    """Snapshot of the filter."""

    q: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    bias: FloatArray = field(default_factory=lambda: np.zeros(3))
    p: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))
    initialised: bool = False
    last_t: float | None = None
    acc_var: float = 0.0
    gyr_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    acc_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    rest_since: float | None = None
    mag_ref_norm: float = 0.0
    mag_ref_dip: float = 0.0
    mag_ref_n: int = 0
    mag_cand_norm: float = 0.0
    mag_cand_dip: float = 0.0
    mag_cand_since: float | None = None
    mag_last_t: float | None = None
    acc_lp_n: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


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
    return np.array(
        [
            [cy / cp, sy / cp, 0.0],
            [-sy, cy, 0.0],
            [cy * sp / cp, sy * sp / cp, 1.0],
        ]
    )


class Mekf:
    """Error-state Kalman filter on the quaternion; see the module docstring."""

    name = "mekf"

    def __init__(self, params: MekfParams | None = None, mag_ref_norm_uT: float | None = None) -> None:
        self.params = params or MekfParams()
        self.state = MekfState()
        self._fixed_ref = mag_ref_norm_uT

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the bias estimate and its variance."""
        old = self.state
        self.state = MekfState()
        if keep_drift and old.initialised:
            self.state.bias = old.bias.copy()
            self.state.p[3:, 3:] = old.p[3:, 3:]
            self._keep_bias = True
        self.state.mag_ref_norm, self.state.mag_ref_dip, self.state.mag_ref_n = old.mag_ref_norm, old.mag_ref_dip, old.mag_ref_n

    # ------------------------------------------------------------------------------
    def _initialise(self, t: float, f: FloatArray, m: FloatArray | None) -> None:
        p, s = self.params, self.state
        roll, pitch = tilt_from_accel(f[None, :])
        yaw = 0.0
        var_yaw = math.pi**2
        if m is not None:
            yaw = float(heading_from_mag(m[None, :], roll, pitch)[0])
            var_yaw = p.mag_heading_sys_rad**2 * 4.0 + (p.mag_noise_uT / 20.0) ** 2
        s.q = euler_to_quat(roll, pitch, np.array([yaw]))[0]
        var_tilt = (p.acc_noise_m_s2**2 + 0.25) / GRAVITY_M_S2**2  # one sample, allowing 0.5 m/s² of motion
        e = np.linalg.inv(euler_jacobian(s.q))
        keep = getattr(self, "_keep_bias", False)
        pbb = s.p[3:, 3:].copy()
        s.p = np.zeros((6, 6))
        s.p[:3, :3] = e @ np.diag([var_tilt, var_tilt, var_yaw]) @ e.T
        s.p[3:, 3:] = pbb if keep else np.eye(3) * p.bias_prior_rad_s**2
        self._keep_bias = False
        s.acc_var = 0.25
        s.acc_lp = f.copy()
        s.gyr_lp = np.zeros(3)
        s.initialised = True
        s.last_t = t
        self._yaw_known = m is not None

    def _update(self, h: FloatArray, y: FloatArray, r: FloatArray, frozen: slice | None = None) -> FloatArray:
        """Kalman update; states in ``frozen`` get zero gain (a Schmidt "consider" update:
        their uncertainty is accounted for in S, but this measurement never moves them)."""
        s = self.state
        ph = s.p @ h.T  # P Hᵀ
        sk = h @ ph + r  # S = H P Hᵀ + R
        k = np.linalg.solve(sk, ph.T).T  # K = P Hᵀ S⁻¹
        if frozen is not None:
            k[frozen] = 0.0  # the Joseph form below stays exact for any gain
        dx = k @ y  # δx = K y
        ikh = np.eye(6) - k @ h
        s.p = ikh @ s.p @ ikh.T + k @ r @ k.T  # P = (I-KH) P (I-KH)ᵀ + K R Kᵀ
        s.q = _quat_mul(_quat_exp(dx[:3]), s.q)  # reset: q ← exp(δθ) ⊗ q
        s.q /= math.sqrt(float(s.q @ s.q))
        s.bias = s.bias + dx[3:]
        return dx[:3]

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
        out_rpy = np.empty((n, 3))
        out_cov = np.empty((n, 3, 3))
        out_bias = np.empty((n, 3))
        out_bsig = np.empty((n, 3))
        initializing = np.zeros(n, dtype=bool)
        restarted = np.zeros(n, dtype=bool)
        disturbed_acc = np.zeros(n, dtype=bool)
        mag_used = np.zeros(n, dtype=bool)
        self.mag_disturbed = getattr(self, "mag_disturbed", False)
        self.at_rest = getattr(self, "at_rest", False)
        has_mag = np.zeros(n, dtype=bool) if mag_frd_uT is None else np.all(np.isfinite(mag_frd_uT), axis=1)
        g2 = GRAVITY_M_S2**2
        q_b2 = p.bias_random_walk_rad_s2**2
        eye3 = np.eye(3)
        for k in range(n):
            s = self.state
            tk = float(t_s[k])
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
                dt = tk - float(s.last_t if s.last_t is not None else tk)
                s.last_t = tk
                # ---- prediction
                w = w_raw - s.bias
                c = _dcm(s.q)
                s.q = _quat_mul(s.q, _quat_exp(w * dt))
                s.q /= math.sqrt(float(s.q @ s.q))
                wn = math.sqrt(float(w @ w))
                q_th = p.gyr_noise_rad_s**2 * dt * dt + (p.gyr_scale_error * wn * dt) ** 2
                pp = s.p
                cdt = c * dt
                # F P Fᵀ with F = [[I, -C dt], [0, I]], written out by blocks
                a = pp[:3, :3] - cdt @ pp[3:, :3] - pp[:3, 3:] @ cdt.T + cdt @ pp[3:, 3:] @ cdt.T
                bblk = pp[:3, 3:] - cdt @ pp[3:, 3:]
                pp[:3, :3] = a + q_th * eye3
                pp[:3, 3:] = bblk
                pp[3:, :3] = bblk.T
                pp[3:, 3:] += q_b2 * dt * eye3

                # ---- rest detection (low-pass deviations over rest_tau_s)
                alpha = min(dt / p.rest_tau_s, 1.0)
                s.gyr_lp += alpha * (w_raw - s.gyr_lp)
                s.acc_lp += alpha * (f - s.acc_lp)
                # still: the gyro is steady *and* its mean is explained by the bias (a slow, smooth
                # rotation is steady too, but its mean exceeds the bias uncertainty)
                bias_sigma = math.sqrt(max(float(np.max(np.diag(s.p)[3:])), 0.0))
                steady = float(np.max(np.abs(w_raw - s.gyr_lp))) < p.rest_gyr_rad_s and float(np.max(np.abs(f - s.acc_lp))) < p.rest_acc_m_s2
                still = steady and float(np.max(np.abs(s.gyr_lp - s.bias))) < p.rest_rate_rad_s + 3.0 * bias_sigma
                if still:
                    if s.rest_since is None:
                        s.rest_since = tk
                else:
                    s.rest_since = None
                self.at_rest = s.rest_since is not None and tk - s.rest_since >= p.rest_min_s

                # ---- accelerometer: gravity direction, R from the evidence
                c = _dcm(s.q)
                g_pred = -c[2, :]  # Cᵀ (0, 0, -1): the expected unit specific force
                fn = math.sqrt(float(f @ f))
                resid = f - GRAVITY_M_S2 * g_pred
                e2 = float(resid @ resid)
                release = math.exp(-dt / p.acc_release_s)
                s.acc_var = max(e2, s.acc_var * release + (1 - release) * e2)
                lin_var = max(s.acc_var - p.acc_noise_m_s2**2, 0.0)
                if self.at_rest:
                    lin_var = 0.0
                r_acc = (p.acc_noise_m_s2**2 + lin_var * (2.0 * p.acc_tau_s / max(dt, 1e-4))) / g2
                disturbed_acc[k] = lin_var > 0.25  # > 0.5 m/s² of linear acceleration
                if p.acc_lp_tau_s > 0.0:
                    # gravity from the low-passed specific force in NED: linear acceleration of a
                    # device whose velocity stays bounded averages out (VQF's idea), the tilt does not
                    s.acc_lp_n += min(dt / p.acc_lp_tau_s, 1.0) * (c @ f - s.acc_lp_n)
                    ln = math.sqrt(float(s.acc_lp_n @ s.acc_lp_n))
                    if ln > 1e-3:
                        h = np.zeros((3, 6))
                        h[:, :3] = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # [e]×, e = (0,0,-1)
                        # what survives the low-pass: white sensor noise (×dt/2τ) and a share of the
                        # linear-acceleration variance seen in the evidence (acc_lp_share²)
                        # linear-acceleration variance seen in the evidence, bounded by what a device whose
                        # velocity stays within acc_lp_velocity_m_s can leave after a low-pass of τ
                        lp_lin = min(lin_var, (p.acc_lp_velocity_m_s / p.acc_lp_tau_s) ** 2)
                        lp_var = p.acc_noise_m_s2**2 * dt / (2.0 * p.acc_lp_tau_s) + lp_lin
                        r_lp = lp_var / g2 * (2.0 * p.acc_lp_tau_s / max(dt, 1e-4))
                        dth = self._update(h, s.acc_lp_n / ln - np.array([0.0, 0.0, -1.0]), r_lp * eye3)
                        s.acc_lp_n = _dcm(_quat_exp(dth)) @ s.acc_lp_n
                elif fn > 1e-3:
                    z = f / fn
                    h = np.zeros((3, 6))
                    h[:, :3] = c.T @ np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # Cᵀ [e]×, e = (0,0,-1)
                    self._update(h, z - g_pred, r_acc * eye3)

                # ---- rest: the gyro reads its bias
                if self.at_rest:
                    h = np.zeros((3, 6))
                    h[:, 3:] = eye3
                    self._update(h, w_raw - s.bias, (p.gyr_noise_rad_s**2) * eye3)

            # ---- magnetometer: heading only
            if m is not None and s.initialised and not initializing[k]:
                mag_used[k] = self._mag_update(tk, m)

            c_rpy = self._euler_cov()
            q = s.q
            w, x, y, z = q
            out_rpy[k, 0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
            out_rpy[k, 1] = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
            out_rpy[k, 2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            out_cov[k] = c_rpy
            out_bias[k] = s.bias
            out_bsig[k] = np.sqrt(np.maximum(np.diag(s.p)[3:], 0.0))
            if not (np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.p))):
                self.reset(keep_drift=False)
                restarted[k] = True
        self.last_cov = out_cov
        return BatchOutput(
            rpy_rad=out_rpy,
            var_rad2=np.stack([out_cov[:, 0, 0], out_cov[:, 1, 1], out_cov[:, 2, 2]], axis=1),
            bias_rad_s=out_bias,
            bias_sigma_rad_s=out_bsig,
            initializing=initializing,
            restarted=restarted,
            accel_disturbed=disturbed_acc,
            mag_used=mag_used,
        )

    def _euler_cov(self) -> FloatArray:
        j = euler_jacobian(self.state.q)
        return j @ self.state.p[:3, :3] @ j.T

    def _mag_update(self, t: float, m: FloatArray) -> bool:
        p, s = self.params, self.state
        c = _dcm(s.q)
        mn = c @ m
        norm = math.sqrt(float(mn @ mn))
        horiz = math.hypot(mn[0], mn[1])
        dip = math.atan2(mn[2], horiz)
        dt_mag = t - s.mag_last_t if s.mag_last_t is not None else 0.02
        s.mag_last_t = t
        if s.mag_ref_n == 0 and self._fixed_ref:
            s.mag_ref_norm, s.mag_ref_dip, s.mag_ref_n = self._fixed_ref, dip, 1
        if s.mag_ref_n < 50:
            # learn the reference from the first samples (the dip needs the tilt, which we have)
            s.mag_ref_n += 1
            s.mag_ref_norm += (norm - s.mag_ref_norm) / s.mag_ref_n if not self._fixed_ref else 0.0
            s.mag_ref_dip += (dip - s.mag_ref_dip) / s.mag_ref_n
        disturbed = abs(norm - s.mag_ref_norm) > p.mag_norm_limit * s.mag_ref_norm or abs(dip - s.mag_ref_dip) > p.mag_dip_limit_rad
        if disturbed:
            # a new field that stays steady long enough becomes the reference
            steady = s.mag_cand_since is not None and abs(norm - s.mag_cand_norm) < p.mag_norm_limit * 0.5 * s.mag_cand_norm and abs(dip - s.mag_cand_dip) < p.mag_dip_limit_rad * 0.5
            if not steady:
                s.mag_cand_norm, s.mag_cand_dip, s.mag_cand_since = norm, dip, t
            elif t - s.mag_cand_since > p.mag_new_field_s:
                s.mag_ref_norm, s.mag_ref_dip = s.mag_cand_norm, s.mag_cand_dip
                s.mag_cand_since = None
                disturbed = False
        else:
            s.mag_cand_since = None
        self.mag_disturbed = disturbed
        if disturbed or horiz < 1e-6:
            return False
        y = np.array([-math.atan2(mn[1], mn[0])])
        r = (p.mag_noise_uT / horiz) ** 2 + p.mag_heading_sys_rad**2 * (2.0 * p.mag_tau_s / max(dt_mag, 1e-3))
        h = np.zeros((1, 6))
        h[0, 2] = 1.0
        if not getattr(self, "_yaw_known", True):
            # first heading: take it as it is
            s.q = _quat_mul(_quat_exp(np.array([0.0, 0.0, float(y[0])])), s.q)
            s.p[2, :] = 0.0
            s.p[:, 2] = 0.0
            s.p[2, 2] = float(r) / (2.0 * p.mag_tau_s / max(dt_mag, 1e-3))
            self._yaw_known = True
            return True
        self._update(h, y, np.array([[r]]), frozen=slice(0, 2))  # never tilt roll/pitch from the field
        return True
