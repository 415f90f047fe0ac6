"""Pydantic v2 models of every message of PROTOCOL.md (v1).

Arrays are held as numpy float64 arrays: the validators below check shape and finiteness
with numpy, so a 4096-sample batch is validated at numpy speed, and every failure carries
a protocol code (``bad_shape``, ``non_finite``, ``out_of_range``, ``too_large``,
``non_monotonic_time``) and says which field, which index and what shape was expected.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from schemas.limits import SAMPLE_LIMITS

MAX_SAMPLES = 4096
DEVICE_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
FrameName = Literal["FRD", "FLU", "RFU"]
StatusName = Literal["initializing", "aligning", "aligned", "degraded"]
FloatArray = NDArray[np.float64]


def _err(code: str, message: str) -> PydanticCustomError:
    return PydanticCustomError(code, message)


def as_float_array(value: Any, field: str, trailing: tuple[int, ...], allow_nil_rows: bool = False, limit: tuple[float, str, str] | None = None) -> FloatArray:
    """Convert a decoded msgpack list to float64 of shape (N, *trailing).

    With ``allow_nil_rows`` a row may be nil (None); it becomes a NaN row. ``limit``: the
    largest magnitude allowed, its unit and what bounds it (``SAMPLE_LIMITS``).

    Raises:
        PydanticCustomError: with type ``bad_request`` (not numbers), ``bad_shape``,
            ``too_large``, ``non_finite`` or ``out_of_range``.
    """
    if isinstance(value, np.ndarray):
        arr = value.astype(np.float64, copy=False)
    else:
        if not isinstance(value, (list, tuple)):
            raise _err("bad_request", f"{field}: expected an array, got {type(value).__name__}")
        if allow_nil_rows and any(row is None for row in value):
            nan_row = [math.nan] * (trailing[0] if trailing else 1)
            value = [nan_row if row is None else row for row in value]
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError):
            raise _err("bad_shape", f"{field}: expected numbers of shape (N, {', '.join(map(str, trailing))}); rows are ragged or not numeric") from None
        if arr.dtype == object:  # pragma: no cover - asarray with dtype float never yields object
            raise _err("bad_request", f"{field}: not numeric")
    expected_ndim = 1 + len(trailing)
    if arr.ndim != expected_ndim or tuple(arr.shape[1:]) != trailing:
        shape_txt = ", ".join(["N", *map(str, trailing)])
        raise _err("bad_shape", f"{field}: expected shape ({shape_txt}), got {tuple(arr.shape)}")
    if arr.shape[0] > MAX_SAMPLES:
        raise _err("too_large", f"{field}: {arr.shape[0]} samples, at most {MAX_SAMPLES} per batch")
    finite = np.isfinite(arr)
    if allow_nil_rows:
        rows_all_nan = np.all(np.isnan(arr), axis=tuple(range(1, arr.ndim)))
        finite = finite | rows_all_nan.reshape((-1,) + (1,) * (arr.ndim - 1))
    if not finite.all():
        bad = np.argwhere(~finite)[0]
        raise _err("non_finite", f"{field}[{', '.join(map(str, bad.tolist()))}] is not finite")
    if limit is not None:
        beyond = np.abs(arr) > limit[0]  # NaN (a nil row) compares False
        if beyond.any():
            bad = np.argwhere(beyond)[0]
            unit = f" {limit[1]}" if limit[1] else ""
            raise _err("out_of_range", f"{field}[{', '.join(map(str, bad.tolist()))}] = {float(arr[tuple(bad)]):.6g}{unit} is beyond {limit[2]} (at most {limit[0]:g}{unit})")
    return arr


class Message(BaseModel):
    """Base: ``v`` must be 1, unknown keys are ignored (forward compatible)."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True, frozen=False)
    v: Literal[1]


