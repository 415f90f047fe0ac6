"""Service settings: a pydantic record, loadable from a JSON or TOML file, CLI overrides on top."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import tomllib
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.core.device import AlignmentThresholds, CalibrationGates, DeviceDefaults
from service.core.mekf import MekfParams
from service.core.paper_filter import PaperFilterParams
from service.core.params import SensorParams
from service.zenoh_config import DEFAULT_MAX_DEVICES

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def default_store_path() -> Path:
    """``$XDG_DATA_HOME/imu-aligner/calibrations.sqlite3`` (``~/.local/share`` by default)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "imu-aligner" / "calibrations.sqlite3"


def default_instance() -> str:
    """Host name, restricted to the characters a key chunk may safely carry."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:64] or "aligner"


class FilterSettings(BaseModel):
    """Filter defaults (DeviceInfo hints override the three noise values and ``acc_bias_m_s2``
    per device).

    The noise values, ``acc_bias_m_s2`` (``SensorParams``) and ``max_gap_s`` apply to every
    estimator; the others are the ``paper`` estimator's (``mekf`` keeps the defaults of
    ``MekfParams``).
    """

    model_config = ConfigDict(extra="forbid")
    default_filter: Literal["paper", "mekf"] = "mekf"
    default_frame: Literal["FRD", "FLU", "RFU"] = "RFU"
    acc_noise_m_s2: float = Field(0.02, gt=0)
    gyr_noise_rad_s: float = Field(0.005, gt=0)
    mag_noise_uT: float = Field(0.5, gt=0)
    acc_bias_m_s2: float = Field(0.0, ge=0)
    bias_prior_deg_s: float = Field(1.0, gt=0)
    bias_random_walk_rad_s2: float = Field(1e-4, gt=0)
    init_window_s: float = Field(0.5, ge=0)
    rest_gyro_std_rad_s: float = Field(0.02, gt=0)
    accel_disturbance_m_s2: float = Field(1.0, gt=0)
    max_gap_s: float = Field(0.5, gt=0)
    aligned_roll_pitch_sigma_deg: float = Field(0.1, gt=0)
    aligned_yaw_sigma_deg: float = Field(2.0, gt=0)
    aligned_gyro_bias_sigma_deg_s: float = Field(0.05, gt=0)
    pitch_guard_deg: float = Field(80.0, gt=0, le=90)
    # rows per second each device's AttitudeBatches carry at most (0: every input sample's row);
    # the estimator still runs on every sample, and every batch carries at least its last row
    publish_rate_hz: float = Field(0.0, ge=0, allow_inf_nan=False)


# ``[mekf]``: any of ``MekfParams``' own settings (not the device's noise, bias and gap, which
# ``[filter]`` sets for every estimator, nor the plausible field range, ``[calibration]``'s), in
# its units (SI, angles in rad). These may be 0: the two checks' durations (0: the check is off),
# the magnetometer's delay and its σ (σ 0: the delay is held at ``mag_delay_s``), the error
# budget's three terms (0: left out of the published covariance) and ``mag_dip_sigmas`` (0: the
# dip gate is ``mag_dip_limit_rad`` alone); every other value must be above 0
_DEVICE_SETTINGS = {f.name for f in dataclass_fields(SensorParams)} - {"mag_norm_limit", "mag_dip_limit_rad"}
MEKF_SETTINGS = tuple(f.name for f in dataclass_fields(MekfParams) if f.name not in _DEVICE_SETTINGS)
MEKF_MAY_BE_ZERO = frozenset({"mag_fault_s", "level_fault_s", "mag_delay_s", "mag_delay_sigma_s", "budget_gyr_scale_error", "budget_rotation_walk", "budget_mag_heading_rad", "mag_dip_sigmas"})


class CalibrationSettings(BaseModel):
    """Quality gates for ``finish`` (see ``CalibrationGates``)."""

    model_config = ConfigDict(extra="forbid")
    min_samples: int = Field(100, ge=4)
    min_coverage: float = Field(0.6, ge=0, le=1)
    max_fit_error: float = Field(0.08, gt=0)
    min_accuracy: int = Field(2, ge=0, le=3)
    max_wmm_field_error: float = Field(0.25, gt=0)
    max_wmm_inclination_error_deg: float = Field(10.0, gt=0)
    min_field_uT: float = Field(15.0, gt=0)
    max_field_uT: float = Field(100.0, gt=0)
    max_collect_samples: int = Field(60000, ge=100)
    auto: bool = False
    auto_per_region: int = Field(4, ge=1)
    auto_refit_samples: int = Field(200, ge=10)
    auto_improvement: float = Field(0.7, gt=0, le=1)
    auto_max_age_s: float = Field(120.0, gt=0)
    auto_misfit_s: float = Field(5.0, gt=0)


class ServiceSettings(BaseModel):
    """Everything ``imu-aligner serve`` can be told."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["router", "peer", "client"] | None = None  # None: the zenoh config file's, else router
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_LISTEN])
    connect: list[str] = Field(default_factory=list)
    zenoh_config: Path | None = None
    imu_prefix: str = "imu"
    aligner_prefix: str = "aligner"
    instance: str = Field(default_factory=default_instance)
    store: Path = Field(default_factory=default_store_path)
    queue_batches: int = Field(10000, ge=1)
    diagnostics_per_s: float = Field(20.0, gt=0)
    gyro_bias_save_s: float = Field(60.0, gt=0)  # how often the well-known gyro biases are saved
    # (index, count): this instance serves the devices whose CRC-32 of the name modulo count is
    # index (``bus.shard_of``); every instance on the bus gets the same count and its own index.
    # "auto": a pool of every instance started with "auto" (liveliness ``{aligner_prefix}/*/pool``)
    # shares the devices by rendezvous hashing (``bus.pool_owner``); when one stops or fails,
    # the others take its devices over, and when it comes back it gets them back
    shard: tuple[int, int] | Literal["auto"] = (0, 1)
    forget_after_s: float = Field(3600.0, ge=0)  # a device silent this long is forgotten (AlignerService._forget_silent); 0: never
    # the most devices in memory: a new one beyond makes room by forgetting those silent for
    # 10 s, else it is refused ``overloaded`` (AlignerService._room_for)
    max_devices: int = Field(DEFAULT_MAX_DEVICES, ge=1)
    filter: FilterSettings = Field(default_factory=FilterSettings)
    calibration: CalibrationSettings = Field(default_factory=CalibrationSettings)
    mekf: dict[str, float] = Field(default_factory=dict)  # MEKF_SETTINGS: MekfParams' defaults otherwise

    @field_validator("mekf")
    @classmethod
    def _mekf(cls, value: dict[str, float]) -> dict[str, float]:
        for name, v in value.items():
            if name not in MEKF_SETTINGS:
                raise ValueError(f"[mekf] {name!r} is not a setting of mekf; it has {', '.join(MEKF_SETTINGS)} (service/core/mekf.py, MekfParams)")
            if not math.isfinite(v) or v < 0 or (v == 0 and name not in MEKF_MAY_BE_ZERO):
                raise ValueError(f"[mekf] {name} = {v!r}: needs a finite value above 0" + (" (or 0)" if name in MEKF_MAY_BE_ZERO else ""))
        return value

    @field_validator("shard")
    @classmethod
    def _shard(cls, value: tuple[int, int] | Literal["auto"]) -> tuple[int, int] | Literal["auto"]:
        if value == "auto":
            return value
        index, count = value
        if count < 1 or not 0 <= index < count:
            raise ValueError(f"shard {index}/{count}: needs count ≥ 1 and 0 ≤ index < count")
        return value

    @classmethod
    def from_file(cls, path: str | Path) -> ServiceSettings:
        """Load a ``.json`` or ``.toml`` settings file."""
        p = Path(path)
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
        return cls.model_validate(data)

    def device_defaults(self) -> DeviceDefaults:
        """The core's per-device defaults from these settings."""
        f, c = self.filter, self.calibration
        # a plausible Earth field is one definition, for the calibration gate and the estimators
        sensor = {
            "acc_noise_m_s2": f.acc_noise_m_s2,
            "gyr_noise_rad_s": f.gyr_noise_rad_s,
            "mag_noise_uT": f.mag_noise_uT,
            "acc_bias_m_s2": f.acc_bias_m_s2,
            "max_gap_s": f.max_gap_s,
            "earth_field_min_uT": c.min_field_uT,
            "earth_field_max_uT": c.max_field_uT,
        }
        return DeviceDefaults(
            filter_params=PaperFilterParams(
                **sensor,
                bias_prior_rad_s=math.radians(f.bias_prior_deg_s),
                bias_random_walk_rad_s2=f.bias_random_walk_rad_s2,
                init_window_s=f.init_window_s,
                rest_gyro_std_rad_s=f.rest_gyro_std_rad_s,
                accel_disturbance_m_s2=f.accel_disturbance_m_s2,
            ),
            # the sensor noise and the gap are the device's, whichever estimator runs; the rest
            # of mekf's settings are its own defaults (service.core.mekf.MekfParams) but where
            # the settings' [mekf] says otherwise
            mekf_params=MekfParams(**sensor, **self.mekf),
            thresholds=AlignmentThresholds(
                roll_pitch_sigma_deg=f.aligned_roll_pitch_sigma_deg,
                yaw_sigma_deg=f.aligned_yaw_sigma_deg,
                gyro_bias_sigma_deg_s=f.aligned_gyro_bias_sigma_deg_s,
                pitch_guard_deg=f.pitch_guard_deg,
            ),
            gates=CalibrationGates(
                min_samples=c.min_samples,
                min_coverage=c.min_coverage,
                max_fit_error=c.max_fit_error,
                min_accuracy=c.min_accuracy,
                max_wmm_field_error=c.max_wmm_field_error,
                max_wmm_inclination_error_deg=c.max_wmm_inclination_error_deg,
                field_range_uT=(c.min_field_uT, c.max_field_uT),
                max_collect_samples=c.max_collect_samples,
                auto=c.auto,
                auto_per_region=c.auto_per_region,
                auto_refit_samples=c.auto_refit_samples,
                auto_improvement=c.auto_improvement,
                auto_max_age_s=c.auto_max_age_s,
                auto_misfit_s=c.auto_misfit_s,
            ),
            frame=f.default_frame,
            filter=f.default_filter,
            publish_rate_hz=f.publish_rate_hz,
        )
