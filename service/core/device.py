"""Per-device pipeline: frames, calibration, the estimator, alignment state, counters.

Pure: no zenoh, no SQLite. The service shell feeds it validated batches and commands and
publishes what it returns.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass, field, replace
from dataclasses import fields as dataclass_fields
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from schemas.codec import decode_map, validate
from schemas.errors import ProtocolError
from schemas.messages import DeviceInfo, RawArrays, RawBatch, fast_raw_arrays
from service.core.batch_kernel import (
    ALIGN_AT,
    N_ROW,
    N_SUMMARY,
    NO_CALIBRATION,
    ROW_COV,
    ROW_Q,
    ROW_RPY,
    STATUS_NAMES,
    SUM_ANY_ACCD,
    SUM_ANY_MAGU,
    SUM_BIAS_IN,
    SUM_BSIG_IN,
    check_batch,
    new_mag_samples,
)
from service.core.calibration import (
    COVERAGE_REGIONS,
    FitError,
    MagCalibration,
    accuracy_level,
    apply_calibration,
    coverage,
    fit_best,
    fit_hard_iron,
    fit_model,
    fit_model_name,
    region_index,
)
from service.core.mekf import Mekf, MekfParams
from service.core.paper_filter import PaperFilter, PaperFilterParams
from service.core.params import GRAVITY_M_S2, SensorParams
from service.core.rotations import FRD_FROM_FRAME
from service.core.wire_kernel import ATT_COLS, FRAME_CODES, MAX_SAMPLES, close_batch, decode_raw, out_size
from service.core.wire_kernel import FRAME_NAMES as WIRE_FRAMES
from service.core.wire_kernel import OK as WIRE_OK

_INT64_MAX = 2**63 - 1
WIRE_BUFFER_BYTES = out_size(MAX_SAMPLES)  # room for the largest batch's AttitudeBatch arrays
_SCRATCH = threading.local()


def _thread_buffer() -> NDArray[np.uint8]:
    """This thread's encoder scratch (``wire_from_payload`` without one of its own)."""
    buf: NDArray[np.uint8] | None = getattr(_SCRATCH, "buf", None)
    if buf is None:
        buf = _SCRATCH.buf = np.empty(WIRE_BUFFER_BYTES, dtype=np.uint8)
    return buf


# the AttitudeBatch's last three entries (status, flags, filter) as bytes, per combination: at
# most 4 statuses × 32 flag sets × the estimators (a dict's item is set atomically, so the
# threads that encode may share it)
_WIRE_TAILS: dict[tuple[str, tuple[bool, ...], str], bytes] = {}
_FLAG_NAMES = ("mag_calibrated", "mag_used", "at_rest", "accel_disturbed", "mag_disturbed", "attitude_reset")

FloatArray = NDArray[np.float64]
FILTERS = ("paper", "mekf")
Estimator = PaperFilter | Mekf


@dataclass
class AlignmentThresholds:
    """When ``status`` becomes ``aligned`` (PROTOCOL.md), all from the published covariance.

    Attributes:
        roll_pitch_sigma_deg: 1-σ of roll and pitch below this, degrees.
        yaw_sigma_deg: 1-σ of yaw below this (ignored without a calibrated magnetometer), degrees.
        gyro_bias_sigma_deg_s: 1-σ of each gyro-bias component below this, °/s.
        pitch_guard_deg: |pitch| above this reports ``degraded`` (Euler singularity at ±90°), degrees.
    """

    roll_pitch_sigma_deg: float = 0.1
    yaw_sigma_deg: float = 2.0
    gyro_bias_sigma_deg_s: float = 0.05
    pitch_guard_deg: float = 80.0


@dataclass
class CalibrationGates:
    """Quality gates a fit must pass before ``finish`` stores it.

    Attributes:
        min_samples: fewer collected samples → ``insufficient_data``.
        min_coverage: share of the 120 equal-area regions that must be covered.
        max_fit_error: residual / field strength above this → ``poor_fit``.
        min_accuracy: accuracy level (0-3, ``calibration.accuracy_level``) a stored fit needs.
        max_wmm_field_error: where the location is known, the fitted strength may differ from the
            WMM's by at most this share.
        max_wmm_inclination_error_deg: and the measured inclination from the WMM's by this, degrees.
        auto: automatic calibration for every device (DeviceInfo ``auto_calibration`` per device).
        auto_per_region: the automatic buffer keeps the newest this-many samples per sphere region.
        auto_refit_samples: refit after this many new samples entered the buffer.
        auto_improvement: a new automatic fit is stored only when its residual on the buffer is
            below this share of the current calibration's residual on the same buffer.
        auto_max_age_s: buffered samples older than this are stale and dropped, s.
        auto_misfit_s: a live-residual rise sustained this long makes every buffered sample stale, s.
        field_range_uT: plausible Earth-field strengths, µT (the geomagnetic field is 22-67 µT).
        max_collect_samples: the collection buffer keeps at most this many samples.
    """

    min_samples: int = 100
    min_coverage: float = 0.6
    max_fit_error: float = 0.08
    min_accuracy: int = 2
    max_wmm_field_error: float = 0.25
    max_wmm_inclination_error_deg: float = 10.0
    field_range_uT: tuple[float, float] = (SensorParams.earth_field_min_uT, SensorParams.earth_field_max_uT)  # the estimators' too
    max_collect_samples: int = 60000
    auto: bool = False
    auto_per_region: int = 4
    auto_refit_samples: int = 200
    auto_improvement: float = 0.7
    auto_max_age_s: float = 120.0
    auto_misfit_s: float = 5.0


@dataclass
class DeviceDefaults:
    """Service-wide defaults for every device (overridden by DeviceInfo hints)."""

    filter_params: PaperFilterParams = field(default_factory=PaperFilterParams)
    mekf_params: MekfParams = field(default_factory=MekfParams)
    thresholds: AlignmentThresholds = field(default_factory=AlignmentThresholds)
    gates: CalibrationGates = field(default_factory=CalibrationGates)
    frame: str = "RFU"
    filter: str = "mekf"  # the service's default estimator (ServiceSettings.filter.default_filter says the same)
    publish_rate_hz: float = 0.0  # rows per second an AttitudeBatch stream carries at most (0: every row)

    @functools.cached_property
    def thresholds_rad(self) -> FloatArray:
        """The alignment thresholds as the kernels take them (rad, rad/s; ``batch_kernel.THR_*``)
        and the published rows' period (s, 0: every row), one array shared by every device
        (read once: the defaults do not change while the service runs)."""
        thr = self.thresholds
        period = 1.0 / self.publish_rate_hz if self.publish_rate_hz > 0 else 0.0
        return np.array([*np.radians([thr.roll_pitch_sigma_deg, thr.yaw_sigma_deg, thr.gyro_bias_sigma_deg_s, thr.pitch_guard_deg]), period])