class RawBatch(Message):
    """``imu/{device}/raw``: N samples of accelerometer, gyroscope, optional magnetometer."""

    seq: Annotated[int, Field(ge=0, strict=True)]
    t: FloatArray
    acc: FloatArray
    gyr: FloatArray
    mag: FloatArray | None = None
    frame: FrameName | None = None

    @field_validator("t", mode="before")
    @classmethod
    def _t(cls, value: Any) -> FloatArray:
        return as_float_array(value, "t", ())

    @field_validator("acc", "gyr", mode="before")
    @classmethod
    def _vec(cls, value: Any, info: Any) -> FloatArray:
        return as_float_array(value, info.field_name, (3,), limit=SAMPLE_LIMITS[info.field_name])

    @field_validator("mag", mode="before")
    @classmethod
    def _mag(cls, value: Any) -> FloatArray | None:
        if value is None:
            return None
        return as_float_array(value, "mag", (3,), allow_nil_rows=True, limit=SAMPLE_LIMITS["mag"])

    @model_validator(mode="after")
    def _consistent(self) -> RawBatch:
        n = self.t.shape[0]
        if n < 1:
            raise _err("bad_shape", "t: a batch needs at least one sample")
        for name in ("acc", "gyr", "mag"):
            arr = getattr(self, name)
            if arr is not None and arr.shape[0] != n:
                raise _err("bad_shape", f"{name}: {arr.shape[0]} rows but t has {n}")
        if n > 1:
            steps = np.diff(self.t)
            if not (steps > 0).all():
                i = int(np.argmax(steps <= 0))
                raise _err("non_monotonic_time", f"t[{i + 1}] = {float(self.t[i + 1])} s is not after t[{i}] = {float(self.t[i])} s")
        return self


_FRAMES = ("FRD", "FLU", "RFU")
_NAN_ROW = [math.nan, math.nan, math.nan]
RawArrays = tuple[int, str | None, FloatArray, FloatArray, FloatArray, FloatArray | None]


def fast_raw_arrays(obj: dict[str, Any]) -> RawArrays | None:
    """The service's fast path for a decoded RawBatch map: ``(seq, frame, t, acc, gyr, mag)``
    when the map is plainly well formed, else None.

    It accepts a subset of what ``RawBatch`` accepts (the same conversions, ``np.array`` with
    float64, and the same shape rules) and checks neither finiteness nor time order: the
    caller runs ``service.core.batch_kernel.check_batch`` on the arrays. Whenever either says
    no, the caller validates with ``RawBatch``, which names the error. ``mag`` nil rows become
    NaN rows, as in ``RawBatch``.
    """
    if obj.get("v") != 1 or type(obj.get("v")) is not int:
        return None
    seq, frame = obj.get("seq"), obj.get("frame")
    t, acc, gyr, mag = obj.get("t"), obj.get("acc"), obj.get("gyr"), obj.get("mag")
    if type(seq) is not int or seq < 0 or (frame is not None and frame not in _FRAMES) or type(t) is not list:
        return None
    n = len(t)
    if not 1 <= n <= MAX_SAMPLES or type(acc) is not list or type(gyr) is not list or len(acc) != n or len(gyr) != n:
        return None
    try:
        ta = np.array(t, dtype=np.float64)
        acc_a = np.array(acc, dtype=np.float64)
        gyr_a = np.array(gyr, dtype=np.float64)
        mag_a = None
        if mag is not None:
            if type(mag) is not list or len(mag) != n:
                return None
            if None in mag:
                mag = [_NAN_ROW if row is None else row for row in mag]
            mag_a = np.array(mag, dtype=np.float64)
    except (ValueError, TypeError):
        return None
    if ta.shape != (n,) or acc_a.shape != (n, 3) or gyr_a.shape != (n, 3) or (mag_a is not None and mag_a.shape != (n, 3)):
        return None
    return seq, frame, ta, acc_a, gyr_a, mag_a


