"""Readers for the real recordings in ../shared/data (see its README).

Each returns a ``Recording``-like ``SensorLog``: device-frame arrays in SI units and µT,
one time line, magnetometer rows NaN where the magnetometer had no new sample.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass
class SensorLog:
    """A recording ready to publish.

    Attributes:
        t_s: (N,) strictly increasing, s. acc_m_s2, gyr_rad_s: (N, 3). mag_uT: (N, 3), NaN rows
        where no new sample. frame: protocol frame name of the device axes. name: a label.
    """

    t_s: FloatArray
    acc_m_s2: FloatArray
    gyr_rad_s: FloatArray
    mag_uT: FloatArray
    frame: str
    name: str

    def rows(self, keep: NDArray[np.bool_]) -> SensorLog:
        """The rows where ``keep`` is true (a boolean mask over the samples)."""
        return SensorLog(self.t_s[keep], self.acc_m_s2[keep], self.gyr_rad_s[keep], self.mag_uT[keep], self.frame, self.name)


def _strictly_increasing(log: SensorLog) -> SensorLog:
    keep = np.concatenate([[True], np.diff(log.t_s) > 0])
    if keep.all():
        return log
    return log.rows(keep)


def load_broad(path: Path) -> SensorLog:
    """BROAD trial npz. The IMU axes are a right-handed frame that reads +g up at rest on z;
    any such frame may be labelled FLU (its truth is relative to those same axes)."""
    d = np.load(path)
    return _strictly_increasing(
        SensorLog(
            t_s=d["t_s"].astype(np.float64),
            acc_m_s2=d["acc_m_s2"].astype(np.float64),
            gyr_rad_s=d["gyr_rad_s"].astype(np.float64),
            mag_uT=d["mag_uT"].astype(np.float64),
            frame="FLU",
            name=path.stem,
        )
    )


def raw_table(path: Path, columns: int) -> FloatArray:
    """A space-separated Android log (tyrex), at least ``columns`` columns; column 0 is time, s."""
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.shape[1] < columns:
        raise ValueError(f"{path}: expected at least {columns} columns, got {data.shape[1]}")
    return data


def load_tyrex(folder: Path, calibrated_gyro: bool = False) -> SensorLog:
    """Tyrex Android folder: streams at their own rates merged onto the gyroscope's time line.

    The gyroscope drives the prediction, so its samples define the rows; accelerometer
    values are interpolated linearly to those times; each magnetometer sample is put on the
    first row at or after its own time, and other rows are nil. Raw (uncalibrated) gyro and
    magnetometer unless ``calibrated_gyro``.
    """
    gyr = raw_table(folder / ("gyroscope-calibrated.txt" if calibrated_gyro else "gyroscope.txt"), 4)
    acc = raw_table(folder / "accelerometer.txt", 4)
    mag = raw_table(folder / "magnetometer.txt", 4)
    t = gyr[:, 0]
    keep = (t >= acc[0, 0]) & (t <= acc[-1, 0])
    gyr = gyr[keep]
    t = gyr[:, 0]
    acc_i = np.stack([np.interp(t, acc[:, 0], acc[:, i]) for i in (1, 2, 3)], axis=1)
    mag_rows = np.full((len(t), 3), np.nan)
    idx = np.searchsorted(t, mag[:, 0], side="left")
    inside = idx < len(t)
    mag_rows[idx[inside]] = mag[inside, 1:4]
    return _strictly_increasing(SensorLog(t, acc_i, gyr[:, 1:4].copy(), mag_rows, "RFU", folder.name))


def load_xio(path: Path) -> SensorLog:
    """x-io Fusion example CSV: °/s → rad/s, g → m/s²; repeated magnetometer values (it
    updates at ≈8 Hz) become nil rows. The axes read +1 g up on z at rest: labelled FLU."""
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        next(reader)
        data = np.array([[float(x) for x in row[:10]] for row in reader if row], dtype=np.float64)
    if data.ndim != 2 or data.shape[1] < 10:
        raise ValueError(f"{path}: expected x-io rows of 10 columns (time, gyroscope, accelerometer, magnetometer), got shape {data.shape}")
    mag = data[:, 7:10].copy()
    repeat = np.concatenate([[False], np.all(np.diff(mag, axis=0) == 0.0, axis=1)])
    mag[repeat] = np.nan
    return _strictly_increasing(
        SensorLog(
            t_s=data[:, 0],
            acc_m_s2=data[:, 4:7] * STANDARD_GRAVITY_M_S2,
            gyr_rad_s=np.radians(data[:, 1:4]),
            mag_uT=mag,
            frame="FLU",
            name=path.stem,
        )
    )


def load_recording(path: str | Path) -> SensorLog:
    """Pick the reader by what ``path`` is: ``.npz`` (BROAD), a folder (tyrex), ``.csv`` (x-io)."""
    p = Path(path)
    if p.is_dir():
        return load_tyrex(p)
    if p.suffix == ".npz":
        return load_broad(p)
    if p.suffix == ".csv":
        return load_xio(p)
    raise ValueError(f"{p}: not a BROAD .npz, a tyrex folder or an x-io .csv")


def magnetometer_samples(path: str | Path) -> FloatArray:
    """Every raw magnetometer sample of a recording, µT, device axes, (N, 3): what a ``fit``
    calibration command carries. A tyrex folder's are read from its ``magnetometer.txt`` as
    they are (``load_tyrex`` puts them on the gyroscope's rows, and loses one of two that
    fall between the same two rows); the other formats' are their non-nil rows."""
    p = Path(path)
    if p.is_dir():
        return raw_table(p / "magnetometer.txt", 4)[:, 1:4]
    mag = load_recording(p).mag_uT
    return mag[np.all(np.isfinite(mag), axis=1)]


def android_gyro_bias_rad_s(folder: str | Path) -> FloatArray:
    """Android's own gyro drift estimates from a tyrex ``gyroscope.txt`` (uncalibrated), rad/s,
    device axes, (N, 3); the first row is the bias Android's fusion started the recording from."""
    return raw_table(Path(folder) / "gyroscope.txt", 7)[:, 4:7]


def android_mag_bias_uT(folder: str | Path) -> FloatArray:
    """Android's own hard-iron estimates from a tyrex ``magnetometer.txt``, µT, (N, 3)."""
    return raw_table(Path(folder) / "magnetometer.txt", 7)[:, 4:7]
