"""Slow turns from a cold start that the rest detector can take for rest.

    python benchmarks/slow_turns.py [--seeds 3] [--duration-s 30]

A calibrated S5-like phone (``clients.simulation``), streamed through a ``Device`` as the
service runs it from a cold start (gyro bias unknown, prior 5 °/s), turned slowly:
- ``rocked roll`` / ``rocked pitch`` / ``rocked yaw``: ±6° at 0.5 rad/s (3 °/s at most) about
  one axis. Near either end of a swing the device turns so slowly that it can read at rest;
- ``turning yaw R``: about the vertical at a constant R °/s, a turntable or a slow vehicle.
Per scenario and seed, from 3 s on: the largest and the RMS tilt and yaw error (°), the share of
rows within 2σ of the published σ (tilt: roll and pitch each; yaw), the share of rows at rest
and ``aligned``, and the rows ``aligned`` with the tilt more than 1° off or the yaw more than 3σ
and 1° off (what an INS would start from wrongly).

Session 22 fixed the rocked roll and pitch (a rest's turn as a floor on the bias's variance,
``service.core.mekf``, "Rest"). The turns about the vertical are open: the specific force does
not see them, the field is too noisy to see a turn of a few °/s within the second a rest takes,
and the at-rest updates take the rate for the z bias (docs/CONSISTENCY.md, "Session 22").
Session 23: the published yaw σ carries the heading's lag behind the field ("A heading held
wrong"), and the field's heading fitted over a rest refutes a rest that turns about the
vertical ("A rest turning about the vertical"): the turning phones' yaw is within 2.1°.
Session 25: a rest too short for that fit leaves the bias along the vertical as uncertain as
the field left it, and after a refutation later rests publish it no better than their own fit
bounds it ("After a rest too short for the field"): the phone rocked about the vertical is
within 7.8-11.7° (22-27° before), 20-21 of its rows ``aligned`` wrongly.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.faults import calibrated_device, stream  # noqa: E402
from clients.simulation import SimulatedPhone, simulate  # noqa: E402
from service.core.rotations import euler_to_quat, heading_and_tilt, quat_conjugate, quat_multiply, quat_to_euler, wrap_angle  # noqa: E402

FloatArray = NDArray[np.float64]
BASE_RPY_DEG = (0.3, 0.46, 25.0)
SCENARIOS = ("rocked roll", "rocked pitch", "rocked yaw", "turning yaw 0.5", "turning yaw 2")


def attitude(scenario: str) -> Callable[[FloatArray], FloatArray]:
    """The scenario's truth, ``q_ned_from_body(t)``."""

    def at(t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        rpy = [np.full_like(t, math.radians(v)) for v in BASE_RPY_DEG]
        if scenario.startswith("rocked"):
            rpy[("roll", "pitch", "yaw").index(scenario.split()[1])] += math.radians(6.0) * np.sin(0.5 * t)
        else:
            rpy[2] += math.radians(float(scenario.split()[2])) * t
        return euler_to_quat(rpy[0], rpy[1], rpy[2])

    return at


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration-s", type=float, default=30.0)
    args = ap.parse_args()
    phone = SimulatedPhone()
    print("mekf from a cold start, a calibrated simulated S5 turned slowly; from 3 s on (°, %)")
    for scenario in SCENARIOS:
        for seed in range(args.seeds):
            rec = simulate(phone, args.duration_s, seed=seed, attitude=attitude(scenario))
            t, q, cov, status, flags = stream(calibrated_device(phone), rec)
            yaw, tilt = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
            e_rpy = np.degrees(np.abs(np.stack([tilt, yaw], axis=1)))  # the tilt's and the yaw's error
            rp = np.degrees(np.abs(quat_to_rp_error(q, rec.truth_q)))
            sig = np.degrees(np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]], axis=1)))
            late = t - t[0] >= 3.0
            aligned = np.array([s == "aligned" for s in status])
            rest = np.array([f["at_rest"] for f in flags])
            bad = aligned & ((e_rpy[:, 0] > 1.0) | ((e_rpy[:, 1] > 3.0 * sig[:, 2]) & (e_rpy[:, 1] > 1.0)))
            in_tilt = float(np.mean((rp[late] <= 2.0 * sig[late, :2]).all(axis=1)) * 100)
            in_yaw = float(np.mean(e_rpy[late, 1] <= 2.0 * sig[late, 2]) * 100)
            print(
                f"{scenario:16s} seed {seed}  tilt max {e_rpy[late, 0].max():5.2f} rms {math.sqrt(np.mean(e_rpy[late, 0] ** 2)):5.2f}"
                f"  yaw max {e_rpy[late, 1].max():6.2f} rms {math.sqrt(np.mean(e_rpy[late, 1] ** 2)):6.2f}"
                f"  in 2σ tilt {in_tilt:5.1f} yaw {in_yaw:5.1f}  at rest {rest.mean() * 100:5.1f}  aligned {aligned.mean() * 100:5.1f}"
                f"  aligned wrongly {int(bad.sum()):5d} rows"
            )


def quat_to_rp_error(q: FloatArray, truth_q: FloatArray) -> FloatArray:
    """Roll and pitch error (rad, (N, 2)) of ``q`` against ``truth_q``, wrapped."""
    return np.asarray(wrap_angle(quat_to_euler(q)[:, :2] - quat_to_euler(truth_q)[:, :2]))


if __name__ == "__main__":
    main()