class DeviceInfo(Message):
    """``imu/{device}/info``: model, frame, nominal rate and optional noise hints."""

    model: str = ""
    frame: FrameName = "RFU"
    rate_hz: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    # a noise hint beyond the sensor's range is no sensor's (and 1e300 squared overflows the filters)
    acc_noise_m_s2: Annotated[float, Field(gt=0, le=SAMPLE_LIMITS["acc"][0], allow_inf_nan=False)] | None = None
    gyr_noise_rad_s: Annotated[float, Field(gt=0, le=SAMPLE_LIMITS["gyr"][0], allow_inf_nan=False)] | None = None
    mag_noise_uT: Annotated[float, Field(gt=0, le=SAMPLE_LIMITS["mag"][0], allow_inf_nan=False)] | None = None
    # a project extension (docs/PROTOCOL_NOTES.md): the accelerometer's bias, 1-σ per axis, m/s²
    acc_bias_m_s2: Annotated[float, Field(ge=0, le=SAMPLE_LIMITS["acc"][0], allow_inf_nan=False)] | None = None
    filter: str | None = None
    auto_calibration: bool | None = None
    lat_deg: Annotated[float, Field(ge=-90, le=90)] | None = None
    lon_deg: Annotated[float, Field(ge=-180, le=180)] | None = None
    alt_m: Annotated[float, Field(allow_inf_nan=False)] | None = None


class AttitudeBatch(Message):
    """``imu/{device}/attitude``: one row per (published) input sample."""

    device: str
    seq: int
    t: list[float]
    q: list[Annotated[list[float], Field(min_length=4, max_length=4)]]
    rpy: list[Annotated[list[float], Field(min_length=3, max_length=3)]]
    cov: list[Annotated[list[float], Field(min_length=9, max_length=9)]]
    gyro_bias: Annotated[list[float], Field(min_length=3, max_length=3)]
    gyro_bias_sigma: Annotated[list[float], Field(min_length=3, max_length=3)]
    status: StatusName
    flags: dict[str, bool]
    filter: str

    @model_validator(mode="after")
    def _rows(self) -> AttitudeBatch:
        m = len(self.t)
        if not (len(self.q) == len(self.rpy) == len(self.cov) == m):
            raise _err("bad_shape", "t, q, rpy and cov must have the same number of rows")
        for key in ("mag_calibrated", "mag_used", "at_rest", "accel_disturbed", "mag_disturbed"):
            if key not in self.flags:
                raise _err("bad_request", f"flags: missing {key}")
        return self


class DeviceState(Message):
    """Reply of ``imu/{device}/state``."""

    device: str
    t: float | None
    q: list[float] | None
    rpy: list[float] | None
    cov: list[float] | None
    gyro_bias: list[float] | None
    gyro_bias_sigma: list[float] | None
    status: StatusName
    flags: dict[str, bool]
    filter: str
    aligned_at: float | None
    time_to_align_s: float | None
    samples: int
    batches: int
    rejected: int
    gaps: int
    heading_resets: int = 0  # addition: mekf's heading and level checks since the last (re)start
    level_resets: int = 0
    rest_turns: int = 0  # addition: mekf's rests the field showed turning about the vertical since then
    walking: bool = False  # addition: mekf reads the device as carried by a walker at its latest sample


class CalibrationRecord(Message):
    """Reply of ``imu/{device}/calibration``."""

    device: str
    status: Literal["none", "collecting", "calibrated"]
    model: Literal["hard_iron", "ellipsoid"] | None = None
    hard_iron_uT: list[float] | None = None
    soft_iron: list[list[float]] | None = None
    field_uT: float | None = None
    residual_uT: float | None = None
    coverage: float | None = None
    samples: int | None = None
    revision: int = 0
    updated_unix_s: float | None = None
    collecting: dict[str, Any] | None = None
    source: str | None = None
    fit: str | None = None
    fit_error: float | None = None
    accuracy: int | None = None
    history: list[dict[str, Any]] | None = None


