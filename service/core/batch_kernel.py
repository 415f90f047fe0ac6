"""What every estimator's batch leaves behind, in one array, and the compiled steps around it.

Per batch: the estimator's ``run_device`` (``mekf_kernel`` or ``paper_kernel``) fills
``rows``, then ``finish_rows`` (alignment thresholds per row and a summary) and
``batch_status``. The service's hot path does it all, from the RawBatch bytes to the
AttitudeBatch arrays, in one compiled call (``run_wire``, with ``wire_kernel.open_batch`` and
``close_batch``); the full path (any other batch) calls the same kernels after ``check_batch``.

``rows`` (float64, N × N_ROW), per input sample:
    ROW_Q (4)      quaternion w, x, y, z, ned_from_body (FRD), w ≥ 0
    ROW_RPY (3)    roll, pitch, yaw, rad
    ROW_COV (9)    covariance of (roll, pitch, yaw), rad², row-major
    ROW_BIAS (3)   gyro bias, rad/s, FRD;  ROW_BSIG (3) its 1-σ
    ROW_INIT, ROW_RESTART, ROW_ACCD, ROW_MAGU   flags as 0/1: initializing, restarted
                   (gap or numerical failure), accel_disturbed, mag_used
    ROW_OK, ROW_GUARD   set by ``finish_rows``: the thresholds hold; |pitch| beyond the guard
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from schemas.limits import SAMPLE_LIMITS

FloatArray = NDArray[np.float64]
# what an estimator's ``run_wire`` returns: (code, seq, status, count of AttitudeBatch array
# bytes written, first t, last t, samples); see ``mekf_kernel.run_wire``
WireResult = tuple[int, int, int, int, float, float, int]

ROW_Q, ROW_RPY, ROW_COV, ROW_BIAS, ROW_BSIG = 0, 4, 7, 16, 19
ROW_INIT, ROW_RESTART, ROW_ACCD, ROW_MAGU, ROW_OK, ROW_GUARD = 22, 23, 24, 25, 26, 27
N_ROW = 28
_ACC_LIMIT, _GYR_LIMIT, _MAG_LIMIT = (SAMPLE_LIMITS[k][0] for k in ("acc", "gyr", "mag"))  # constants to numba
# summary of a batch (float64[N_SUMMARY]); indices are -1 when there is none
# SUM_BIAS_IN, SUM_BSIG_IN (3 each): the last row's gyro bias and its 1-σ in the input frame
SUM_FIRST_OK, SUM_LAST_OK, SUM_LAST_RESTART, SUM_ANY_ACCD, SUM_ANY_MAGU, SUM_BIAS_IN, SUM_BSIG_IN = 0, 1, 2, 3, 4, 5, 8
N_SUMMARY = 11
# thresholds (float64[N_THR]), radians and rad/s
THR_RP, THR_YAW, THR_BIAS, THR_GUARD, THR_PUBLISH = range(5)  # THR_PUBLISH: the published rows' period, s (0: every row)
N_THR = 4
YAW_UNKNOWN_VAR_RAD2 = math.pi**2 / 3.0  # variance of an angle uniform over ±π
# ``run_device`` arguments for input that is already FRD and calibrated (the offline ``process``)
IDENTITY_FRAME = np.eye(3)
NO_CALIBRATION = np.vstack([np.zeros(3), np.eye(3)])


@dataclass
class BatchOutput:
    """Per-sample results of one batch (``process``); angles in (roll, pitch, yaw) order.

    Attributes:
        rpy_rad: (N, 3). var_rad2: (N, 3) diagonal of the angle covariance. bias_rad_s,
        bias_sigma_rad_s: (N, 3), FRD. initializing, restarted, accel_disturbed, mag_used:
        (N,) bool. q: (N, 4) ned_from_body, w ≥ 0. cov_rad2: (N, 3, 3) covariance of
        (roll, pitch, yaw). at_rest, mag_disturbed: the state at the batch's end.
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


