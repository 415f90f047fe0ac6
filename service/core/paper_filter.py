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
    x = x⁻ + K (z - H x⁻)                    (roll and yaw innovations wrapped to (-π, π])
    P = (I - KH) P⁻ (I - KH)ᵀ + K R Kᵀ       (Joseph form)

and we run the recursion that way: the same numbers as the 6×6 matrices, without the zeros.
The measurements and the recursion are compiled with numba (``paper_kernel``, their only
implementation); this module holds the settings and the state.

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
from service.core.batch_kernel import N_ROW, BatchEstimator, WireResult
from service.core.params import SensorParams

FloatArray = NDArray[np.float64]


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


@dataclass(slots=True)
class PaperFilterState:
    """Snapshot of the three 2-state filters: the vector ``x`` laid out as ``paper_kernel``
    documents it, the magnetic references ``ref`` (field strength µT, dip rad; NaN: not
    yet), also as ``mag_ref_norm`` and ``mag_ref_dip`` (None: not yet), and the last batch's
    ``status`` (at rest, magnetic disturbance; ``paper_kernel.run_device``)."""

    x: FloatArray = field(default_factory=lambda: _fresh_vector())
    ref: FloatArray = field(default_factory=lambda: np.full(2, np.nan))
    status: FloatArray = field(default_factory=lambda: np.zeros(2))

    @property
    def angle(self) -> FloatArray:
        """(roll, pitch, yaw), rad."""
        return self.x[kernel.ANGLE : kernel.ANGLE + 3]

    @property
    def drift(self) -> FloatArray:
        """Gyro drifts, rad/s, FRD."""
        return self.x[kernel.DRIFT : kernel.DRIFT + 3]

    @property
    def mag_ref_norm(self) -> float | None:
        return None if math.isnan(self.ref[0]) else float(self.ref[0])

    @mag_ref_norm.setter
    def mag_ref_norm(self, value: float | None) -> None:
        self.ref[0] = math.nan if value is None else value

    @property
    def mag_ref_dip(self) -> float | None:
        return None if math.isnan(self.ref[1]) else float(self.ref[1])


def _fresh_vector() -> FloatArray:
    x = np.zeros(kernel.N_STATE)
    kernel.reset(x, False)  # the one place that says what a fresh state holds
    return x


class PaperFilter(BatchEstimator):
    """The paper's filter over whole batches; see the module docstring for the equations."""

    name = "paper"

    __slots__ = ("_mpar", "_par", "params", "state")

    def __init__(self, params: PaperFilterParams | None = None) -> None:
        self.params = params or PaperFilterParams()
        self.state = PaperFilterState()
        p = self.params  # read once, here
        self._par = np.array([p.gyr_noise_rad_s, p.bias_random_walk_rad_s2, p.bias_prior_rad_s, p.init_window_s, p.rest_gyro_std_rad_s, p.max_gap_s, p.acc_bias_m_s2])
        self._mpar = np.array([p.acc_noise_m_s2, p.mag_noise_uT, p.accel_disturbance_m_s2, p.mag_norm_limit, p.mag_dip_limit_rad, p.earth_field_min_uT, p.earth_field_max_uT])

    def forget_mag_reference(self, heading: bool) -> None:
        """The field the device reports changed (a new calibration, or none any more): the dip
        of the disturbance detector is learned afresh from the next batch (its strength is the
        calibration's, ``mag_ref_norm``, or learned too), and with ``heading`` the next field's
        yaw is taken as it is, as at the start (eq. 11), and the yaw drift's variance reopens to
        its prior (the drift learned from the old yaw is as wrong)."""
        self.state.ref[1] = math.nan
        if heading:
            x = self.state.x
            x[kernel.YAW_INIT] = 0.0
            x[kernel.P11 + 2] = max(x[kernel.P11 + 2], self.params.bias_prior_rad_s**2)

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the drift estimate and its variance."""
        kernel.reset(self.state.x, keep_drift)

    def run_device(self, t_s: FloatArray, acc_m_s2: FloatArray, gyr_rad_s: FloatArray, mag_uT: FloatArray | None, frame_m: FloatArray, cal: FloatArray, calibrated: bool) -> FloatArray:
        """One batch in the device's axes, the service's entry (same contract as ``Mekf.run_device``):
        the frame (``frame_m``, FRD from device) and the calibration (``cal``: hard-iron row,
        then soft-iron rows) applied, the measurements, the filter, and the ``batch_kernel``
        rows; one compiled call (``process`` is the same call in FRD, uncalibrated)."""
        rows = np.zeros((len(t_s), N_ROW))
        mag = mag_uT if mag_uT is not None else acc_m_s2
        kernel.run_device(self._par, self._mpar, self.state.x, self.state.ref, frame_m, cal, calibrated, t_s, acc_m_s2, gyr_rad_s, mag, mag_uT is not None, rows, self.state.status)
        return rows

    def run_wire(
        self,
        buf: NDArray[np.uint8],
        cal: FloatArray,
        calibrated: bool,
        frame: int,
        has_last: bool,
        last_seq: int,
        last_t: float,
        thr: FloatArray,
        align: FloatArray,
        summary: FloatArray,
        last: FloatArray,
        out: NDArray[np.uint8],
    ) -> WireResult:
        """``paper_kernel.run_wire``: RawBatch bytes to AttitudeBatch arrays, one compiled call."""
        s = self.state
        return kernel.run_wire(self._par, self._mpar, s.x, s.ref, cal, calibrated, frame, buf, has_last, last_seq, last_t, thr, align, summary, last, out, s.status)  # type: ignore[no-any-return]

    @property
    def last_mag_uT(self) -> FloatArray:
        return self.state.x[kernel.LAST_MAG : kernel.LAST_MAG + 3]

    @property
    def at_rest(self) -> bool:
        return bool(self.state.status[0])

    @property
    def mag_disturbed(self) -> bool:
        return bool(self.state.status[1])
