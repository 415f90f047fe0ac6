"""Covariance consistency of ``mekf`` per axis, and what the magnetometer says against the truth.

    python benchmarks/consistency.py [--data ../shared/data] [--set NAME=VALUE ...] [--field] [--aligned]

Per recording (the BROAD trials and tyrex, scored as ``benchmarks/accuracy.py`` scores them):
the share of samples whose roll, pitch and yaw error lies within 2σ of the published covariance
(each axis, and all three together: the accuracy table's ``in 2σ %``), the RMS error and the
RMS published σ per axis, °; for tyrex a second row, ``tyrex ·fit 20 s-``, with the phone →
marker rotation fitted on 20 s to the end instead of the first 10 s: the cold start's own
errors, which the published σ has to cover as they happen, without the offset the first
seconds' fit carries into every later sample (docs/CONSISTENCY.md, "Checked in session 25").
``--set`` replaces ``MekfParams`` settings for this run (floats;
for example ``--set budget_rotation_walk=0.0015``), so a change to the error budget or to the
filter can be measured before it is made; the estimate and the table of ``accuracy.py`` are
unchanged by the budget's settings (``budget_*``), which only shape the published covariance
(and, through the dip gate, which reads the field's dip through the published tilt, little else).

``--field`` adds, per BROAD trial, the heading of the measured field in the *true* NED frame
(the raw field rotated by the motion-capture attitude): its median over each 20 s, and its
spread over the motion phases, as measured and moved back to its time stamp by the
magnetometer delay ``mekf`` learned on the trial. A constant is the local declination; what moves with the motion
is heading error the magnetometer brings into any filter that trusts it, which a consistent
yaw σ has to cover. For tyrex (whose truth is the marker's, so the phone → marker rotation comes
from the filter started from Android's bias, fitted on 20 s to the end) it prints the field's
heading per second over the first 12 s and its mean over the scoring fit's first 10 s against
later: what a cold start has to learn the gyro bias from (docs/CONSISTENCY.md); once with the
field as the accuracy benchmark feeds ``mekf`` (Android's starting offset), once as it feeds
``mekf·cal`` (the service's own fit of the phone's calibration recording).

``--aligned`` adds, per BROAD trial, what ``aligned`` means against the truth: the samples whose
published covariance and bias σ meet the default alignment thresholds (``AlignmentThresholds``,
the protocol's 0.1° / 2° / 0.05 °/s), their share of the rest and of the motion phases, and
their true error (median and 95th percentile, roll / pitch / yaw, °) beside their RMS published
σ. Then, for each rest phase, the tilt of the specific force itself against the true vertical
(its mean over the rest, less 0.5 s at either end): a bound no filter that levels on this
accelerometer can do better than, since a tilt and an accelerometer bias look the same at rest.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.accuracy import (  # noqa: E402
    ENU_FROM_NED,
    TYREX,
    Trial,
    at_truth,
    fit_body_rotation,
    held_mag,
    load_trials,
    own_calibration,
    rpy_errors,
    run_ours,
    to_enu_sensor,
    truth_index,
    with_own_calibration,
)
from clients.recordings import android_gyro_bias_rad_s  # noqa: E402
from service.core.device import AlignmentThresholds, DeviceDefaults, make_filter  # noqa: E402
from service.core.mekf import Mekf, MekfParams  # noqa: E402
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


def consistency_rows(trial: Trial, defaults: DeviceDefaults) -> list[str]:
    """The trial's row; for tyrex a second one with the phone → marker rotation fitted on 20 s
    to the end instead of the first seconds (``tyrex ·fit 20 s-``): the cold start's own
    errors against a reference its first seconds do not set (neither is the truth: both fit
    the filter's output; the first is the issue's)."""
    q, cov, _ = run_ours("mekf", trial.log, defaults=defaults)
    q_t, idx = at_truth(trial, q)
    rows = [_row(trial.name, *rpy_errors(trial, q_t, cov[idx]))]
    if trial.fit_first_s is not None:
        q_l = quat_multiply(q[idx], later_body_rotation(trial, q[idx])[None])
        rows.append(_row(f"tyrex ·fit {LATER_FIT_S:.0f} s-", *rpy_errors(trial, q_l, cov[idx])))
    return rows


LATER_FIT_S = 20.0  # tyrex's phone → marker rotation fitted from here to the end, after the start in question


def later_body_rotation(trial: Trial, q_at_truth: np.ndarray) -> np.ndarray:
    """The phone → marker rotation of ``q_at_truth`` (the estimate at the truth times) fitted on
    ``LATER_FIT_S`` to the end, instead of the first seconds as the accuracy benchmark does."""
    return fit_body_rotation(q_at_truth, trial.truth_q, (trial.truth_t - trial.truth_t[0]) > LATER_FIT_S)


def _row(name: str, e: np.ndarray, sig: np.ndarray, use: np.ndarray) -> str:
    inside = np.abs(e[use]) <= 2.0 * sig[use]
    per_axis = " ".join(f"{v:5.1f}" for v in 100.0 * inside.mean(axis=0))
    err = " ".join(f"{v:5.2f}" for v in np.degrees(np.sqrt(np.mean(e[use] ** 2, axis=0))))
    sigma = " ".join(f"{v:5.2f}" for v in np.degrees(np.sqrt(np.mean(sig[use] ** 2, axis=0))))
    return f"{name:24s} {100.0 * inside.mean():5.1f}   {per_axis}   {err}   {sigma}"


def learned_mag_delay_s(trial: Trial) -> float:
    """The magnetometer delay ``mekf`` has learned by the end of the recording, s."""
    m = FRD_FROM_FRAME[trial.log.frame]
    est = Mekf()
    est.process(trial.log.t_s, trial.log.acc_m_s2 @ m.T, trial.log.gyr_rad_s @ m.T, trial.log.mag_uT @ m.T)
    return est.mag_delay_s


def field_heading_deg(trial: Trial, truth_q_enu_sensor: np.ndarray, delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(heading of the measured field in the true NED frame, °; seconds from the start; which
    truth samples had a field) for truth ``truth_q_enu_sensor`` (sensor → ENU) at the truth
    times; ``delay_s``: the field moved back to its time stamp first, ``m - Δ ω × m``."""
    m = FRD_FROM_FRAME[trial.log.frame]
    k = truth_index(trial)
    raw = trial.log.mag_uT - delay_s * np.cross(trial.log.gyr_rad_s, trial.log.mag_uT)
    mag = held_mag(raw)[k] @ m.T
    q_ned_frd = quat_multiply(quat_multiply(quat_conjugate(ENU_FROM_NED)[None], truth_q_enu_sensor), quat_conjugate(matrix_to_quat(m))[None])
    ok = np.all(np.isfinite(q_ned_frd), axis=1) & np.all(np.isfinite(mag), axis=1)
    mn = np.einsum("nij,nj->ni", quat_to_matrix(q_ned_frd[ok]), mag[ok])
    return np.degrees(np.arctan2(mn[:, 1], mn[:, 0])), trial.truth_t[ok] - trial.log.t_s[0], ok


