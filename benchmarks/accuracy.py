"""Accuracy benchmark: our estimators and the peers on BROAD and the tyrex texting trial.

    python benchmarks/accuracy.py [--data ../shared/data] [--quick] [--no-service]

Prints, per recording and estimator, BROAD's metric (total, heading and inclination RMSE, °),
and for our estimators the covariance consistency: the share of (sample, axis) pairs whose
true roll/pitch/yaw error lies within 2σ of the published covariance (ideal ≈ 95 %) and the
mean NEES of the 3-D error (ideal 3). Peers (optional: ``pip install vqf imufusion ahrs``):
VQF, x-io Fusion (imufusion) and ahrs' Madgwick (gain 0.1), each with its defaults.

Frames: our output is ``q_ned_from_frd``; BROAD truth is sensor → ENU, tyrex truth is phone
(RFU) → world (≈ ENU). VQF's earth frame is ENU; Fusion's and ahrs' Madgwick's are NWU.
Tyrex: ``t_qualisys = t_phone + timeAlignment.txt``; estimates are sampled at the truth times
(nearest sample), and one constant rotation phone → marker, fitted on the first 10 s only,
is removed before scoring. The phone's raw streams are used: uncalibrated gyroscope, and the
magnetometer corrected by the hard-iron offset Android itself started from (first bias row).
``mekf·warm`` (tyrex only) is ``mekf`` whose start begins from the gyro bias Android itself
started from (first drift row of ``gyroscope.txt``), widened by the run-to-run repeatability:
what the service does for a device whose bias it saved in an earlier run. The gyro stream it
is fed stays the uncalibrated one; ``mekf`` (cold, zero bias) is the row beside it.
``mekf·cal`` (tyrex only) is ``mekf`` from a cold start as the service runs it for a phone it
calibrated itself: the raw field calibrated by the service's own fit (``fit_best``, the model
the evidence supports, as ``finish`` or ``fit`` stores it) of the same phone's calibration
recording (``tyrex/calib_mag_Nexus5_d1``: the same device ID, recorded 43 min before the
texting trial, turned through all orientations), with the fit's field strength as the
disturbance reference, instead of Android's starting offset. Issue #4's goal is the
``mekf`` row (Android's offset); this row is what a user who calibrates with the service gets.
``vqf·cal``, ``imufusion·cal`` and ``madgwick·cal`` are the peers fed that same field.
Through the running aligner (the last section), ``mekf·auto`` is what a user gets with no
command at all: DeviceInfo ``auto_calibration`` on, the phone's calibration recording streamed
raw (the service calibrates the phone from it on its own), then the texting trial, its raw
field; only the texting trial is scored, and it has no offline twin.
After the table, for tyrex: the error after the fit's 10 s, per axis, as its mean (what the
fitted rotation left in: one offset for every later sample, which no per-sample covariance can
cover) apart from its spread, beside the published σ.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.recordings import SensorLog, android_gyro_bias_rad_s, android_mag_bias_uT, load_broad, load_tyrex, magnetometer_samples  # noqa: E402
from service.core.calibration import MagCalibration, apply_calibration, fit_best  # noqa: E402
from service.core.device import DeviceDefaults, make_filter  # noqa: E402
from service.core.mekf import Mekf  # noqa: E402
from service.core.rotations import (  # noqa: E402
    FRD_FROM_FRAME,
    euler_to_quat,
    heading_and_tilt,
    matrix_to_quat,
    quat_angle,
    quat_conjugate,
    quat_multiply,
    quat_to_euler,
    wrap_angle,
)

BROAD_TRIALS = (
    "01_undisturbed_slow_rotation_A",
    "06_undisturbed_fast_rotation_A",
    "10_undisturbed_slow_translation_A",
    "21_undisturbed_fast_combined",
    "24_disturbed_tapping_A",
    "32_disturbed_attached_magnet_1cm",
)
TYREX = "tyrex/Thibaud_Nexus5_NoDist_Texting"
TYREX_CALIBRATION = "tyrex/calib_mag_Nexus5_d1"  # the same phone turned through all orientations, 43 min earlier
ENU_FROM_NED = matrix_to_quat(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
ENU_FROM_NWU = matrix_to_quat(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
OURS = ("paper", "mekf")
WARM = "mekf·warm"  # mekf started from a remembered gyro bias (tyrex: the one Android started from)
OWN_CAL = "mekf·cal"  # mekf, cold, its field calibrated by the service's own fit of the phone's calibration recording
PEERS = ("vqf", "imufusion", "madgwick")


@dataclass
class Trial:
    """A recording with truth: ``truth_q`` is sensor → ENU at ``truth_t``; ``mask`` selects the scored samples."""

    name: str
    log: SensorLog
    truth_t: np.ndarray
    truth_q: np.ndarray
    mask: np.ndarray
    fit_first_s: float | None  # fit one constant body-side rotation on the first seconds


def load_trials(data: Path, quick: bool) -> list[Trial]:
    """BROAD trials (truth at the sensor's own samples) and the tyrex texting trial. Exits with
    one line naming ``data`` when a recording is not there."""
    broad = BROAD_TRIALS[:2] if quick else BROAD_TRIALS
    wanted = [data / "broad" / f"{name}.npz" for name in broad] + [data / TYREX]
    missing = [p for p in wanted if not p.exists()]
    if missing:
        what = f"the recordings are not in {data} ({missing[0].relative_to(data)} is missing)"
        raise SystemExit(f"{Path(sys.argv[0]).name}: {what}: put ../shared/data beside the project, as CI has it, or pass --data DIR")
    trials = []
    for name in broad:
        path = data / "broad" / f"{name}.npz"
        d = np.load(path)
        log = load_broad(path)
        trials.append(Trial(name[:2] + "_" + name.split("_", 2)[2][:18], log, log.t_s, d["truth_quat_wxyz"].astype(np.float64), d["movement"] == 1, None))
    folder = data / TYREX
    if folder.exists():
        log = load_tyrex(folder)
        log.mag_uT = log.mag_uT - android_mag_bias_uT(folder)[0]
        tq = np.load(folder / "truth_qualisys.npz")
        offset = float((folder / "timeAlignment.txt").read_text().split()[0])
        truth_t = tq["t_s"] - offset  # in phone time
        truth_q = matrix_to_quat(tq["world_from_body"].astype(np.float64))
        inside = (truth_t >= log.t_s[0]) & (truth_t <= log.t_s[-1])
        trials.append(Trial("tyrex_texting", log, truth_t[inside], truth_q[inside], np.ones(int(inside.sum()), dtype=bool), 10.0))
    return trials


def run_ours(
    name: str, log: SensorLog, start_bias_rad_s: np.ndarray | None = None, defaults: DeviceDefaults | None = None, mag_ref_norm_uT: float | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Our estimator over the whole log: (q sensor → ENU (N, 4), rpy covariance (N, 3, 3), µs/sample).
    ``start_bias_rad_s`` (sensor axes): a remembered gyro bias the ``mekf`` start begins from
    (``Mekf.start_from_bias``, widened by the run-to-run repeatability), as the service does
    for a device whose bias it saved in an earlier run. ``defaults``: other settings than the
    service's defaults (``benchmarks/consistency.py --set``). ``mag_ref_norm_uT``: the field
    strength of the device's calibration, the reference of ``mekf``'s disturbance detector as
    the service sets it (without: learned from the first samples)."""
    m = FRD_FROM_FRAME[log.frame]
    est = make_filter(name, defaults)
    if mag_ref_norm_uT is not None:
        assert isinstance(est, Mekf)
        est.mag_ref_norm_uT = mag_ref_norm_uT
    if start_bias_rad_s is not None:
        assert isinstance(est, Mekf)
        est.start_from_bias(m @ start_bias_rad_s, np.zeros(3))
    t0 = time.perf_counter()
    out = est.process(log.t_s, log.acc_m_s2 @ m.T, log.gyr_rad_s @ m.T, log.mag_uT @ m.T)
    us = (time.perf_counter() - t0) / len(log.t_s) * 1e6
    q = out.q if out.q is not None else euler_to_quat(out.rpy_rad[:, 0], out.rpy_rad[:, 1], out.rpy_rad[:, 2])
    cov = out.cov_rad2 if out.cov_rad2 is not None else np.einsum("ni,ij->nij", out.var_rad2, np.eye(3))
    return to_enu_sensor(q, log.frame), cov, us


def own_calibration(data: Path) -> tuple[MagCalibration, np.ndarray]:
    """The service's own fit (``fit_best``) of the tyrex phone's calibration recording, and the
    raw field samples it was fitted on (µT, phone axes; what a ``fit`` command carries)."""
    samples = magnetometer_samples(data / TYREX_CALIBRATION)
    return fit_best(samples)[0], samples


def with_own_calibration(data: Path, trial: Trial, cal: MagCalibration) -> Trial:
    """The tyrex trial with its raw field calibrated by ``cal`` instead of Android's starting
    offset (the log ``load_trials`` gives carries the field less that offset)."""
    raw = trial.log.mag_uT + android_mag_bias_uT(data / TYREX)[0]
    return replace(trial, log=replace(trial.log, mag_uT=apply_calibration(raw, cal)))


def to_enu_sensor(q_ned_frd: np.ndarray, frame: str) -> np.ndarray:
    """``q_ned_from_frd`` → ``q_enu_from_sensor`` for a sensor whose axes are ``frame``."""
    frd_from_sensor = matrix_to_quat(FRD_FROM_FRAME[frame])
    return quat_multiply(quat_multiply(ENU_FROM_NED[None], q_ned_frd), frd_from_sensor[None])


def held_mag(mag: np.ndarray) -> np.ndarray:
    """Magnetometer with nil rows filled by the last sample (for peers that need one per sample)."""
    out = mag.copy()
    first = np.flatnonzero(np.isfinite(mag[:, 0]))[0]
    out[:first] = mag[first]
    for i in range(first + 1, len(out)):
        if not np.isfinite(out[i, 0]):
            out[i] = out[i - 1]
    return out


def run_peer(name: str, log: SensorLog) -> tuple[np.ndarray, float] | None:
    """A peer with its defaults: (q sensor → ENU, µs/sample), or None when not installed."""
    dt = float(np.median(np.diff(log.t_s)))
    gyr, acc, mag = np.ascontiguousarray(log.gyr_rad_s), np.ascontiguousarray(log.acc_m_s2), np.ascontiguousarray(held_mag(log.mag_uT))
    try:
        t0 = time.perf_counter()
        if name == "vqf":
            from vqf import VQF

            q = VQF(dt).updateBatch(gyr, acc, mag)["quat9D"]
        elif name == "imufusion":
            import imufusion

            ahrs = imufusion.Ahrs()
            ahrs.set_settings(imufusion.AhrsSettings(sample_rate=1.0 / dt))
            ahrs.set_sample_period(dt)
            g_deg, a_g = np.degrees(gyr), acc / 9.80665
            q = np.empty((len(gyr), 4))
            for i in range(len(gyr)):
                ahrs.update(g_deg[i], a_g[i], mag[i])
                q[i] = ahrs.get_quaternion()
            q = quat_multiply(ENU_FROM_NWU[None], q)
        elif name == "madgwick":
            from ahrs.filters import Madgwick

            q = quat_multiply(ENU_FROM_NWU[None], Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=1.0 / dt, gain=0.1).Q)
        else:
            raise ValueError(name)
    except ImportError:
        return None
    return q, (time.perf_counter() - t0) / len(gyr) * 1e6