def output_from_rows(rows: FloatArray, at_rest: bool, mag_disturbed: bool) -> BatchOutput:
    """The ``rows`` of a ``run_device`` call as a BatchOutput (views and copies, no numerics)."""
    cov = rows[:, ROW_COV : ROW_COV + 9].reshape(-1, 3, 3).copy()
    return BatchOutput(
        rpy_rad=rows[:, ROW_RPY : ROW_RPY + 3].copy(),
        var_rad2=np.diagonal(cov, axis1=1, axis2=2).copy(),
        bias_rad_s=rows[:, ROW_BIAS : ROW_BIAS + 3].copy(),
        bias_sigma_rad_s=rows[:, ROW_BSIG : ROW_BSIG + 3].copy(),
        initializing=rows[:, ROW_INIT] != 0.0,
        restarted=rows[:, ROW_RESTART] != 0.0,
        accel_disturbed=rows[:, ROW_ACCD] != 0.0,
        mag_used=rows[:, ROW_MAGU] != 0.0,
        q=rows[:, ROW_Q : ROW_Q + 4].copy(),
        cov_rad2=cov,
        at_rest=at_rest,
        mag_disturbed=mag_disturbed,
    )


class BatchEstimator:
    """What both estimators share: ``process`` (offline, FRD in) is ``run_device`` with the
    identity frame and no calibration, shaped as a BatchOutput. Subclasses provide
    ``run_device`` and keep ``at_rest`` and ``mag_disturbed`` current."""

    __slots__ = ()  # the estimators have slots: one per device, no attribute dict each

    @property
    def at_rest(self) -> bool:
        """At rest at the end of the last batch."""
        raise NotImplementedError

    @property
    def mag_disturbed(self) -> bool:
        """The field was disturbed in the last batch that carried a magnetometer."""
        raise NotImplementedError

    @property
    def last_mag_uT(self) -> FloatArray:
        """The device's last magnetometer sample as ``to_frd`` keeps it (raw µT, its axes; NaN: none)."""
        raise NotImplementedError

    def forget_mag_reference(self, heading: bool) -> None:
        """The field the device reports changed (its calibration): learn the disturbance
        reference afresh; ``heading``: the heading read through the old field too."""
        raise NotImplementedError

    @staticmethod
    def upgrade_snapshot(estimator: dict[str, Any]) -> dict[str, Any]:
        """A handover snapshot's estimator arrays from an aligner of an earlier state layout, in
        this one's (``Device.resume`` judges the shapes after it); as it is unless an estimator
        knows an earlier layout of its own."""
        return estimator

    def run_device(self, t_s: FloatArray, acc_m_s2: FloatArray, gyr_rad_s: FloatArray, mag_uT: FloatArray | None, frame_m: FloatArray, cal: FloatArray, calibrated: bool) -> FloatArray:
        raise NotImplementedError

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
        raise NotImplementedError

    def process(self, t_s: FloatArray, acc_frd_m_s2: FloatArray, gyr_frd_rad_s: FloatArray, mag_frd_uT: FloatArray | None) -> BatchOutput:
        """Run the filter over one batch.

        Args:
            t_s: sample times, s, shape (N,), strictly increasing and after the previous batch.
            acc_frd_m_s2: specific force, m/s², FRD, (N, 3).
            gyr_frd_rad_s: angular rate, rad/s, FRD, (N, 3).
            mag_frd_uT: calibrated (or raw) field, µT, FRD, (N, 3), NaN rows where no new
                sample; or None when the batch carries no magnetometer.
        """
        mag = as_samples(mag_frd_uT) if mag_frd_uT is not None else None
        rows = self.run_device(as_samples(t_s), as_samples(acc_frd_m_s2), as_samples(gyr_frd_rad_s), mag, IDENTITY_FRAME, NO_CALIBRATION, False)
        return output_from_rows(rows, self.at_rest, self.mag_disturbed)


def new_mag_samples(mag_uT: FloatArray, last_mag_uT: FloatArray) -> FloatArray:
    """``mag_uT`` with the rows ``to_frd`` reads as no new sample set to NaN (nil rows, and rows
    that repeat the last sample, ``last_mag_uT`` before the batch): what a calibration being
    collected takes. ``to_frd`` is the estimators' reading; this is the same rule in numpy."""
    present = np.flatnonzero(np.all(np.isfinite(mag_uT), axis=1))
    rows = mag_uT[present]
    before = np.vstack([last_mag_uT[None], rows[:-1]])
    out = np.full_like(mag_uT, np.nan)
    new = present[~np.all(rows == before, axis=1)]
    out[new] = mag_uT[new]
    return out


def as_samples(a: FloatArray) -> FloatArray:
    """float64, C order: the one array type the kernels are compiled for."""
    return np.ascontiguousarray(a, dtype=np.float64)