def field_row(trial: Trial) -> str:
    """The field's heading in the true NED frame: median per 20 s, spread over the motion."""
    heading, t, ok = field_heading_deg(trial, trial.truth_q)
    medians = [f"{np.median(heading[(t >= a) & (t < a + 20)]):+5.1f}" for a in range(0, int(t[-1]) - 5, 20) if np.any((t >= a) & (t < a + 20))]
    moving = trial.mask[ok]
    delay = learned_mag_delay_s(trial)
    moved, _, ok_d = field_heading_deg(trial, trial.truth_q, delay)
    return f"{trial.name:24s} {' '.join(medians)}   sd in motion {heading[moving].std():5.2f}°, {moved[trial.mask[ok_d]].std():5.2f}° moved back by the learned {delay * 1e3:4.1f} ms"


def tyrex_field_rows(trial: Trial, start_bias_rad_s: np.ndarray) -> list[str]:
    """The same for tyrex, whose truth is the marker's: the phone → marker rotation is taken
    from the filter started from Android's bias, fitted on 20 s to the end (after its start,
    whose heading is what is in question), so the later mean is near zero by construction and
    the first seconds show how the field's heading moved against the later reference."""
    q, _, _ = run_ours("mekf", trial.log, start_bias_rad_s)
    c = later_body_rotation(trial, q[truth_index(trial)])
    heading, t, _ = field_heading_deg(trial, quat_multiply(trial.truth_q, quat_conjugate(c)[None]))
    per_s = " ".join(f"{np.median(heading[(t >= a) & (t < a + 1)]):+5.1f}" for a in range(12))
    fit_s = trial.fit_first_s or 0.0
    first, after = np.mean(heading[t < fit_s]), np.mean(heading[t >= fit_s])
    return [f"{trial.name:24s} median per second over the first 12 s: {per_s}", f"{'':24s} mean over the first {fit_s:.0f} s {first:+5.2f}, after {after:+5.2f}, sd {heading.std():4.2f}°"]


