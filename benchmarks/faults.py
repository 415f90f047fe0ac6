"""An attitude the gyro carried wrong: ``mekf``'s level and heading checks, with and without.

    python benchmarks/faults.py [--data ../shared/data] [--glitch-rad-s 30] [--glitch-ms 20]

A knock or a drop beyond the gyro's range, or a rate glitch, turns the estimate by an angle no
covariance foresaw. At rest each sample levels the filter again at once; in motion only the
low-passed specific force can, and the heading only the field. ``mekf``'s two fault checks
(``service.core.mekf``, "A heading the gyro carried wrong" and the level check after it) act
then. Part 1 runs a simulated S5-like phone, calibrated, static and waving, whose gyro reads
``--glitch-rad-s`` too much on every axis for ``--glitch-ms`` from 15 s, through a ``Device``
as the service runs it, with the checks and without them (``level_fault_s`` and
``mag_fault_s`` 0): the true tilt and yaw error against the published 1-σ and the status at a
few times, from 10 s after the glitch on the largest errors and the share within 2σ, and the
rows that read ``aligned`` with the tilt more than 1° or the yaw more than 5° off. Part
2 counts how often each check fires on every recording (BROAD, tyrex with Android's starting
offset and with the service's own calibration), at the defaults and at half their angles (and
twice the level check's strength tolerance), and how often the field showed a rest turning
about the vertical (``mekf_kernel._rest_yaw``; at defaults and at half its σ and rate): a check
that fired there would change the accuracy table, which it does not.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.accuracy import FRD_FROM_FRAME, load_trials, own_calibration, with_own_calibration  # noqa: E402
from clients.simulation import Recording, SimulatedPhone, simulate  # noqa: E402
from schemas.messages import RawBatch  # noqa: E402
from service.core.calibration import MagCalibration  # noqa: E402
from service.core.device import Device, DeviceDefaults, StoredCalibration, make_filter  # noqa: E402
from service.core.mekf import Mekf, MekfParams  # noqa: E402
from service.core.rotations import heading_and_tilt, quat_conjugate, quat_multiply  # noqa: E402

FloatArray = NDArray[np.float64]
GLITCH_AT_S = 15.0


def glitched(rec: Recording, at_s: float, rate_rad_s: float = 30.0, duration_s: float = 0.02) -> Recording:
    """``rec`` with the gyro reading ``rate_rad_s`` too much on every axis for ``duration_s`` from
    ``at_s`` (s from its start): the phone itself never turned."""
    gyr = rec.gyr_rad_s.copy()
    t = rec.t_s - rec.t_s[0]
    gyr[(t >= at_s) & (t < at_s + duration_s)] += rate_rad_s
    return replace(rec, gyr_rad_s=gyr)


def calibrated_device(phone: SimulatedPhone, params: MekfParams | None = None) -> Device:
    """A ``mekf`` device holding ``phone``'s own hard-iron calibration (revision 1)."""
    dev = Device("d", DeviceDefaults(mekf_params=params or MekfParams()))
    dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)
    return dev


def stream(dev: Device, rec: Recording, size: int = 10) -> tuple[FloatArray, FloatArray, FloatArray, list[str], list[dict[str, bool]]]:
    """``rec`` through ``dev`` in RawBatches of ``size``: each row's time, q, covariance (N, 3, 3),
    and each row's batch status and flags."""
    t, q, cov, status, flags = [], [], [], [], []
    for i, start in enumerate(range(0, len(rec.t_s), size)):
        sl = slice(start, start + size)
        att = dev.process(RawBatch(v=1, seq=i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame))
        t.append(np.asarray(att["t"]))
        q.append(np.asarray(att["q"]))
        cov.append(np.asarray(att["cov"]).reshape(-1, 3, 3))
        status += [att["status"]] * len(att["t"])
        flags += [att["flags"]] * len(att["t"])
    return np.concatenate(t), np.concatenate(q), np.concatenate(cov), status, flags