@njit(cache=True)
def check_batch(t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, mag: np.ndarray) -> bool:
    """True when every number is finite (a magnetometer row may be all NaN: no sample) and
    within ``schemas.limits.SAMPLE_LIMITS``, and the times increase strictly. False: the
    caller's full validation says what is wrong."""
    n = t.shape[0]
    for k in range(n):
        if not math.isfinite(t[k]):
            return False
        if k > 0 and not t[k] > t[k - 1]:
            return False
        nan_m = 0
        for i in range(3):
            if not (abs(acc[k, i]) <= _ACC_LIMIT and abs(gyr[k, i]) <= _GYR_LIMIT):  # False for NaN too
                return False
            if math.isnan(mag[k, i]):
                nan_m += 1
            elif not abs(mag[k, i]) <= _MAG_LIMIT:
                return False
        if nan_m != 0 and nan_m != 3:
            return False
    return True


@njit(cache=True)
def to_frd(
    frame_m: np.ndarray,
    cal: np.ndarray,
    calibrated: bool,
    acc: np.ndarray,
    gyr: np.ndarray,
    mag: np.ndarray,
    acc_o: np.ndarray,
    gyr_o: np.ndarray,
    mag_o: np.ndarray,
    has_mag: np.ndarray,
    last_mag: np.ndarray,
) -> None:
    """Device axes → FRD (``frame_m``, a signed permutation) and the magnetometer calibration
    (``cal`` rows: hard-iron offset µT, then the 3×3 soft-iron matrix) applied in device axes:
    ``mag_frd = M · S · (raw − V)``. A NaN row (no magnetometer sample) gives ``has_mag`` False
    and a zero row.

    So does a row equal in all three components to the device's last magnetometer sample
    (``last_mag``, raw µT in device axes, NaN: none; the estimator's state, kept from batch to
    batch and updated here): a sample-and-hold device repeats its last field in every row until
    the next (x-io's example data: new values at ≈8 Hz in 100 Hz rows; 29 % of the BROAD rows),
    and a repeat taken as a new sample is a field of the past read at a later attitude (a
    phone tumbling at up to 60 °/s, its field held at 10 Hz: total RMSE 0.83° against 0.33°
    with nil rows). A real magnetometer's noise makes an exact repeat of a new sample rare, and
    one taken for nil costs a sample."""
    n = acc.shape[0]
    md = np.empty(3)
    for k in range(n):
        has = math.isfinite(mag[k, 0]) and math.isfinite(mag[k, 1]) and math.isfinite(mag[k, 2])
        if has:
            if mag[k, 0] == last_mag[0] and mag[k, 1] == last_mag[1] and mag[k, 2] == last_mag[2]:
                has = False  # held, not new
            else:
                for i in range(3):
                    last_mag[i] = mag[k, i]
        has_mag[k] = has
        if has:
            if calibrated:
                for i in range(3):
                    md[i] = cal[1 + i, 0] * (mag[k, 0] - cal[0, 0]) + cal[1 + i, 1] * (mag[k, 1] - cal[0, 1]) + cal[1 + i, 2] * (mag[k, 2] - cal[0, 2])
            else:
                for i in range(3):
                    md[i] = mag[k, i]
        for i in range(3):
            a = 0.0
            g = 0.0
            m = 0.0
            for j in range(3):
                a += frame_m[i, j] * acc[k, j]
                g += frame_m[i, j] * gyr[k, j]
                if has:
                    m += frame_m[i, j] * md[j]
            acc_o[k, i] = a
            gyr_o[k, i] = g
            mag_o[k, i] = m


