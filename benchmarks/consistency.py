"""Covariance consistency of ``mekf`` per axis, and what the magnetometer says against the truth.

    python benchmarks/consistency.py [--data ../shared/data] [--set NAME=VALUE ...] [--field]

Per recording (the BROAD trials and tyrex, scored as ``benchmarks/accuracy.py`` scores them):
the share of samples whose roll, pitch and yaw error lies within 2σ of the published covariance
(each axis, and all three together: the accuracy table's ``in 2σ %``), the RMS error and the
RMS published σ per axis, °. ``--set`` replaces ``MekfParams`` settings for this run (floats;
for example ``--set budget_rotation_walk=0.0015``), so a change to the error budget or to the
filter can be measured before it is made; the estimate and the table of ``accuracy.py`` are
unchanged by the budget's settings (``budget_*``), which only shape the published covariance.

``--field`` adds, per BROAD trial, the heading of the measured field in the *true* NED frame
(the raw field rotated by the motion-capture attitude): its median over each 20 s, and its
spread over the motion phases. A constant is the local declination; what moves with the motion
is heading error the magnetometer brings into any filter that trusts it, which a consistent
yaw σ has to cover.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.accuracy import ENU_FROM_NED, Trial, at_truth, load_trials, rpy_errors, run_ours  # noqa: E402
from service.core.device import DeviceDefaults  # noqa: E402
from service.core.mekf import MekfParams  # noqa: E402
from service.core.rotations import FRD_FROM_FRAME, matrix_to_quat, quat_conjugate, quat_multiply, quat_to_matrix  # noqa: E402


def parse_sets(items: list[str]) -> MekfParams:
    """``NAME=VALUE`` pairs → ``MekfParams`` with those settings replaced (a clear error for a
    name it does not have)."""
    known = {f.name for f in fields(MekfParams)}
    values: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise SystemExit(f"consistency.py: --set {item!r}: expected NAME=VALUE with NAME one of {sorted(known)}")
        values[name] = float(value)
    return replace(MekfParams(), **values)


def consistency_row(trial: Trial, defaults: DeviceDefaults) -> str:
    q, cov, _ = run_ours("mekf", trial.log, defaults=defaults)
    q_t, idx = at_truth(trial, q)
    e, sig, use = rpy_errors(trial, q_t, cov[idx])
    inside = np.abs(e[use]) <= 2.0 * sig[use]
    per_axis = " ".join(f"{v:5.1f}" for v in 100.0 * inside.mean(axis=0))
    err = " ".join(f"{v:5.2f}" for v in np.degrees(np.sqrt(np.mean(e[use] ** 2, axis=0))))
    sigma = " ".join(f"{v:5.2f}" for v in np.degrees(np.sqrt(np.mean(sig[use] ** 2, axis=0))))
    return f"{trial.name:24s} {100.0 * inside.mean():5.1f}   {per_axis}   {err}   {sigma}"


def field_row(trial: Trial) -> str:
    """The field's heading in the true NED frame: median per 20 s, spread over the motion."""
    m = FRD_FROM_FRAME[trial.log.frame]
    mag = trial.log.mag_uT @ m.T
    q_ned_frd = quat_multiply(quat_multiply(quat_conjugate(ENU_FROM_NED)[None], trial.truth_q), quat_conjugate(matrix_to_quat(m))[None])
    ok = np.all(np.isfinite(q_ned_frd), axis=1) & np.all(np.isfinite(mag), axis=1)
    mn = np.einsum("nij,nj->ni", quat_to_matrix(q_ned_frd[ok]), mag[ok])
    heading = np.degrees(np.arctan2(mn[:, 1], mn[:, 0]))
    t = trial.log.t_s[ok] - trial.log.t_s[0]
    medians = [f"{np.median(heading[(t >= a) & (t < a + 20)]):+5.1f}" for a in range(0, int(t[-1]) - 5, 20) if np.any((t >= a) & (t < a + 20))]
    moving = trial.mask[ok]
    return f"{trial.name:24s} {' '.join(medians)}   sd in motion {heading[moving].std():4.2f}°"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a MekfParams setting for this run (repeatable)")
    parser.add_argument("--field", action="store_true", help="also the field's heading in the true NED frame per BROAD trial")
    args = parser.parse_args()
    defaults = DeviceDefaults(mekf_params=parse_sets(args.set))
    trials = load_trials(args.data, quick=False)
    if args.set:
        print("settings: " + ", ".join(args.set))
    print(f"{'recording':24s} {'in 2σ %':>7s}   {'roll / pitch / yaw in 2σ %':>17s}   {'RMS error r/p/y °':>17s}   {'RMS σ r/p/y °':>17s}")
    for trial in trials:
        print(consistency_row(trial, defaults), flush=True)
    if args.field:
        print("the measured field's heading in the true NED frame, °: median per 20 s (from the start), and its spread over the motion phases")
        for trial in trials:
            if trial.fit_first_s is None:
                print(field_row(trial), flush=True)


if __name__ == "__main__":
    main()
