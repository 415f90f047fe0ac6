"""Accuracy at lower sample rates: the BROAD trials decimated to what phones and small IMUs stream.

    python benchmarks/sample_rates.py [--data ../shared/data] [--hz 0,100,50] [--mag-hz 25] [--point] [--drop F]

The BROAD sensor samples at 286 Hz; most phones stream 50-200 Hz and a magnetometer at
10-100 Hz. A filter whose noise model is written per sample rather than per second changes
its tuning with the rate, and one that takes a gyro sample for the rate at its stamp rather
than over the step before it leads by half a step: both show only at a lower rate. This
benchmark decimates each trial and scores ``mekf`` (and VQF when installed, same input) as
``benchmarks/accuracy.py`` does, at each rate in ``--hz`` (``0`` = the recording as it is).

Decimation by ``k = round(286 Hz / hz)``: the gyro and the accelerometer are averaged over
each ``k`` samples and stamped at the last (what a lower-rate IMU's digital low-pass delivers;
``--point`` takes every ``k``-th sample instead, an IMU without one); the magnetometer is the
sample at that stamp on every ``round(hz / mag_hz)``-th row and a nil (NaN) row between; the
truth is the motion capture at the stamp. ``--drop F`` then loses a share ``F`` of the rows at
random (the first kept; seeded, the same rows every run), as a stream that drops samples does.
VQF takes one sample time for the whole stream, so with rows lost its figures are what a
fixed-rate filter makes of such a stream.
The rows are labelled with the rates that gives (IMU
/ magnetometer, Hz: 286 / 6 = 48 Hz for ``--hz 50``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.accuracy import Trial, load_trials, run_ours, run_peer, score  # noqa: E402
from clients.recordings import SensorLog  # noqa: E402


def decimate(trial: Trial, hz: float, mag_hz: float, point: bool = False) -> Trial:
    """``trial`` at about ``hz`` (module docstring); its truth at the new stamps."""
    log = trial.log
    k = max(1, round(1.0 / (hz * float(np.median(np.diff(log.t_s))))))
    n = (len(log.t_s) // k) * k
    last = slice(k - 1, n, k)

    def down(a: np.ndarray) -> np.ndarray:
        return a[last] if point else a[:n].reshape(-1, k, 3).mean(axis=1)

    t = log.t_s[last]
    mag = log.mag_uT[last].copy()
    mag[np.arange(len(t)) % max(1, round(hz / mag_hz)) != 0] = np.nan
    return replace(
        trial,
        log=SensorLog(t, down(log.acc_m_s2), down(log.gyr_rad_s), mag, log.frame, log.name),
        truth_t=t,
        truth_q=trial.truth_q[last],
        mask=trial.mask[last],
    )


def drop_rows(trial: Trial, share: float, seed: int = 0) -> Trial:
    """``trial`` with a share of its rows lost at random (never the first)."""
    keep = np.random.default_rng(seed).random(len(trial.log.t_s)) >= share
    keep[0] = True
    return replace(
        trial,
        log=trial.log.rows(keep),
        truth_t=trial.truth_t[keep],
        truth_q=trial.truth_q[keep],
        mask=trial.mask[keep],
    )


def rates(trial: Trial) -> str:
    """The IMU and magnetometer rates a decimated trial really has, Hz."""
    t = trial.log.t_s
    imu = 1.0 / float(np.median(np.diff(t)))
    return f"{imu:.0f} / {imu * np.isfinite(trial.log.mag_uT[:, 0]).mean():.0f} Hz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--hz", default="0,100,50", help="IMU rates, Hz, comma-separated (0: as recorded)")
    parser.add_argument("--mag-hz", type=float, default=25.0, help="magnetometer rate of the decimated runs, Hz")
    parser.add_argument("--point", action="store_true", help="take every k-th sample instead of averaging over k")
    parser.add_argument("--drop", type=float, default=0.0, metavar="F", help="then lose this share of the rows at random")
    args = parser.parse_args()
    trials = [t for t in load_trials(args.data, quick=False) if t.fit_first_s is None]  # BROAD only
    if not trials:
        raise SystemExit(f"sample_rates.py: no BROAD trials under {args.data}")
    print(f"{'rate':>20s} {'recording':24s} {'mekf °':>7s} {'heading °':>10s} {'incl °':>7s} {'in 2σ %':>8s} {'NEES':>6s} {'vqf °':>7s}")
    for hz in (float(h) for h in args.hz.split(",")):
        ours, peers = [], []
        for trial in trials:
            d = trial if hz <= 0 else decimate(trial, hz, args.mag_hz, args.point)
            label = "as recorded" if hz <= 0 else rates(d)
            if args.drop > 0:
                d = drop_rows(d, args.drop)
                label += f", {args.drop:.0%} lost"
            q, cov, _ = run_ours("mekf", d.log)
            s = score(d, q, cov)
            peer = run_peer("vqf", d.log)
            v = score(d, peer[0])["total"] if peer is not None else float("nan")
            ours.append(s["total"])
            peers.append(v)
            print(f"{label:>20s} {trial.name:24s} {s['total']:7.2f} {s['heading']:10.2f} {s['incl']:7.2f} {s['in2sigma']:8.1f} {s['nees']:6.2f} {v:7.2f}", flush=True)
        ratio = np.array(ours) / np.array(peers)
        print(f"{label:>20s} mean total RMSE: mekf {np.mean(ours):.2f}°, vqf {np.mean(peers):.2f}°; mekf / vqf at most {np.max(ratio):.2f}", flush=True)


if __name__ == "__main__":
    main()