@njit(cache=True)
def finish_rows(rows: np.ndarray, thr: np.ndarray, use_yaw: bool, guard_on: bool, frame_m: np.ndarray, summary: np.ndarray) -> None:
    """Per row: the alignment thresholds (PROTOCOL.md; from the published covariance) and the
    pitch guard; then the batch summary, with the last bias back in the input frame
    (``frame_m`` is a signed permutation: the bias maps by ``Mᵀ``, its σ by ``|Mᵀ|``)."""
    last = rows[rows.shape[0] - 1]
    for i in range(3):
        b = 0.0
        sg = 0.0
        for j in range(3):
            b += frame_m[j, i] * last[ROW_BIAS + j]
            sg += abs(frame_m[j, i]) * last[ROW_BSIG + j]
        summary[SUM_BIAS_IN + i] = b
        summary[SUM_BSIG_IN + i] = sg
    summary[SUM_FIRST_OK] = -1.0
    summary[SUM_LAST_OK] = -1.0
    summary[SUM_LAST_RESTART] = -1.0
    summary[SUM_ANY_ACCD] = 0.0
    summary[SUM_ANY_MAGU] = 0.0
    for k in range(rows.shape[0]):
        r = rows[k]
        if not use_yaw:
            # no calibration: the field carries the device's unknown hard-iron offset (RawBatch
            # mag is uncalibrated by the protocol), often larger than the Earth's horizontal
            # field, so the heading it gives is not known; the published yaw variance says so
            # (an independent heading error uniform over ±180°; the estimators' own covariance
            # assumes a calibrated field)
            r[ROW_COV + 8] += YAW_UNKNOWN_VAR_RAD2
        ok = math.sqrt(max(r[ROW_COV], 0.0)) < thr[THR_RP] and math.sqrt(max(r[ROW_COV + 4], 0.0)) < thr[THR_RP]
        if use_yaw:
            ok = ok and math.sqrt(max(r[ROW_COV + 8], 0.0)) < thr[THR_YAW]
        ok = ok and max(max(r[ROW_BSIG], r[ROW_BSIG + 1]), r[ROW_BSIG + 2]) < thr[THR_BIAS] and r[ROW_INIT] == 0.0
        guard = guard_on and abs(r[ROW_RPY + 1]) > thr[THR_GUARD]
        ok = ok and not guard
        r[ROW_OK] = 1.0 if ok else 0.0
        r[ROW_GUARD] = 1.0 if guard else 0.0
        if ok:
            if summary[SUM_FIRST_OK] < 0:
                summary[SUM_FIRST_OK] = k
            summary[SUM_LAST_OK] = k
        if r[ROW_RESTART] != 0.0:
            summary[SUM_LAST_RESTART] = k
        if r[ROW_ACCD] != 0.0:
            summary[SUM_ANY_ACCD] = 1.0
        if r[ROW_MAGU] != 0.0:
            summary[SUM_ANY_MAGU] = 1.0


# the alignment state a device carries from batch to batch (float64[N_ALIGN]): the time of the
# first aligned row (NaN: not yet), the degraded latch (0/1), and when the next row is due to be
# published when the rows are decimated (NaN: the next one; ``wire_kernel.published_rows``)
ALIGN_AT, ALIGN_LATCHED, ALIGN_NEXT_PUBLISH = 0, 1, 2
N_ALIGN = 3
STATUS_INITIALIZING, STATUS_ALIGNING, STATUS_ALIGNED, STATUS_DEGRADED = range(4)
STATUS_NAMES = ("initializing", "aligning", "aligned", "degraded")


@njit(cache=True)
def batch_status(rows: np.ndarray, summary: np.ndarray, t: np.ndarray, align: np.ndarray) -> int:
    """Status at the batch's last row (``STATUS_*``); ``align[ALIGN_AT]`` exact to the sample.

    Row by row the rule is: a restart (gap, failure) latches ``degraded``, a row meeting the
    thresholds clears the latch and is ``aligned``; |pitch| beyond the guard is ``degraded``;
    otherwise the latch, else ``initializing``/``aligning``. The batch that held a restart
    reports ``degraded`` whatever follows in it.
    """
    first_ok, last_ok, last_restart = int(summary[SUM_FIRST_OK]), int(summary[SUM_LAST_OK]), int(summary[SUM_LAST_RESTART])
    if math.isnan(align[ALIGN_AT]) and first_ok >= 0:
        align[ALIGN_AT] = t[first_ok]
    if last_ok >= 0 and last_ok >= last_restart:
        align[ALIGN_LATCHED] = 0.0  # a row can hold both: the restart comes first
    elif last_restart >= 0:
        align[ALIGN_LATCHED] = 1.0
    last = rows[rows.shape[0] - 1]
    if last_restart >= 0 or last[ROW_GUARD] != 0.0:
        return STATUS_DEGRADED
    if last[ROW_OK] != 0.0:
        return STATUS_ALIGNED
    if align[ALIGN_LATCHED] != 0.0:
        return STATUS_DEGRADED
    return STATUS_INITIALIZING if last[ROW_INIT] != 0.0 else STATUS_ALIGNING