def average_quat(qs: np.ndarray) -> np.ndarray:
    """Mean rotation of unit quaternions (principal eigenvector of Σ q qᵀ)."""
    _, vecs = np.linalg.eigh(qs.T @ qs)
    q = vecs[:, -1]
    return q if q[0] >= 0 else -q


def truth_index(trial: Trial) -> np.ndarray:
    """The sample index of each truth time (the nearest sample at or after it)."""
    return np.clip(np.searchsorted(trial.log.t_s, trial.truth_t), 0, len(trial.log.t_s) - 1)


def fit_body_rotation(q_at_truth: np.ndarray, truth_q: np.ndarray, window: np.ndarray) -> np.ndarray:
    """The constant body-side rotation ``c`` with ``q ⊗ c ≈ truth`` over the ``window`` samples."""
    body = quat_multiply(quat_conjugate(q_at_truth[window]), truth_q[window])
    return average_quat(body * np.where(body[:, :1] < 0, -1.0, 1.0))


def at_truth(trial: Trial, q_est_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The estimate at the truth times (nearest sample; for tyrex with the phone-to-marker
    rotation fitted on the first seconds removed) and the sample index of each truth time."""
    idx = truth_index(trial)
    q = q_est_enu[idx]
    if trial.fit_first_s is not None:
        first = (trial.truth_t - trial.truth_t[0]) <= trial.fit_first_s
        q = quat_multiply(q, fit_body_rotation(q, trial.truth_q, first)[None])
    return q, idx


def rpy_errors(trial: Trial, q: np.ndarray, cov_at_truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll/pitch/yaw error of body FRD in NED, rad (N, 3); the published 1-σ (N, 3); the
    samples scored for consistency: in the motion mask, finite, and away from pitch ±90°,
    where the Euler covariance is singular) for ``q`` from ``at_truth``."""
    truth = trial.truth_q
    frd_from_sensor = matrix_to_quat(FRD_FROM_FRAME[trial.log.frame])
    ned = lambda qe: quat_multiply(quat_multiply(quat_conjugate(ENU_FROM_NED)[None], qe), quat_conjugate(frd_from_sensor)[None])  # noqa: E731
    e_rpy = np.asarray(wrap_angle(quat_to_euler(ned(q)) - quat_to_euler(ned(truth))))
    c = cov_at_truth
    far = np.abs(quat_to_euler(ned(truth))[:, 1]) < math.radians(75.0)
    use = trial.mask & np.all(np.isfinite(quat_multiply(q, quat_conjugate(truth))), axis=1) & far & np.all(np.isfinite(c.reshape(len(c), -1)), axis=1)
    sig = np.sqrt(np.maximum(np.stack([c[:, 0, 0], c[:, 1, 1], c[:, 2, 2]], axis=1), 1e-30))
    return e_rpy, sig, use


def score(trial: Trial, q_est_enu: np.ndarray, cov: np.ndarray | None = None) -> dict[str, float]:
    """BROAD's metric (+ consistency when ``cov`` is given), at the truth times."""
    q, idx = at_truth(trial, q_est_enu)
    truth = trial.truth_q
    err = quat_multiply(q, quat_conjugate(truth))
    ok = trial.mask & np.all(np.isfinite(err), axis=1)
    total = quat_angle(err)
    heading, incl = heading_and_tilt(err)
    rms = lambda a: float(np.degrees(np.sqrt(np.mean(a[ok] ** 2))))  # noqa: E731
    result = {"total": rms(total), "heading": rms(heading), "incl": rms(incl)}
    if cov is not None:
        # true and estimated roll/pitch/yaw of body FRD in NED
        c = cov[idx]
        e_rpy, sig, use = rpy_errors(trial, q, c)
        result["in2sigma"] = float(np.mean(np.abs(e_rpy[use]) <= 2.0 * sig[use])) * 100.0
        nees = np.einsum("ni,nij,nj->n", e_rpy[use], np.linalg.inv(c[use] + 1e-18 * np.eye(3)), e_rpy[use])
        result["nees"] = float(np.mean(nees))
        if trial.fit_first_s is not None:
            # after the fit's window: the error's mean (what the fitted rotation left in, the
            # same for every later sample) apart from its spread, beside the published σ
            later = use & ((trial.truth_t - trial.truth_t[0]) > trial.fit_first_s)
            e_deg, s_deg = np.degrees(e_rpy[later]), np.degrees(sig[later])
            result["after_mean"] = e_deg.mean(axis=0).tolist()
            result["after_sd"] = e_deg.std(axis=0).tolist()
            result["after_sigma"] = np.sqrt(np.mean(s_deg**2, axis=0)).tolist()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--quick", action="store_true", help="two BROAD trials only")
    parser.add_argument("--no-service", action="store_true", help="skip the replay through a running aligner")
    args = parser.parse_args()
    trials = load_trials(args.data, args.quick)
    names = [*OURS, WARM, OWN_CAL, *PEERS, *(f"{p}·cal" for p in PEERS), "android"]
    table: dict[str, dict[str, dict[str, float]]] = {n: {} for n in names}
    speed: dict[str, list[float]] = {n: [] for n in names}
    for name in OURS:  # compile (or load) the kernels first: the cost per sample is the run's alone
        run_ours(name, replace(trials[0].log, **{k: getattr(trials[0].log, k)[:50] for k in ("t_s", "acc_m_s2", "gyr_rad_s", "mag_uT")}))
    own: tuple[Trial, np.ndarray, np.ndarray] | None = None
    for trial in trials:
        for name in OURS:
            q, cov, us = run_ours(name, trial.log)
            table[name][trial.name] = score(trial, q, cov)
            speed[name].append(us)
        for name in PEERS:
            res = run_peer(name, trial.log)
            if res is not None:
                table[name][trial.name] = score(trial, res[0])
                speed[name].append(res[1])
        if trial.name == "tyrex_texting":
            # the start Android's fusion had: the gyro bias it had stored before the recording
            # (its first gyroscope.txt drift row), as the service remembers one per device
            q, cov, us = run_ours("mekf", trial.log, android_gyro_bias_rad_s(args.data / TYREX)[0])
            table[WARM][trial.name] = score(trial, q, cov)
            cal, cal_samples = own_calibration(args.data)
            cal_log = with_own_calibration(args.data, trial, cal).log
            q, cov, _ = run_ours("mekf", cal_log, mag_ref_norm_uT=cal.field_uT)
            table[OWN_CAL][trial.name] = score(trial, q, cov)
            for name in PEERS:  # the peers fed the same calibrated field
                res = run_peer(name, cal_log)
                if res is not None:
                    table[f"{name}·cal"][trial.name] = score(trial, res[0])
            own = (trial, q, cal_samples)
            rv = np.loadtxt(args.data / TYREX / "rotation-vector.txt")
            q_android = np.stack([rv[:, 4], rv[:, 1], rv[:, 2], rv[:, 3]], axis=1)
            idx = np.clip(np.searchsorted(rv[:, 0], trial.log.t_s), 0, len(rv) - 1)
            table["android"][trial.name] = score(trial, q_android[idx])
        print(f"done {trial.name}", file=sys.stderr, flush=True)
    print_table(trials, table, speed)
    broad = [t.name for t in trials if t.name != "tyrex_texting"]
    for name in names:
        vals = [table[name][t]["total"] for t in broad if t in table[name]]
        if vals:
            print(f"mean total RMSE over {len(vals)} BROAD trials, {name:9s}: {np.mean(vals):6.2f}°")
    if table.get("vqf"):
        ratios = [table["mekf"][t]["total"] / table["vqf"][t]["total"] for t in broad]
        print(f"mekf / vqf per BROAD trial: {' '.join(f'{r:.2f}' for r in ratios)} (max {max(ratios):.2f})")
    fitted = [(name, trial.name, table[name][trial.name]) for trial in trials for name in (*OURS, WARM, OWN_CAL) if "after_mean" in table[name].get(trial.name, {})]
    if fitted:
        print("after the 10 s the phone-to-marker rotation is fitted on (roll / pitch / yaw, °): the error's mean, its spread (sd), the published σ (rms)")
    fmt = lambda v, f: " / ".join(f"{x:{f}}" for x in v)  # noqa: E731
    for name, trial_name, r in fitted:
        print(f"  {trial_name:16s} {name:10s} mean {fmt(r['after_mean'], '+6.2f')}   sd {fmt(r['after_sd'], '5.2f')}   σ {fmt(r['after_sigma'], '5.2f')}")
    if not args.no_service:
        from benchmarks.service_replay import Replay, compare_service_offline

        replays = [Replay(t.name, t, t.log, run_ours("mekf", t.log)[0]) for t in trials[:2]]
        if own is not None:
            # the phone provisioned with its calibration by a `fit` command, then its raw field streamed
            tyrex, q_own, cal_samples = own
            raw = replace(tyrex.log, mag_uT=tyrex.log.mag_uT + android_mag_bias_uT(args.data / TYREX)[0])
            replays.append(Replay(f"{tyrex.name} {OWN_CAL}", tyrex, raw, q_own, cal_samples))
            # no command at all: automatic calibration on, the phone's calibration tumble streamed
            # raw first (the service fits and stores it on its own), then the texting trial
            replays.append(Replay(f"{tyrex.name} mekf·auto", tyrex, raw, None, before=load_tyrex(args.data / TYREX_CALIBRATION), auto_calibration=True))
        compare_service_offline(replays, score)


def print_table(trials: list[Trial], table: dict[str, dict[str, dict[str, float]]], speed: dict[str, list[float]]) -> None:
    """One row per (recording, estimator): total / heading / inclination RMSE, consistency."""
    print(f"{'recording':24s} {'estimator':13s} {'total °':>8s} {'heading °':>10s} {'incl °':>8s} {'in 2σ %':>8s} {'NEES':>7s}")
    for trial in trials:
        for name, rows in table.items():
            r = rows.get(trial.name)
            if r is None:
                continue
            extra = f"{r['in2sigma']:8.1f} {r['nees']:7.2f}" if "in2sigma" in r else f"{'':8s} {'':7s}"
            print(f"{trial.name:24s} {name:13s} {r['total']:8.2f} {r['heading']:10.2f} {r['incl']:8.2f} {extra}")
    print("cost per sample (this machine, one core): " + ", ".join(f"{n} {np.mean(v):.1f} µs" for n, v in speed.items() if v))


if __name__ == "__main__":
    main()
