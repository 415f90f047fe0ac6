"""Which recordings ``mekf`` reads as carried by a walker, and why (``mekf_kernel._gait``).

    python benchmarks/gait.py [--data ../shared/data]

A walk loads the device once a step, so the specific force's strength is periodic at a step's
lag, and a carried device turns slowly about the horizontal; a hand that shakes a sensor is
periodic too but turns it fast. Two tables:
- per 2.5 s window (every 0.5 s) of each recording, the three things the gait reads, as the
  10th / 50th / 90th percentile: the strength's autocorrelation at its best lag in 0.3-0.8 s,
  the strength's RMS about its mean (m/s²) and the rate about the horizontal (RMS, °/s; the
  vertical taken from the window's mean specific force, the gyro bias not removed);
- the share of each recording's time that ``mekf`` reads as walking (``Mekf.walking``), on
  the recordings as they are and the BROAD trials averaged down to 48 Hz, and on simulated
  phones (a walker, still, waved and tumbled) at 25-200 Hz.
While a device reads as walking, the published tilt carries the acceleration of its walker's
turns (``service.core.mekf``, "A walker's turns"; docs/CONSISTENCY.md, "Session 24").
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.accuracy import FRD_FROM_FRAME, load_trials  # noqa: E402
from benchmarks.sample_rates import decimate  # noqa: E402
from clients.recordings import SensorLog, load_tyrex, load_xio  # noqa: E402
from clients.simulation import SimulatedPhone, simulate, walking  # noqa: E402
from service.core import mekf_kernel as kernel  # noqa: E402
from service.core.mekf import Mekf  # noqa: E402

FloatArray = NDArray[np.float64]


def window_features(log: SensorLog) -> FloatArray:
    """(windows, 3): autocorrelation at the best lag, strength RMS (m/s²), rate about the
    horizontal RMS (°/s), per window of ``kernel.GAIT_BINS`` bins of ``kernel.GAIT_BIN_S``."""
    edges = np.arange(log.t_s[0], log.t_s[-1], kernel.GAIT_BIN_S)
    idx = np.searchsorted(log.t_s, edges)
    count = np.diff(np.append(idx, len(log.t_s)))
    keep = count > 0
    idx, count = idx[keep], count[keep]
    strength = np.add.reduceat(np.linalg.norm(log.acc_m_s2, axis=1), idx) / count
    force = np.add.reduceat(log.acc_m_s2, idx, axis=0) / count[:, None]
    rate = np.add.reduceat(log.gyr_rad_s, idx, axis=0) / count[:, None]
    n, lags = kernel.GAIT_BINS, np.arange(kernel.GAIT_LAG_MIN, kernel.GAIT_LAG_MAX + 1)
    rows = []
    for s in range(0, len(strength) - n, kernel.GAIT_HOP):
        x = strength[s : s + n] - strength[s : s + n].mean()
        s0 = float(x @ x)
        ac = max(float(x[:-k] @ x[k:]) / s0 * n / (n - k) for k in lags) if s0 > 1e-12 else 0.0
        up = force[s : s + n].mean(axis=0)
        up /= max(float(np.linalg.norm(up)), 1e-9)
        w = rate[s : s + n]
        horizontal = w - np.outer(w @ up, up)
        rows.append((ac, np.sqrt(s0 / n), np.degrees(np.sqrt(np.mean(np.sum(horizontal**2, axis=1))))))
    return np.array(rows)


def walking_share(log: SensorLog) -> float:
    """The share of ``log``'s time ``mekf`` reads it as carried by a walker, %."""
    m = FRD_FROM_FRAME[log.frame]
    est = Mekf()
    est.process(log.t_s, log.acc_m_s2 @ m.T, log.gyr_rad_s @ m.T, log.mag_uT @ m.T)
    return 100.0 * est.walking[1] / float(log.t_s[-1] - log.t_s[0])


def simulated(phone: SimulatedPhone, script: str) -> SensorLog:
    if script == "walker":
        attitude, acceleration = walking()
        rec = simulate(phone, 60.0, attitude=attitude, acceleration_ned=acceleration, seed=1)
    else:
        rec = simulate(phone, 60.0, script, seed=1)
    return SensorLog(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT - phone.hard_iron_uT, rec.frame, f"simulated {script}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    args = parser.parse_args()
    trials = load_trials(args.data, quick=False)
    logs = [(t.name, t.log) for t in trials]
    logs += [("tyrex calibration tumble", load_tyrex(args.data / "tyrex" / "calib_mag_Nexus5_d1")), ("x-io example", load_xio(args.data / "xio" / "sensor_data.csv"))]
    logs += [(f"simulated {s}", simulated(SimulatedPhone(), s)) for s in ("walker", "wave")]
    pct = lambda v: " ".join(f"{x:6.2f}" for x in np.percentile(v, [10, 50, 90]))  # noqa: E731
    print("per 2.5 s window, 10th / 50th / 90th percentile: autocorrelation at 0.3-0.8 s | strength RMS, m/s² | rate about the horizontal, RMS °/s")
    for name, log in logs:
        f = window_features(log)
        print(f"  {name:26s} {pct(f[:, 0])} | {pct(f[:, 1])} | {pct(f[:, 2])}")
    print(f"read as walking (autocorrelation > {kernel.GAIT_AC_MIN}, strength RMS > {kernel.GAIT_SD_MIN} m/s², horizontal rate < {np.degrees(kernel.GAIT_SWAY_MAX):.0f} °/s RMS), share of the time:")
    for trial in trials:
        at_48 = f"   averaged to 48 Hz {walking_share(decimate(trial, 50.0, 25.0).log):5.1f} %" if trial.fit_first_s is None else ""
        print(f"  {trial.name:26s} {walking_share(trial.log):5.1f} %{at_48}")
    for name, log in logs[len(trials) : len(trials) + 2]:
        print(f"  {name:26s} {walking_share(log):5.1f} %")
    for rate in (25.0, 50.0, 100.0, 200.0):
        phone = replace(SimulatedPhone(), rate_hz=rate)
        shares = "  ".join(f"{s} {walking_share(simulated(phone, s)):5.1f} %" for s in ("walker", "static", "wave", "tumble"))
        print(f"  simulated at {rate:3.0f} Hz: {shares}")


if __name__ == "__main__":
    main()