def bias_above_alignment(acc_bias_m_s2: float, thresholds: AlignmentThresholds) -> str | None:
    """Why a device will never read ``aligned``, when the tilt of its declared accelerometer
    bias (``SensorParams.acc_bias_m_s2``) alone is above the roll / pitch threshold; else None.
    The published tilt σ never falls below that tilt, however long the device keeps still."""
    tilt_deg = math.degrees(math.atan2(acc_bias_m_s2, GRAVITY_M_S2))
    if tilt_deg < thresholds.roll_pitch_sigma_deg:
        return None
    return (
        f"an accelerometer bias of {acc_bias_m_s2:g} m/s² (1-σ), whose tilt of {tilt_deg:.2f}° is above the {thresholds.roll_pitch_sigma_deg:g}° roll and pitch 1-σ"
        " that aligned needs: it will read aligning, never aligned, unless [filter] aligned_roll_pitch_sigma_deg is raised to what the sensor can do"
    )


@dataclass
class StoredCalibration:
    """A calibration as stored: the model plus revision bookkeeping."""

    calibration: MagCalibration
    revision: int
    updated_unix_s: float
    source: str = "command"


def calibration_record(device: str, stored: StoredCalibration | None, revision: int, collecting: dict[str, Any] | None) -> dict[str, Any]:
    """The wire CalibrationRecord map for a device."""
    if stored is None:
        rec: dict[str, Any] = {"v": 1, "device": device, "status": "collecting" if collecting else "none", "revision": revision}
    else:
        cal = stored.calibration
        rec = {
            "v": 1,
            "device": device,
            "status": "collecting" if collecting else "calibrated",
            "model": cal.model,
            "hard_iron_uT": cal.hard_iron_uT.tolist(),
            "soft_iron": cal.soft_iron.tolist(),
            "field_uT": cal.field_uT,
            "residual_uT": cal.residual_uT,
            "coverage": cal.coverage,
            "samples": cal.samples,
            "revision": stored.revision,
            "updated_unix_s": stored.updated_unix_s,
            "source": stored.source,
            "fit": fit_model_name(cal),
            "fit_error": cal.residual_uT / cal.field_uT if cal.field_uT > 0 else None,
            "accuracy": accuracy_level(cal.residual_uT / cal.field_uT, cal.coverage) if cal.field_uT > 0 and cal.samples > 0 else None,
        }
        rec.update({k: v for k, v in cal.extra.items() if k != "fit"})
    if collecting:
        rec["collecting"] = collecting
    return rec


def candidate_metrics(cal: MagCalibration) -> dict[str, Any]:
    """Metrics of a fit, for error replies."""
    fit_error = cal.residual_uT / cal.field_uT if cal.field_uT > 0 else math.inf
    return {
        "model": cal.model,
        "fit": fit_model_name(cal),
        "hard_iron_uT": cal.hard_iron_uT.tolist(),
        "soft_iron": cal.soft_iron.tolist(),
        "field_uT": cal.field_uT,
        "residual_uT": cal.residual_uT,
        "fit_error": fit_error,
        "coverage": cal.coverage,
        "accuracy": accuracy_level(fit_error, cal.coverage),
        "samples": cal.samples,
    }


def field_checks(cal: MagCalibration, acc_m_s2: FloatArray | None, mag_raw_uT: FloatArray, location: tuple[float, float, float] | None) -> dict[str, float]:
    """Inclination of the calibrated field (from the accelerometer's "up" where the device was
    nearly still) and, where the location is known, the World Magnetic Model's expectation."""
    out: dict[str, float] = {}
    if acc_m_s2 is not None and len(acc_m_s2) == len(mag_raw_uT):
        m = apply_calibration(mag_raw_uT, cal)
        an = np.linalg.norm(acc_m_s2, axis=1)
        still = np.abs(an - GRAVITY_M_S2) < 0.5
        if still.sum() >= 10:
            up = acc_m_s2[still] / an[still][:, None]
            mm = m[still] / np.linalg.norm(m[still], axis=1)[:, None]
            out["inclination_deg"] = float(np.degrees(np.median(np.arcsin(np.clip(-np.sum(up * mm, axis=1), -1.0, 1.0)))))
    if location is not None:
        from service.core.geomag import expected_field

        wmm = expected_field(*location)
        out["wmm_field_uT"] = wmm.field_uT
        out["wmm_inclination_deg"] = wmm.inclination_deg
        out["field_error_uT"] = cal.field_uT - wmm.field_uT
        if "inclination_deg" in out:
            out["inclination_error_deg"] = out["inclination_deg"] - wmm.inclination_deg
    return out


