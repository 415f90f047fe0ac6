"""The first seconds of ``mekf``: the first heading against its published σ.

    python benchmarks/first_heading.py [--phones 60]

The first heading is the field's heading read through the tilt as it stands then, one
accelerometer sample's; through a 68° dip a tilt error δ is a heading error of about 2.5 δ.
``mekf`` gives that heading the variance and the covariances that follow from the tilt's
(``mekf_kernel._heading_taken``), so the accelerometer's leveling corrects it too. Simulated,
calibrated S5-like phones (``clients.simulation``), each with its own attitude (roll and pitch
within ±30°, any yaw), streamed through a ``Device`` as the service runs it:
- ``static``: the phone never moves;
- ``hand``: held in a hand from the first sample: linear acceleration of 0.1-0.5 m/s² per axis
  at 0.5-2 Hz, and the attitude wobbling by up to 3° (tilt) and 6° (yaw);
- ``pushed``: static, but pushed by 0.4 m/s² along its x axis for its first 3 samples (a hand
  putting it down), alternately one way and the other.
Per time from the first sample: the RMS of the true yaw error and of its published 1-σ over
the phones, the share of the phones whose yaw error is within 2σ, the mean normalised squared
yaw error (ideal 1), and the RMS tilt error and tilt 1-σ.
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
from service.core.rotations import euler_to_quat, heading_and_tilt, quat_conjugate, quat_multiply  # noqa: E402

FloatArray = NDArray[np.float64]
TIMES_S = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 3.0)
PUSH_M_S2 = 0.4


def _motion(rng: np.random.Generator, hand: bool) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """A phone's attitude q_ned_from_frd(t) and linear acceleration in NED (m/s²) at times t."""
    rpy0 = np.radians([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-180, 180)])
    phase, freq = rng.uniform(0.0, 2.0 * math.pi, 6), rng.uniform(3.0, 12.0, 6)  # rad, rad/s
    amp = rng.uniform(0.1, 0.5) if hand else 0.0  # m/s²
    wobble = np.array([0.05, 0.05, 0.1]) if hand else np.zeros(3)  # rad

    def attitude(t: FloatArray) -> FloatArray:
        r, p, y = (rpy0[k] + wobble[k] * np.sin(0.3 * freq[k] * t + phase[k]) for k in range(3))
        return euler_to_quat(r, p, y)

    def acceleration(t: FloatArray) -> FloatArray:
        return amp * np.stack([np.sin(freq[3] * t + phase[3]), np.sin(freq[4] * t + phase[4]), 0.5 * np.sin(freq[5] * t + phase[5])], axis=1)

    return attitude, acceleration


def rows(scenario: str, phones: int) -> list[str]:
    """One line per time of ``TIMES_S`` for ``phones`` phones of ``scenario``."""
    yaw, yaw_sigma, tilt, tilt_sigma = (np.empty((phones, len(TIMES_S))) for _ in range(4))
    phone = SimulatedPhone()
    for n in range(phones):
        attitude, acceleration = _motion(np.random.default_rng(100 + n), scenario == "hand")
        rec = simulate(phone, max(TIMES_S) + 0.2, seed=n, attitude=attitude, acceleration_ned=acceleration)
        if scenario == "pushed":
            rec.acc_m_s2[:3, 0] += PUSH_M_S2 if n % 2 == 0 else -PUSH_M_S2
        t, q, cov, _, _ = stream(calibrated_device(phone), rec, size=2)
        heading, tilt_error = heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q)))
        at = np.searchsorted(t - t[0], TIMES_S)
        yaw[n], yaw_sigma[n] = heading[at], np.sqrt(cov[at, 2, 2])
        tilt[n], tilt_sigma[n] = tilt_error[at], np.sqrt(np.maximum(cov[at, 0, 0], cov[at, 1, 1]))
    z = yaw / yaw_sigma
    out = []
    for k, x in enumerate(TIMES_S):

        def rms_deg(a: FloatArray, k: int = k) -> float:
            return math.degrees(math.sqrt(float(np.mean(np.square(a[:, k])))))

        out.append(
            f"{scenario:7s} {x:4.2f} s  yaw error {rms_deg(yaw):5.2f}° σ {rms_deg(yaw_sigma):5.2f}°  within 2σ {100 * np.mean(np.abs(z[:, k]) <= 2):5.1f} %"
            f"  NEES {np.mean(z[:, k] ** 2):5.2f}   tilt error {rms_deg(tilt):5.2f}° σ {rms_deg(tilt_sigma):5.2f}°"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--phones", type=int, default=60, help="phones per scenario")
    args = parser.parse_args()
    print(f"mekf's first seconds, {args.phones} simulated calibrated phones per scenario: RMS over the phones at each time from the first sample (yaw NEES: ideal 1)")
    for scenario in ("static", "hand", "pushed"):
        print("\n".join(rows(scenario, args.phones)), flush=True)


if __name__ == "__main__":
    main()
