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
The recursion is compiled with numba (``paper_kernel``, its only implementation); this module
prepares the measurements for a whole batch at once and holds the settings and the state.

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

from service.core import paper_kernel as kernel
from service.core.batch_kernel import N_ROW, ROW_ACCD, ROW_BIAS, ROW_BSIG, ROW_COV, ROW_INIT, ROW_MAGU, ROW_Q, ROW_RESTART, ROW_RPY
from service.core.measurements import heading_and_horizontal, tilt_from_accel, tilt_sigma_rad
from service.core.params import SensorParams
from service.core.rotations import euler_to_quat

FloatArray = NDArray[np.float64]
GRAVITY_M_S2 = 9.80665


@dataclass
class PaperFilterParams(SensorParams):
    """Settings of the paper's filter (the sensor noise and limits: ``SensorParams``).

    Attributes:
        bias_prior_rad_s: 1-σ of the gyro drift before any estimate, rad/s.
        bias_random_walk_rad_s2: drift random walk, rad/s per √s.
        init_window_s: duration of the initial stationary drift estimate, s.
        rest_gyro_std_rad_s: max per-axis gyro std over the window to count as at rest, rad/s.
        accel_disturbance_m_s2: | |f| - g | above which accelerometer angles are not used, m/s².
    """

    bias_prior_rad_s: float = math.radians(1.0)
    bias_random_walk_rad_s2: float = 1e-4
    init_window_s: float = 0.5
    rest_gyro_std_rad_s: float = 0.02
    accel_disturbance_m_s2: float = 1.0


@dataclass
class PaperFilterState:
    """Snapshot of the three 2-state filters: the vector ``x`` laid out as ``paper_kernel``
    documents it, and the magnetic references (field strength µT, dip rad; None: not yet)."""

    x: FloatArray = field(default_factory=lambda: _fresh_vector())
    mag_ref_norm: float | None = None
    mag_ref_dip: float | None = None

    @property
    def angle(self) -> FloatArray:
        """(roll, pitch, yaw), rad."""
        return self.x[kernel.ANGLE : kernel.ANGLE + 3]

    @property
    def drift(self) -> FloatArray:
        """Gyro drifts, rad/s, FRD."""
        return self.x[kernel.DRIFT : kernel.DRIFT + 3]


def _fresh_vector() -> FloatArray:
    x = np.zeros(kernel.N_STATE)
    x[kernel.LAST_T] = math.nan
    return x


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


class PaperFilter:
    """The paper's filter over whole batches; see the module docstring for the equations."""

    name = "paper"

    def __init__(self, params: PaperFilterParams | None = None) -> None:
        self.params = params or PaperFilterParams()
        self.state = PaperFilterState()
        self.mag_disturbed = False
        self.at_rest = False

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the drift estimate and its variance."""
        kernel.reset(self.state.x, keep_drift)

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
            yaw_m, x_h, y_h = heading_and_horizontal(mag, roll_m, pitch_m)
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
        flags = np.zeros((n, 2), dtype=np.bool_)
        par = np.array([p.gyr_noise_rad_s, p.bias_random_walk_rad_s2, p.bias_prior_rad_s, p.init_window_s, p.rest_gyro_std_rad_s, p.max_gap_s])
        kernel.run_batch(
            par,
            self.state.x,
            np.ascontiguousarray(t_s, dtype=np.float64),
            np.ascontiguousarray(gyr_frd_rad_s, dtype=np.float64),
            roll_m,
            pitch_m,
            np.ascontiguousarray(yaw_m, dtype=np.float64),
            np.ascontiguousarray(var_tilt[0], dtype=np.float64),
            np.ascontiguousarray(var_tilt[1], dtype=np.float64),
            np.ascontiguousarray(var_yaw_m, dtype=np.float64),
            disturbed,
            use_mag,
            out_rpy,
            out_var,
            out_bias,
            out_bvar,
            flags,
        )
        initializing, restarted = flags[:, 0].copy(), flags[:, 1].copy()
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

    def run_device(self, t_s: FloatArray, acc_m_s2: FloatArray, gyr_rad_s: FloatArray, mag_uT: FloatArray | None, frame_m: FloatArray, cal: FloatArray, calibrated: bool) -> FloatArray:
        """One batch in the device's axes, the service's entry (same contract as ``Mekf.run_device``):
        the frame (``frame_m``, FRD from device) and the calibration (``cal``: hard-iron row,
        then soft-iron rows) applied, ``process``, and the ``batch_kernel`` rows."""
        acc_frd = acc_m_s2 @ frame_m.T
        gyr_frd = gyr_rad_s @ frame_m.T
        mag_frd = None
        if mag_uT is not None:
            mag_frd = ((mag_uT - cal[0]) @ cal[1:].T if calibrated else mag_uT) @ frame_m.T
        out = self.process(t_s, acc_frd, gyr_frd, mag_frd)
        rows = np.zeros((len(t_s), N_ROW))
        rows[:, ROW_Q : ROW_Q + 4] = euler_to_quat(out.rpy_rad[:, 0], out.rpy_rad[:, 1], out.rpy_rad[:, 2])
        rows[:, ROW_RPY : ROW_RPY + 3] = out.rpy_rad
        for i in range(3):
            rows[:, ROW_COV + 4 * i] = out.var_rad2[:, i]  # the angle covariance is diagonal
        rows[:, ROW_BIAS : ROW_BIAS + 3] = out.bias_rad_s
        rows[:, ROW_BSIG : ROW_BSIG + 3] = out.bias_sigma_rad_s
        rows[:, ROW_INIT] = out.initializing
        rows[:, ROW_RESTART] = out.restarted
        rows[:, ROW_ACCD] = out.accel_disturbed
        rows[:, ROW_MAGU] = out.mag_used
        # at rest: every rate explained by the drift, and no acceleration disturbance
        self.at_rest = bool(np.all(np.linalg.norm(gyr_frd - out.bias_rad_s, axis=1) < self.params.rest_gyro_std_rad_s) and not out.accel_disturbed.any())
        return rows