def aligned_rows(trial: Trial, defaults: DeviceDefaults) -> list[str]:
    """What the default alignment thresholds mean on ``trial`` against its truth (``--aligned``),
    and the share of the rest's errors within 2σ."""
    m = FRD_FROM_FRAME[trial.log.frame]
    log = trial.log
    out = make_filter("mekf", defaults).process(log.t_s, log.acc_m_s2 @ m.T, log.gyr_rad_s @ m.T, log.mag_uT @ m.T)
    assert out.q is not None and out.cov_rad2 is not None
    q_t, idx = at_truth(trial, to_enu_sensor(out.q, log.frame))
    e, sig, _ = rpy_errors(trial, q_t, out.cov_rad2[idx])
    thr = AlignmentThresholds()
    limits = np.radians([thr.roll_pitch_sigma_deg, thr.roll_pitch_sigma_deg, thr.yaw_sigma_deg])
    ok = np.all(np.isfinite(e), axis=1)
    aligned = ok & np.all(sig < limits, axis=1) & np.all(out.bias_sigma_rad_s[idx] < np.radians(thr.gyro_bias_sigma_deg_s), axis=1)
    rest, moving = ok & ~trial.mask, ok & trial.mask
    at_rest = f"at rest {100.0 * np.mean(np.abs(e[rest]) <= 2.0 * sig[rest]):5.1f} % in 2σ"
    share = f"{at_rest}; aligned on {100.0 * aligned[rest].mean():5.1f} % of the rest, {100.0 * aligned[moving].mean():4.1f} % of the motion"
    if not aligned.any():
        return [f"{trial.name:24s} {share}"]
    err, s = np.degrees(np.abs(e[aligned])), np.degrees(sig[aligned])
    pct = " / ".join(f"{np.percentile(err[:, i], 50):.2f} {np.percentile(err[:, i], 95):.2f}" for i in range(3))
    sigma = " / ".join(f"{v:.3f}" for v in np.sqrt(np.mean(s**2, axis=0)))
    rows = [f"{trial.name:24s} {share}; error p50 p95 {pct}; RMS σ {sigma}; in 2σ {100.0 * np.mean(err <= 2.0 * s):4.1f} %"]
    # the specific force's own tilt against the true vertical, per rest phase
    k = truth_index(trial)
    still = ~trial.mask & np.all(np.isfinite(trial.truth_q), axis=1)
    edges = np.flatnonzero(np.diff(still.astype(np.int8))) + 1
    for seg in np.split(np.arange(len(still)), edges):
        t = log.t_s[k[seg]]
        seg = seg[(t > t[0] + 0.5) & (t < t[-1] - 0.5)]
        if len(seg) == 0 or not still[seg].all() or log.t_s[k[seg[-1]]] - log.t_s[k[seg[0]]] < 5.0:
            continue
        up = np.einsum("nji,j->ni", quat_to_matrix(trial.truth_q[seg]), np.array([0.0, 0.0, 1.0])).mean(axis=0)  # true up in sensor axes (ENU truth)
        f = log.acc_m_s2[k[seg]].mean(axis=0)
        tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(up, f)), float(up @ f)))
        rows.append(f"{'':24s} rest {log.t_s[k[seg[0]]] - log.t_s[0]:5.1f}-{log.t_s[k[seg[-1]]] - log.t_s[0]:5.1f} s: the specific force's mean is {tilt:.2f}° off the true vertical")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a MekfParams setting for this run (repeatable)")
    parser.add_argument("--field", action="store_true", help="also the field's heading in the true NED frame per trial")
    parser.add_argument("--aligned", action="store_true", help="also what the default alignment thresholds mean against the truth per BROAD trial")
    args = parser.parse_args()
    defaults = DeviceDefaults(mekf_params=parse_sets(args.set))
    trials = load_trials(args.data, quick=False)
    if args.set:
        print("settings: " + ", ".join(args.set))
    print(f"{'recording':24s} {'in 2σ %':>7s}   {'roll / pitch / yaw in 2σ %':>17s}   {'RMS error r/p/y °':>17s}   {'RMS σ r/p/y °':>17s}")
    for trial in trials:
        print("\n".join(consistency_rows(trial, defaults)), flush=True)
    if args.field:
        print("the measured field's heading in the true NED frame, °: median per 20 s (from the start), and its spread over the motion phases")
        for trial in trials:
            if trial.fit_first_s is None:
                print(field_row(trial), flush=True)
            else:
                bias = android_gyro_bias_rad_s(args.data / TYREX)[0]
                print("\n".join(tyrex_field_rows(trial, bias)), flush=True)
                # the same field calibrated by the service's own fit of the phone (accuracy.py's mekf·cal)
                own = replace(with_own_calibration(args.data, trial, own_calibration(args.data)[0]), name="tyrex_texting·cal")
                print("\n".join(tyrex_field_rows(own, bias)), flush=True)
    if args.aligned:
        print("where the published covariance meets the default alignment thresholds, against the truth (roll / pitch / yaw, °)")
        for trial in trials:
            if trial.fit_first_s is None:
                print("\n".join(aligned_rows(trial, defaults)), flush=True)


if __name__ == "__main__":
    main()