def fit_and_gate(
    mag_raw_uT: FloatArray,
    gates: CalibrationGates,
    model: str | None = None,
    acc_m_s2: FloatArray | None = None,
    location: tuple[float, float, float] | None = None,
) -> MagCalibration:
    """Fit (the model the evidence supports, or ``model`` when forced) and apply the quality gates.

    With ``acc_m_s2`` (the accelerometer of each sample) the calibrated field's inclination is
    measured; with ``location`` both strength and inclination are checked against the WMM.

    Raises:
        ProtocolError: ``insufficient_data`` or ``poor_fit`` with the candidate's metrics and
            what to do about it.
    """
    n = int(mag_raw_uT.shape[0])
    if n < gates.min_samples:
        raise ProtocolError("insufficient_data", f"{n} magnetometer samples, at least {gates.min_samples} needed; keep turning the device", samples=n)
    try:
        cal = fit_best(mag_raw_uT)[0] if model is None else fit_model(mag_raw_uT, model)
    except FitError as exc:
        raise ProtocolError("insufficient_data", str(exc), samples=n) from None
    metrics = candidate_metrics(cal)
    lo, hi = gates.field_range_uT
    if cal.coverage < gates.min_coverage:
        hit = set(np.unique(region_index(mag_raw_uT - cal.hard_iron_uT)).tolist())
        empty = [r for r in range(COVERAGE_REGIONS) if r not in hit]
        raise ProtocolError(
            "poor_fit",
            f"coverage {cal.coverage:.2f} below {gates.min_coverage:.2f} ({len(empty)} of {COVERAGE_REGIONS} sphere regions empty); "
            f"turn the device through the uncovered regions: {describe_regions(empty)}",
            empty_regions=empty,
            **metrics,
        )
    if metrics["fit_error"] > gates.max_fit_error:
        raise ProtocolError("poor_fit", f"fit error {100 * metrics['fit_error']:.1f} % above {100 * gates.max_fit_error:.1f} %; move away from metal and magnets and collect again", **metrics)
    if not lo <= cal.field_uT <= hi:
        raise ProtocolError("poor_fit", f"field strength {cal.field_uT:.1f} µT outside the plausible {lo:.0f}-{hi:.0f} µT", **metrics)
    checks = field_checks(cal, acc_m_s2, mag_raw_uT, location)
    metrics.update(checks)
    if "field_error_uT" in checks and abs(checks["field_error_uT"]) > gates.max_wmm_field_error * checks["wmm_field_uT"]:
        raise ProtocolError(
            "poor_fit",
            f"field strength {cal.field_uT:.1f} µT is {checks['field_error_uT']:+.1f} µT from the World Magnetic Model's {checks['wmm_field_uT']:.1f} µT here; "
            "a local disturbance (metal, magnets, a vehicle) or a wrong location",
            **metrics,
        )
    if "inclination_error_deg" in checks and abs(checks["inclination_error_deg"]) > gates.max_wmm_inclination_error_deg:
        raise ProtocolError(
            "poor_fit",
            f"inclination {checks['inclination_deg']:.1f}° is {checks['inclination_error_deg']:+.1f}° from the World Magnetic Model's {checks['wmm_inclination_deg']:.1f}°; "
            "calibrate away from metal and magnets",
            **metrics,
        )
    if metrics["accuracy"] < gates.min_accuracy:
        raise ProtocolError(
            "poor_fit",
            f"accuracy level {metrics['accuracy']} below {gates.min_accuracy} (fit error {100 * metrics['fit_error']:.1f} %, "
            f"coverage {cal.coverage:.2f}); turn the device through more orientations, away from metal",
            **metrics,
        )
    return replace(cal, extra={**cal.extra, **checks})