# a soft-iron matrix scales the field by gains near 1 (fits here: 0.5-2); beyond this it is no correction
SOFT_IRON_LIMIT = 1e3
CalibrationAction = Literal["start", "finish", "cancel", "reset", "set", "fit", "rollback"]


class CalibrationCommand(Message):
    """Query payload on ``imu/{device}/calibration``."""

    action: CalibrationAction
    model: Literal["hard_iron", "ellipsoid"] | None = None
    hard_iron_uT: FloatArray | None = None
    soft_iron: FloatArray | None = None
    field_uT: Annotated[float, Field(gt=0, le=SAMPLE_LIMITS["mag"][0], allow_inf_nan=False)] | None = None
    mag: FloatArray | None = None
    store: bool = True
    fit: Literal["hard_iron", "diagonal", "ellipsoid"] | None = None
    revision: Annotated[int, Field(ge=1, strict=True)] | None = None

    @field_validator("hard_iron_uT", mode="before")
    @classmethod
    def _offset(cls, value: Any) -> FloatArray | None:
        if value is None:
            return None
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise _err("bad_shape", f"hard_iron_uT: expected float[3], got {value!r:.60}")
        return as_float_array([value], "hard_iron_uT", (3,), limit=SAMPLE_LIMITS["mag"])[0]

    @field_validator("soft_iron", mode="before")
    @classmethod
    def _matrix(cls, value: Any) -> FloatArray | None:
        if value is None:
            return None
        matrix = as_float_array(value, "soft_iron", (3,), limit=(SOFT_IRON_LIMIT, "", "any soft-iron gain"))
        if matrix.shape != (3, 3):
            raise _err("bad_shape", f"soft_iron: expected float[3][3], got shape {matrix.shape}")
        return matrix

    @field_validator("mag", mode="before")
    @classmethod
    def _mag(cls, value: Any) -> FloatArray | None:
        if value is None:
            return None
        return as_float_array(value, "mag", (3,), limit=SAMPLE_LIMITS["mag"])

    @model_validator(mode="after")
    def _needs(self) -> CalibrationCommand:
        if self.action == "set":
            missing = [k for k in ("model", "hard_iron_uT", "field_uT") if getattr(self, k) is None]
            if missing:
                raise _err("bad_request", f"set: missing {', '.join(missing)}")
            if self.soft_iron is None:
                self.soft_iron = np.eye(3)
            if self.model == "hard_iron" and not np.allclose(self.soft_iron, np.eye(3)):
                raise _err("bad_request", "set: model hard_iron needs soft_iron = identity; use model ellipsoid")
            det = float(np.linalg.det(self.soft_iron))
            if abs(det) < 1e-6:
                raise _err("bad_request", "soft_iron: matrix is singular")
            if det < 0:
                raise _err("bad_request", f"soft_iron: determinant {det:.3g} < 0: a mirror, which no soft iron is (a frame is DeviceInfo's business)")
        if self.action == "fit" and self.mag is None:
            raise _err("bad_request", "fit: missing mag (float[N][3], µT)")
        if self.action == "rollback" and self.revision is None:
            raise _err("bad_request", "rollback: missing revision (int ≥ 1)")
        return self


class ErrorMessage(Message):
    """Error replies and Diagnostics: ``{"v": 1, "error", "message", ...context}``."""

    model_config = ConfigDict(extra="allow")
    error: str
    message: str


class ServiceStatus(Message):
    """Reply of ``aligner/{instance}/status``."""

    instance: str
    version: str
    uptime_s: float
    devices: int
    samples_in: int
    batches_in: int
    batches_rejected: int
    batches_dropped: int
    samples_per_s: float
    per_device: dict[str, dict[str, int]] | None = None


def valid_device(name: str) -> bool:
    """Whether ``name`` is a protocol device name ``[A-Za-z0-9_.-]{1,64}``."""
    return bool(DEVICE_RE.match(name))