def glitch_rows(rate_rad_s: float, duration_s: float) -> list[str]:
    phone = SimulatedPhone()
    rows = []
    for script, seed, length in (("static", 8, 30.0), ("wave", 4, 40.0)):
        rec = glitched(simulate(phone, length, script, seed=seed), GLITCH_AT_S, rate_rad_s, duration_s)
        for label, params in (("checks", MekfParams()), ("no checks", MekfParams(level_fault_s=0.0, mag_fault_s=0.0))):
            dev = calibrated_device(phone, params)
            t, q, cov, status, _ = stream(dev, rec)
            t = t - t[0]
            heading, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
            e_t, e_y = np.degrees(np.abs(tilt)), np.degrees(np.abs(heading))
            s_t, s_y = np.degrees(np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))), np.degrees(np.sqrt(cov[:, 2, 2]))
            at = [int(np.searchsorted(t, x)) for x in (GLITCH_AT_S + 0.1, GLITCH_AT_S + 1, GLITCH_AT_S + 3, GLITCH_AT_S + 5, GLITCH_AT_S + 10, length - 0.1)]
            cells = "  ".join(f"{t[i]:4.1f} s {e_t[i]:5.1f}/{s_t[i]:4.2f} {e_y[i]:5.1f}/{s_y[i]:4.2f} {status[i]:8s}" for i in at)
            w = t > GLITCH_AT_S + 10
            assert isinstance(dev.filter, Mekf)
            rows.append(f"{script:6s} {label:9s} {cells}")
            within = f"{100 * np.mean(e_t[w] <= 2 * s_t[w]):5.1f} / {100 * np.mean(e_y[w] <= 2 * s_y[w]):5.1f} %"
            off = np.array([s == "aligned" for s in status]) & ((e_t > 1.0) | (e_y > 5.0))
            rows.append(
                f"{'':16s} from {GLITCH_AT_S + 10:.0f} s: tilt max {e_t[w].max():5.2f}°, yaw max {e_y[w].max():5.2f}°, within 2σ {within};"
                f" leveled {dev.filter.level_resets[0]}, heading taken {dev.filter.heading_resets[0]}; read aligned while tilt > 1° or yaw > 5° off: {int(off.sum())} rows"
            )
    return rows


def recording_rows(data: Path) -> list[str]:
    trials = load_trials(data, False)
    trials.append(replace(with_own_calibration(data, trials[-1], own_calibration(data)[0]), name="tyrex_texting·cal"))
    half = MekfParams(
        level_fault_sigmas=3.0,
        level_fault_min_rad=math.radians(7.5),
        level_fault_norm=0.1,
        mag_fault_sigmas=3.0,
        mag_fault_min_rad=math.radians(12.5),
        rest_yaw_sigmas=2.5,
        rest_yaw_rate_rad_s=math.radians(0.05),
    )
    rows = []
    for trial in trials:
        m = FRD_FROM_FRAME[trial.log.frame]
        counts = []
        for params in (MekfParams(), half):
            est = make_filter("mekf", DeviceDefaults(mekf_params=params))
            assert isinstance(est, Mekf)
            est.process(trial.log.t_s, trial.log.acc_m_s2 @ m.T, trial.log.gyr_rad_s @ m.T, trial.log.mag_uT @ m.T)
            counts.append(f"{est.level_resets[0]:3d} {est.heading_resets[0]:3d} {est.yaw_turns[0]:3d}")
        rows.append(f"{trial.name:24s} {counts[0]:>14s}   {counts[1]:>14s}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--glitch-rad-s", type=float, default=30.0)
    parser.add_argument("--glitch-ms", type=float, default=20.0)
    args = parser.parse_args()
    print(f"a gyro glitch of {args.glitch_rad_s:g} rad/s on every axis for {args.glitch_ms:g} ms at {GLITCH_AT_S:g} s; per time: tilt error / tilt 1-σ, yaw error / yaw 1-σ (°), status")
    print("\n".join(glitch_rows(args.glitch_rad_s, args.glitch_ms / 1000.0)), flush=True)
    print(
        "\nhow often each check fires per recording (leveled, heading taken, a rest turning about the vertical):"
        " at the defaults (15° and 6σ, 5 %; 25° and 6σ; 5σ and 0.1 °/s), at half (7.5° and 3σ, 10 %; 12.5° and 3σ; 2.5σ and 0.05 °/s)"
    )
    print("\n".join(recording_rows(args.data)))


if __name__ == "__main__":
    main()