def describe_regions(regions: list[int]) -> str:
    """Human words for sphere regions (device-frame directions of the field): which bands and sides are empty."""
    from service.core.calibration import COVERAGE_BANDS, COVERAGE_SECTORS

    if not regions:
        return "none"
    bands = sorted({r // COVERAGE_SECTORS for r in regions})
    words = []
    for b in bands:
        z_lo = -1.0 + 2.0 * b / COVERAGE_BANDS
        z_hi = z_lo + 2.0 / COVERAGE_BANDS
        sectors = [r % COVERAGE_SECTORS for r in regions if r // COVERAGE_SECTORS == b]
        lon = ", ".join(f"{-180 + 30 * sct:+d}..{-150 + 30 * sct:+d}°" for sct in sectors)
        words.append(f"field z/|B| in [{z_lo:+.1f}, {z_hi:+.1f}] at azimuths {lon}")
    return "; ".join(words)


def decode_batch(payload: bytes) -> RawArrays:
    """RawBatch bytes as ``(seq, frame, t, acc, gyr, mag)``, or ``ProtocolError``.

    The plain form is read by the compiled ``wire_kernel.decode_raw`` (no Python objects); for
    anything else the payload is decoded with msgpack and checked by ``raw_arrays`` (the model
    path, which names the error). Both accept exactly the same batches (tested).
    """
    code, seq, frame, t, acc, gyr, mag, has_mag = decode_raw(np.frombuffer(payload, dtype=np.uint8))
    if code == WIRE_OK:
        return seq, None if frame < 0 else WIRE_FRAMES[frame], t, acc, gyr, mag if has_mag else None
    return raw_arrays(decode_map(payload))


def raw_arrays(obj: dict[str, Any]) -> RawArrays:
    """A decoded RawBatch map as ``(seq, frame, t, acc, gyr, mag)``, or ``ProtocolError``.

    Well-formed input takes the fast path (``fast_raw_arrays`` and the compiled
    ``check_batch``, a few µs); anything else goes through the ``RawBatch`` model, whose error
    names the field, the index and the rule.
    """
    fast = fast_raw_arrays(obj)
    if fast is not None:
        _, _, t, acc, gyr, mag = fast
        if check_batch(t, acc, gyr, mag if mag is not None else acc):
            return fast
    b = validate(RawBatch, obj)
    return b.seq, b.frame, b.t, b.acc, b.gyr, b.mag


# the DeviceInfo hints that replace ``SensorParams`` settings of the same name
SENSOR_HINTS = ("acc_noise_m_s2", "gyr_noise_rad_s", "mag_noise_uT", "acc_bias_m_s2")


def make_filter(name: str, defaults: DeviceDefaults | None = None, info: DeviceInfo | None = None) -> Estimator:
    """A fresh estimator by name, with the defaults and a DeviceInfo's noise hints applied."""
    d = defaults or DeviceDefaults()
    params: PaperFilterParams | MekfParams
    if name == "paper":
        params = d.filter_params
    elif name == "mekf":
        params = d.mekf_params
    else:
        raise ProtocolError("bad_request", f"filter {name!r} is not offered; choose one of {list(FILTERS)}", field="filter")
    # without hints every device shares the defaults' settings (nothing writes to them); hints
    # get a copy of their own
    hints = {} if info is None else {name: getattr(info, name) for name in SENSOR_HINTS if getattr(info, name) is not None}
    if hints:
        params = replace(params, **hints)
    if isinstance(params, PaperFilterParams):
        return PaperFilter(params)
    return Mekf(params)


HANDOVER_VERSION = 1  # the layout of ``Device.handover_state``; another layout is not resumed


def _shaped(values: Any, shape: tuple[int, ...] | None) -> FloatArray:
    """A float64 array of ``values`` (ValueError unless it has ``shape``, when given)."""
    arr = np.array(values, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"shape {arr.shape}, expected {shape}")
    return arr


class Device:
    """Everything the aligner keeps for one device."""

    # slots: a thousand devices without a thousand attribute dicts (1.6 KB each)
    __slots__ = (
        "_align", "_cal", "_flag_bits", "_last_row", "_summary", "_thr", "_wire_head", "acc_told",
        "auto", "auto_buffer", "auto_centre", "auto_flushed", "auto_last_t", "auto_live_residual", "auto_misfit_since", "auto_new",
        "batches", "calibration", "collect", "collect_n", "defaults", "field_told", "filter", "filter_name", "first_t",
        "frame", "gaps", "info", "last_seq", "last_t", "name", "notes", "pending_auto", "rejected",
        "remembered_bias", "resets_told", "revision", "samples", "status", "streamed",
    )  # fmt: skip

    def __init__(self, name: str, defaults: DeviceDefaults) -> None:
        self.name = name
        self.defaults = defaults
        self.info: DeviceInfo | None = None
        self.frame = defaults.frame
        self.filter_name = defaults.filter
        self.filter: Estimator = make_filter(self.filter_name, defaults)
        self.calibration: StoredCalibration | None = None
        self.revision = 0
        self.collect: list[FloatArray] | None = None
        self.collect_n = 0
        self.samples = 0
        self.batches = 0
        self.rejected = 0
        self.gaps = 0
        self.last_seq: int | None = None
        self.last_t: float | None = None
        self.streamed = False
        self.auto = defaults.gates.auto
        self.auto_buffer: dict[int, list[tuple[float, FloatArray]]] = {}
        self.auto_new = 0
        self.auto_centre: FloatArray | None = None
        self.auto_last_t: float | None = None
        self.auto_live_residual: float | None = None
        self.auto_misfit_since: float | None = None
        self.auto_flushed = False
        self.pending_auto: MagCalibration | None = None
        # what the service should log about the device's data, once: an accelerometer that does
        # not read gravity in m/s² (its first batch), a field no Earth has (once per calibration)
        self.notes: list[str] = []
        self.acc_told = False
        self.field_told = False
        # the last gyro bias known well for this device (FRD, rad/s: bias, 1-σ), from this run or
        # the store: every start of a ``mekf`` filter begins from it (``Mekf.start_from_bias``)
        self.remembered_bias: tuple[FloatArray, FloatArray] | None = None
        self._thr = defaults.thresholds_rad
        self._wire_head: bytes | None = None
        self._apply_reference()
        self._restart_alignment()

    def remember_bias(self) -> tuple[FloatArray, FloatArray] | None:
        """Keep the filter's gyro bias for the device's next start when it is known well
        (``Mekf.known_bias``); returns what is remembered now (the earlier one otherwise)."""
        if isinstance(self.filter, Mekf):
            known = self.filter.known_bias()
            if known is not None:
                self.remembered_bias = known
        return self.remembered_bias

    def set_remembered_bias(self, bias_frd_rad_s: FloatArray, sigma_frd_rad_s: FloatArray) -> None:
        """A bias from the store: the next start begins from it, and so does the current one
        while it has seen no sample."""
        self.remembered_bias = (np.asarray(bias_frd_rad_s, dtype=np.float64), np.asarray(sigma_frd_rad_s, dtype=np.float64))
        self._start_from_remembered()

    def _start_from_remembered(self) -> None:
        """A ``mekf`` filter that has seen no sample yet begins from the remembered bias."""
        if isinstance(self.filter, Mekf) and self.remembered_bias is not None and not self.filter.state.initialised:
            self.filter.start_from_bias(*self.remembered_bias)

    def _restart_alignment(self) -> None:
        self._start_from_remembered()
        self.first_t: float | None = None
        self._align = np.array([math.nan, 0.0, math.nan])  # batch_kernel ALIGN_*: aligned_at, degraded latch, next row to publish
        # the last batch's summary and last row (written by the kernels; what a state query reports
        # once a batch ran since the restart, i.e. ``first_t`` is set)
        self._summary = np.zeros(N_SUMMARY)
        self._last_row = np.zeros(N_ROW)
        self.status = "initializing"
        self._flag_bits: tuple[bool, ...] = (False,) * len(_FLAG_NAMES)
        # the estimator's counts of headings taken from the field again, of levelings to the
        # accelerometer and of rests the field showed turning about the vertical since its
        # (re)start (``Mekf.heading_resets``, ``level_resets``, ``yaw_turns``), as last told
        self.resets_told = (0, 0, 0)

    # ----- configuration -------------------------------------------------------------
    def apply_info(self, info: DeviceInfo) -> None:
        """Take a DeviceInfo: frame, noise hints (R, Q), estimator choice.

        A new estimator or new noise hints start the estimator again (alignment restarts);
        the same DeviceInfo repeated changes nothing.
        """
        name = info.filter if info.filter is not None else self.filter_name
        if name not in FILTERS:
            raise ProtocolError("bad_request", f"filter {name!r} is not offered; choose one of {list(FILTERS)}", field="filter")
        changed = self.info is None or name != self.filter_name or info.model_dump(exclude={"model", "rate_hz"}) != self.info.model_dump(exclude={"model", "rate_hz"})
        self.info = info
        self.frame = info.frame
        if info.auto_calibration is not None:
            self.auto = info.auto_calibration
        if changed:
            self.remember_bias()
            self.filter_name = name
            self.filter = make_filter(name, self.defaults, info)
            why = None if info.acc_bias_m_s2 is None else bias_above_alignment(info.acc_bias_m_s2, self.defaults.thresholds)
            if why is not None:
                self.notes.append(f"its DeviceInfo declares {why}")
            self._apply_reference()
            self._restart_alignment()

    def set_calibration(self, stored: StoredCalibration | None, revision: int) -> None:
        """Apply a stored calibration (None: forget it). The field the estimator reads changes
        with it, so what it learned through the old one goes: the disturbance detector's
        reference (else the calibrated field would be judged against the raw one's strength
        and dip, and not used for 20 s by ``mekf``, never by ``paper``), ``mekf``'s delay, and,
        when there was no calibration, the heading and the gyro bias (``paper``: the yaw drift)
        learned from it (the estimators' ``forget_mag_reference``)."""
        was_calibrated = self.calibration is not None
        self.calibration = stored
        self.revision = revision
        self.field_told = False
        self.auto_live_residual, self.auto_misfit_since, self.auto_flushed = None, None, False
        self._field_afresh(heading=not was_calibrated)
        if isinstance(self.filter, Mekf):
            self.filter.forget_mag_delay()

    def _field_afresh(self, heading: bool) -> None:
        """The estimator's disturbance detector takes the calibration's strength, or none, and
        learns the rest of its reference from the next samples (``forget_mag_reference``):
        after a new calibration, and after a restart (a device that restarts may be somewhere
        else, under another local field). ``heading``: the heading read through the old field
        goes too."""
        self._apply_reference()
        self.filter.forget_mag_reference(heading)

    def _apply_reference(self) -> None:
        cal = self.calibration.calibration if self.calibration else None
        # the calibration as the kernels take it: the hard-iron row, then the soft-iron rows
        # (without one: batch_kernel's identity rows, shared by every such device; the kernels only read them)
        self._cal = np.vstack([cal.hard_iron_uT, cal.soft_iron]) if cal else NO_CALIBRATION
        # the calibrated field strength is the reference of the disturbance detector
        field_uT = self.calibration.calibration.field_uT if self.calibration else None
        if isinstance(self.filter, Mekf):
            self.filter.mag_ref_norm_uT = field_uT
        else:
            self.filter.state.mag_ref_norm = field_uT

    # ----- streaming -----------------------------------------------------------------
    def check_order(self, seq: int, t0: float) -> bool:
        """Reject out-of-order batches before any state changes; True when it is a restart."""
        restart = seq == 0 and self.last_seq is not None
        if not restart and self.last_t is not None and t0 <= self.last_t:
            message = f"first sample time {t0} s is not after the last accepted {self.last_t} s (seq {self.last_seq}); a device restart must send seq 0"
            if self.last_seq is not None and seq < self.last_seq:
                # time and seq both behind: a device restarted without seq 0, or a second source
                # streaming under this device's name (each restarts the other's filter with its seq 0)
                message += f"; seq {seq} is behind too: is a second source streaming as {self.name}? give each its own device name"
            raise ProtocolError("out_of_order", message, seq=seq, device=self.name)
        return restart

    def process(self, batch: RawBatch) -> dict[str, Any]:
        """Run one validated, in-order batch; returns the AttitudeBatch map."""
        return self.process_arrays(batch.seq, batch.frame, batch.t, batch.acc, batch.gyr, batch.mag)

    def process_arrays(self, seq: int, frame: str | None, t: FloatArray, acc: FloatArray, gyr: FloatArray, mag: FloatArray | None) -> dict[str, Any]:
        """``process`` for a batch already validated as arrays (``wire_kernel.decode_raw``,
        ``raw_arrays`` or the RawBatch model): device axes, raw magnetometer with NaN rows where
        there is none. Out-of-order input raises before anything changes."""
        _, out, size = self._run_batch(seq, frame, t, acc, gyr, mag)
        # the float arrays as the wire carries them (the published rows only, when decimated)
        arrays = msgpack.unpackb(bytes([0x80 | len(ATT_COLS)]) + out[:size].tobytes())
        return {"v": 1, "device": self.name, "seq": seq, **arrays, "status": self.status, "flags": self.flags, "filter": self.filter_name}

    @property
    def flags(self) -> dict[str, bool]:
        """The Flags map of the last batch (a new dict each time)."""
        return dict(zip(_FLAG_NAMES, self._flag_bits, strict=True))

    @property
    def _frame_code(self) -> int:
        return FRAME_CODES[self.frame]

    @property
    def aligned_at(self) -> float | None:
        """Time of the first sample that met the thresholds since the last restart, s."""
        at = float(self._align[ALIGN_AT])
        return None if math.isnan(at) else at

    def process_to_wire(self, seq: int, frame: str | None, t: FloatArray, acc: FloatArray, gyr: FloatArray, mag: FloatArray | None) -> bytes:
        """``process_arrays``, straight to the AttitudeBatch's MessagePack bytes (the same bytes
        as ``encode(process_arrays(...))``; the float arrays are written by ``wire_kernel``)."""
        _, out, size = self._run_batch(seq, frame, t, acc, gyr, mag)
        return self._wire(seq, out, size)

    def wire_from_payload(self, payload: bytes, out: NDArray[np.uint8] | None = None) -> tuple[bytes, int] | None:
        """RawBatch bytes → (AttitudeBatch bytes, samples) through one compiled call (the
        estimator's ``run_wire``): the service's hot path. ``None`` when the batch needs the
        full path (``decode_batch`` then ``process_to_wire``), which gives the same result or
        names the error: any form but the plain one, a restart, out-of-order times, a
        calibration being collected; nothing has changed then. ``out``: scratch for the
        encoder, ``WIRE_BUFFER_BYTES`` (the service's worker keeps one)."""
        if self.collect is not None or self.auto or (self.last_seq is not None and self.last_seq > _INT64_MAX):
            return None
        has_last = self.last_seq is not None
        calibrated = self.calibration is not None
        if out is None:
            out = _thread_buffer()
        code, seq, status, size, t0, t1, n = self.filter.run_wire(
            np.frombuffer(payload, dtype=np.uint8),
            self._cal,
            calibrated,
            self._frame_code,
            has_last,
            self.last_seq or 0,
            self.last_t or 0.0,
            self._thr,
            self._align,
            self._summary,
            self._last_row,
            out,
        )
        if code != WIRE_OK:
            return None
        self._account(seq, False, t0, t1, n, status, calibrated)  # a restart takes the full path
        return self._wire(seq, out, size), n

    def _wire(self, seq: int, out: NDArray[np.uint8], size: int) -> bytes:
        if self._wire_head is None:
            self._wire_head = b"\x8c" + msgpack.packb("v") + msgpack.packb(1) + msgpack.packb("device") + msgpack.packb(self.name) + msgpack.packb("seq")
        # status, flags and filter take few values: their bytes are made once per combination, for
        # every device (the filter is in the key: a device may change it through DeviceInfo)
        key = (self.status, self._flag_bits, self.filter_name)
        tail = _WIRE_TAILS.get(key)
        if tail is None:
            tail = _WIRE_TAILS[key] = msgpack.packb({"status": self.status, "flags": self.flags, "filter": self.filter_name})[1:]
        return b"".join((self._wire_head, msgpack.packb(seq), out[:size].tobytes(), tail))

    def _run_batch(self, seq: int, frame: str | None, t: FloatArray, acc: FloatArray, gyr: FloatArray, mag: FloatArray | None) -> tuple[FloatArray, NDArray[np.uint8], int]:
        """Order, collection, the estimator, thresholds, status and the AttitudeBatch's float
        arrays (``wire_kernel.close_batch``): (rows, bytes buffer, byte count)."""
        restart = self.check_order(seq, float(t[0]))
        if not self.acc_told:
            self._note_acc(acc)
        if restart:
            self.remember_bias()
            self.filter.reset(keep_drift=False)
            self._field_afresh(heading=False)  # a restarted device may be somewhere else
            self._restart_alignment()
        m = FRD_FROM_FRAME[frame or self.frame]
        if mag is not None and (self.collect is not None or self.auto):
            new = new_mag_samples(mag, self.filter.last_mag_uT)  # a held repeat is no new sample for a fit either
            if self.collect is not None:
                self._collect(new, acc)
            if self.auto:
                self._auto_collect(t, new)
        mag_calibrated = self.calibration is not None
        rows = self.filter.run_device(t, acc, gyr, mag, m, self._cal, mag_calibrated)
        out = np.empty(out_size(len(t)), dtype=np.uint8)
        status, size = close_batch(rows, t, self._thr, mag_calibrated, isinstance(self.filter, PaperFilter), m, self._align, self._summary, self._last_row, out)
        self._account(seq, restart, float(t[0]), float(t[-1]), len(t), status, mag_calibrated)
        return rows, out, size

    def _account(self, seq: int, restart: bool, t0: float, t1: float, n: int, status: int, mag_calibrated: bool) -> None:
        """The bookkeeping after a batch ran (both paths): gaps in ``seq``, counters, status."""
        if not restart and self.last_seq is not None and seq > self.last_seq + 1:
            self.gaps += seq - self.last_seq - 1
        if self.first_t is None:
            self.first_t = t0
        self.samples += n
        self.batches += 1
        self.last_seq = seq
        self.last_t = t1
        self.streamed = True
        self.status = STATUS_NAMES[status]
        summary = self._summary
        reset = isinstance(self.filter, Mekf) and self._note_resets(self.filter, t1)
        self._flag_bits = (mag_calibrated, bool(summary[SUM_ANY_MAGU]), self.filter.at_rest, bool(summary[SUM_ANY_ACCD]), self.filter.mag_disturbed, reset)
        if self._flag_bits[4] and not self.field_told:
            self._note_field()

    def _note_field(self) -> None:
        """The first disturbed batch since the device's calibration changed: when its last field
        sample, as the estimator reads it, has a strength no Earth field has, ``notes`` says so
        for the service's log (a field in gauss, or a raw phone field with a hard-iron offset of
        hundreds of µT, is otherwise only ``mag_disturbed``)."""
        last = self.filter.last_mag_uT
        if not np.isfinite(last[0]):
            return
        self.field_told = True
        m = apply_calibration(last[None], self.calibration.calibration)[0] if self.calibration else last
        strength = float(np.linalg.norm(m))
        lo, hi = self.filter.params.earth_field_min_uT, self.filter.params.earth_field_max_uT
        if lo <= strength <= hi:
            return
        if self.calibration:
            why = "is the device's magnetometer in µT, and is this calibration its own?"
        else:
            why = "is it in µT? a raw phone field carries a hard-iron offset of up to hundreds of µT until the device is calibrated"
        self.notes.append(f"its magnetic field reads {strength:.1f} µT, which no Earth field has ({lo:.0f}-{hi:.0f} µT): it is not used for heading (flags.mag_disturbed); {why}")

    def _note_resets(self, est: Mekf, t: float) -> bool:
        """Whether ``est`` has leveled its attitude to the accelerometer, taken its heading
        from the field again (its fault checks, ``service.core.mekf``) or found a rest turning
        about the vertical since the last batch:
        the published attitude jumps in this batch (``flags.attitude_reset``), and ``notes``
        says so for the service's log."""
        (heading, heading_rad), (level, level_rad), (turns, rate) = est.heading_resets, est.level_resets, est.yaw_turns
        why = "(a knock or a drop beyond the gyro's range, or a rate glitch)"
        if level > self.resets_told[1]:
            self.notes.append(
                f"its attitude was leveled to the accelerometer again at t={t:.3f} s: the low-passed specific force, as strong as gravity alone,"
                f" disagreed with the vertical the gyro carried by {math.degrees(level_rad):.1f}° for {est.params.level_fault_s:g} s {why}; the published roll and pitch jump by about that much"
            )
        if heading > self.resets_told[0]:
            self.notes.append(
                f"its heading was taken from the magnetometer again at t={t:.3f} s: the field, steady in strength and dip,"
                f" disagreed with the heading the gyro carried by {math.degrees(heading_rad):.1f}° for {est.params.mag_fault_s:g} s {why}; the published yaw jumps by about that much"
            )
        if turns > self.resets_told[2]:
            self.notes.append(
                f"its field showed it turning about the vertical at {math.degrees(rate):.2f} °/s at t={t:.3f} s while it otherwise read at rest"
                " (a turntable, a slow vehicle, a phone turned slowly on a table): its gyro bias about the vertical was corrected by that and its heading taken from the field again"
            )
        reset = heading > self.resets_told[0] or level > self.resets_told[1] or turns > self.resets_told[2]
        self.resets_told = (heading, level, turns)
        return reset

    def _note_acc(self, acc: FloatArray) -> None:
        """The device's first batch: when its specific force's median magnitude is not within
        a factor 2 of gravity, ``notes`` says so for the service's log. An accelerometer in g
        (iOS Core Motion reports g) reads 1.0 where the protocol's m/s² read 9.81. ``mekf``
        reads its direction and copes (a simulated phone sending g: tilt RMS 0.01° still, 0.20°
        waving, its batches flagged accel_disturbed); ``paper`` takes the magnitude for linear
        acceleration and never aligns (0.55° still, 18.75° waving)."""
        self.acc_told = True
        g = float(np.median(np.linalg.norm(acc, axis=1)))
        if 0.5 * GRAVITY_M_S2 <= g <= 2.0 * GRAVITY_M_S2:
            return
        self.notes.append(f"its accelerometer reads {g:.2f} m/s² (median over its first batch), where gravity alone is {GRAVITY_M_S2:.2f} m/s²: is it in m/s² (iOS Core Motion reports g)?")

    def reject(self) -> None:
        """Count a rejected batch (it changes nothing else)."""
        self.rejected += 1

    # ----- handing a device over to another pool member ---------------------------------
    def handover_state(self) -> dict[str, Any] | None:
        """What another aligner needs to go on exactly where this one stopped (``resume``):
        the estimator's state, the alignment state, the stream's position and counters, a
        calibration being collected and the automatic calibration's buffer. Plain numbers and
        lists (MessagePack), no code. None for a device that has not streamed since its last
        restart (a fresh start loses nothing)."""
        if not self.streamed or self.first_t is None:
            return None
        state = self.filter.state
        return {
            "v": HANDOVER_VERSION,
            "info": None if self.info is None else self.info.model_dump(exclude_none=True),
            "filter": self.filter_name,
            "frame": self.frame,
            "revision": self.revision,
            "estimator": {f.name: getattr(state, f.name).tolist() for f in dataclass_fields(state)},
            "align": self._align.tolist(),
            "summary": self._summary.tolist(),
            "last_row": self._last_row.tolist(),
            "status": self.status,
            "flag_bits": list(self._flag_bits),
            "first_t": self.first_t,
            "last_t": self.last_t,
            "last_seq": self.last_seq,
            "counts": [self.samples, self.batches, self.rejected, self.gaps],
            "collect": None if self.collect is None else np.concatenate(self.collect).tolist() if self.collect else [],
            "auto": {  # the automatic calibration's buffer and its live-fit watch
                "buffer": [[region, [[t, *row.tolist()] for t, row in entries]] for region, entries in self.auto_buffer.items()],
                "new": self.auto_new,
                "centre": None if self.auto_centre is None else self.auto_centre.tolist(),
                "times": [self.auto_last_t, self.auto_live_residual, self.auto_misfit_since],
                "flushed": self.auto_flushed,
            },
        }

    def resume(self, snap: dict[str, Any]) -> str | None:
        """Go on from another aligner's ``handover_state``; returns None when resumed, else
        why not (the device then starts afresh, as before handovers existed; only a DeviceInfo
        that came with the state may have been applied).

        The device's DeviceInfo comes with it when this aligner has heard none (it joined the
        bus after the device sent it). Refused unless the snapshot was made with what this
        device has now: the same estimator, frame and calibration revision (an operator's new
        calibration, or a DeviceInfo that changed the estimator, restarts the filter anyway)."""
        try:
            if snap.get("v") != HANDOVER_VERSION:
                return f"format {snap.get('v')!r}, expected {HANDOVER_VERSION}"
            if self.info is None and snap["info"] is not None:
                self.apply_info(validate(DeviceInfo, snap["info"]))
            for name, mine in (("filter", self.filter_name), ("frame", self.frame), ("revision", self.revision)):
                if snap[name] != mine:
                    return f"its {name} {snap[name]!r} is not this device's {mine!r}"
            fresh = type(self.filter.state)()
            estimator = self.filter.upgrade_snapshot(snap["estimator"])
            arrays = {}
            for f in dataclass_fields(fresh):
                arrays[f.name] = _shaped(estimator[f.name], getattr(fresh, f.name).shape)
            align, summary, last_row = _shaped(snap["align"], self._align.shape), _shaped(snap["summary"], self._summary.shape), _shaped(snap["last_row"], self._last_row.shape)
            status, flag_bits = str(snap["status"]), tuple(bool(b) for b in snap["flag_bits"])
            if len(flag_bits) == len(self._flag_bits) - 1:
                flag_bits += (False,)  # from an aligner before flags.attitude_reset
            if status not in STATUS_NAMES or len(flag_bits) != len(self._flag_bits):
                return "its status or flags are not this version's"
            first_t, last_t, last_seq = float(snap["first_t"]), float(snap["last_t"]), int(snap["last_seq"])
            counts = [int(c) for c in snap["counts"]]
            collect = None if snap["collect"] is None else _shaped(snap["collect"], None)
            if len(counts) != 4 or (collect is not None and collect.size and (collect.ndim != 2 or collect.shape[1] != 6)):
                return "its counters or collected samples are malformed"
            auto = snap["auto"]
            auto_buffer = {int(region): [(float(e[0]), _shaped(e[1:], (3,))) for e in entries] for region, entries in auto["buffer"]}
            auto_centre = None if auto["centre"] is None else _shaped(auto["centre"], (3,))
            auto_times = [None if v is None else float(v) for v in auto["times"]]
            if len(auto_times) != 3:
                return "its automatic calibration state is malformed"
        except (KeyError, TypeError, ValueError, ProtocolError) as err:
            return f"malformed ({err})"
        for name, value in arrays.items():
            setattr(fresh, name, value)
        self.filter.state = fresh
        if isinstance(self.filter, Mekf):
            self.resets_told = (self.filter.heading_resets[0], self.filter.level_resets[0], self.filter.yaw_turns[0])  # what the other aligner has told already
        self._apply_reference()  # the field reference of this device's calibration
        self._align, self._summary, self._last_row = align, summary, last_row
        self.status, self._flag_bits = status, flag_bits
        self.first_t, self.last_t, self.last_seq = first_t, last_t, last_seq
        self.samples, self.batches, self.rejected, self.gaps = counts
        self.streamed = True
        if collect is not None:
            self.collect = [collect.reshape(-1, 6)] if collect.size else []
            self.collect_n = len(self.collect[0]) if self.collect else 0
        self.auto_buffer, self.auto_new, self.auto_centre = auto_buffer, int(auto["new"]), auto_centre
        self.auto_last_t, self.auto_live_residual, self.auto_misfit_since = auto_times
        self.auto_flushed = bool(auto["flushed"])
        return None

    # ----- calibration collection ----------------------------------------------------
    def _collect(self, mag_raw_uT: FloatArray, acc_m_s2: FloatArray) -> None:
        present = np.all(np.isfinite(mag_raw_uT), axis=1)
        if not present.any() or self.collect is None:
            return
        self.collect.append(np.hstack([mag_raw_uT[present], acc_m_s2[present]]))
        self.collect_n += int(present.sum())
        limit = self.defaults.gates.max_collect_samples
        if self.collect_n > limit:
            # keep every other sample: the spread over the sphere survives, memory stays bounded
            merged = np.concatenate(self.collect)[::2]
            self.collect = [merged]
            self.collect_n = len(merged)

    def _auto_collect(self, t_s: FloatArray, mag_raw_uT: FloatArray) -> None:
        """Automatic calibration: keep a spread buffer (newest samples per sphere region, so stale
        ones are replaced) and propose a refit when it is clearly better than the current one.

        The proposal goes to ``pending_auto``; the service stores it (source ``auto``).
        """
        present = np.all(np.isfinite(mag_raw_uT), axis=1)
        rows, times = mag_raw_uT[present], t_s[present]
        if rows.size == 0:
            return
        g = self.defaults.gates
        if self.calibration is not None and self._field_changed(times, rows):
            # the live field no longer fits the current calibration (a magnet on the case):
            # every buffered sample is stale, collect afresh around the new field
            self.auto_buffer, self.auto_centre = {}, None
        if self.auto_centre is None:
            self.auto_centre = rows.mean(axis=0) if self.calibration is None or self.auto_misfit_since is not None else self.calibration.calibration.hard_iron_uT
        self._auto_bucket(times, rows)
        self.auto_new += len(rows)
        if self.auto_new < g.auto_refit_samples:
            return
        self.auto_new = 0
        oldest = float(times[-1]) - g.auto_max_age_s
        self.auto_buffer = {r: [e for e in b if e[0] >= oldest] for r, b in self.auto_buffer.items()}
        samples = self._auto_samples()
        if len(samples) < g.min_samples:
            return
        try:
            centre = fit_hard_iron(samples).hard_iron_uT
        except FitError:
            return
        if float(np.max(np.abs(centre - self.auto_centre))) > 1.0:
            # regions are directions around the offset: when the offset estimate moves, sort again
            self.auto_centre = centre
            entries = [e for b in self.auto_buffer.values() for e in b]
            self.auto_buffer = {}
            self._auto_bucket(np.array([e[0] for e in entries]), np.array([e[1] for e in entries]))
            samples = self._auto_samples()
        try:
            cand = fit_and_gate(samples, g)
        except ProtocolError:
            return
        if self.calibration is not None:
            from service.core.calibration import calibration_metrics

            current_residual, _ = calibration_metrics(samples, self.calibration.calibration)
            if cand.residual_uT >= g.auto_improvement * current_residual:
                return  # not clearly better: the current calibration still fits the live field
        self.pending_auto = cand

    def _field_changed(self, times: FloatArray, rows: FloatArray) -> bool:
        """A sustained residual rise of the current calibration on the live field.

        The live residual ``| |calibrated| - B |`` is averaged over ``auto_misfit_s``; when it
        stays above ``max(3 × stored residual, stored residual + 2 µT)`` for that long, True
        (once per rise).
        """
        g = self.defaults.gates
        cal = self.calibration.calibration  # type: ignore[union-attr]
        live = np.abs(np.linalg.norm(apply_calibration(rows, cal), axis=1) - cal.field_uT)
        dt = float(times[-1] - self.auto_last_t) if self.auto_last_t is not None else 0.0
        self.auto_last_t = float(times[-1])
        a = min(max(dt, 0.0) / g.auto_misfit_s, 1.0) if self.auto_live_residual is not None else 1.0
        prev = self.auto_live_residual if self.auto_live_residual is not None else float(live.mean())
        self.auto_live_residual = prev + a * (float(live.mean()) - prev)
        limit = max(3.0 * cal.residual_uT, cal.residual_uT + 2.0)
        if self.auto_live_residual <= limit:
            self.auto_misfit_since = None
            return False
        if self.auto_misfit_since is None:
            self.auto_misfit_since = float(times[-1])
            return False
        if float(times[-1]) - self.auto_misfit_since >= g.auto_misfit_s and not self.auto_flushed:
            self.auto_flushed = True
            return True
        return False

    def _auto_bucket(self, times: FloatArray, rows: FloatArray) -> None:
        per_region = self.defaults.gates.auto_per_region
        centre = self.auto_centre if self.auto_centre is not None else rows.mean(axis=0)
        for t, row, region in zip(times.tolist(), rows, region_index(rows - centre).tolist(), strict=True):
            bucket = self.auto_buffer.setdefault(region, [])
            bucket.append((t, row))
            if len(bucket) > per_region:
                del bucket[0]  # the stalest sample of this region goes

    def _auto_samples(self) -> FloatArray:
        rows = [e[1] for bucket in self.auto_buffer.values() for e in bucket]
        return np.array(rows) if rows else np.empty((0, 3))

    def collected(self) -> FloatArray:
        """The samples collected since ``start``, µT, raw device frame, (N, 3)."""
        return self.collected_with_acc()[:, :3]

    def collected_with_acc(self) -> FloatArray:
        """Collected magnetometer rows with the accelerometer of the same sample: (N, 6), µT and m/s²."""
        if not self.collect:
            return np.empty((0, 6))
        return np.concatenate(self.collect)

    def location(self) -> tuple[float, float, float] | None:
        """(lat °, lon °, alt m) from DeviceInfo, when the device said."""
        if self.info is None or self.info.lat_deg is None or self.info.lon_deg is None:
            return None
        return self.info.lat_deg, self.info.lon_deg, self.info.alt_m or 0.0

    def collecting_progress(self) -> dict[str, Any] | None:
        """``collecting`` map: samples and coverage so far (coverage around a provisional fit)."""
        if self.collect is None:
            return None
        samples = self.collected()
        cov = 0.0
        empty: list[int] = []
        if len(samples) >= 10:
            try:
                centre = fit_hard_iron(samples).hard_iron_uT
            except FitError:
                centre = samples.mean(axis=0)
            cov = coverage(samples, centre)
            hit = set(np.unique(region_index(samples - centre)).tolist())
            empty = [r for r in range(COVERAGE_REGIONS) if r not in hit]
        return {"samples": len(samples), "coverage": cov, "regions": COVERAGE_REGIONS, "empty": empty}

    def record(self) -> dict[str, Any]:
        """The CalibrationRecord map."""
        return calibration_record(self.name, self.calibration, self.revision, self.collecting_progress())

    def state(self, holds_calibration: bool | None = None) -> dict[str, Any]:
        """The DeviceState map. ``holds_calibration``: whether the aligner holds a calibration for
        the device, when this object does not carry it (a device known from the store only)."""
        latest: dict[str, Any] = {"t": None, "q": None, "rpy": None, "cov": None, "gyro_bias": None, "gyro_bias_sigma": None}
        if self.first_t is not None:
            summary, last = self._summary, self._last_row
            latest = {
                "t": self.last_t,
                "q": last[ROW_Q : ROW_Q + 4].tolist(),
                "rpy": last[ROW_RPY : ROW_RPY + 3].tolist(),
                "cov": last[ROW_COV : ROW_COV + 9].tolist(),
                "gyro_bias": summary[SUM_BIAS_IN : SUM_BIAS_IN + 3].tolist(),
                "gyro_bias_sigma": summary[SUM_BSIG_IN : SUM_BSIG_IN + 3].tolist(),
            }
        tta = None
        if self.aligned_at is not None and self.first_t is not None:
            tta = self.aligned_at - self.first_t
        flags = self.flags
        if self.first_t is None:  # no batch yet (provisioned, or forgotten): flags of no batch, but the calibration held
            flags["mag_calibrated"] = self.calibration is not None if holds_calibration is None else holds_calibration
        return {
            "v": 1,
            "device": self.name,
            **latest,
            "status": self.status,
            "flags": flags,
            "filter": self.filter_name,
            "aligned_at": self.aligned_at,
            "time_to_align_s": tta,
            "samples": self.samples,
            "batches": self.batches,
            "rejected": self.rejected,
            "gaps": self.gaps,
            "heading_resets": self.resets_told[0],
            "level_resets": self.resets_told[1],
            "rest_turns": self.resets_told[2],
            "walking": isinstance(self.filter, Mekf) and self.filter.walking[0],
        }
