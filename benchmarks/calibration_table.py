"""Magnetometer calibration figures: every fit model on synthetic truth and on the real Nexus 5.

    python benchmarks/calibration_table.py

Synthetic: 600 samples over the sphere, 0.3 µT noise, offset (20, -35, 12) µT, three kinds of
distortion (none, diagonal, full soft iron). Real: tyrex ``calib_mag_Nexus5_d1``, offset error
against Android's own final bias estimate (no truth for the matrix there). ``chosen`` marks
the model the information criterion picks.

Then what each fit is worth to the attitude: ``mekf`` from a cold start on the tyrex texting
trial (the same phone, 43 min later), scored as ``benchmarks/accuracy.py`` scores it, with the
field calibrated by each model fitted on the calibration recording, and with the hard-iron
offset Android started the texting recording from (issue #4's input).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.recordings import android_mag_bias_uT, load_recording  # noqa: E402
from service.core.calibration import FIT_MODELS, accuracy_level, fit_best, fit_model, fit_model_name  # noqa: E402

DISTORTIONS = {
    "synthetic hard iron": np.eye(3),
    "synthetic diagonal": np.diag([1.12, 0.92, 1.0]),
    "synthetic full soft iron": np.array([[1.08, 0.06, -0.03], [0.06, 0.95, 0.04], [-0.03, 0.04, 1.02]]),
}


def print_rows(name: str, raw: np.ndarray, offset: np.ndarray, expected: np.ndarray | None) -> None:
    """One row per fit model of ``raw`` against a known offset (and soft-iron matrix, if known)."""
    chosen = fit_model_name(fit_best(raw)[0])
    for model in FIT_MODELS:
        cal = fit_model(raw, model)
        fe = cal.residual_uT / cal.field_uT
        matrix = f"{100 * np.abs(cal.soft_iron - expected).max():12.2f}" if expected is not None else f"{'n/a':>12s}"
        print(
            f"{name:28s} {model:10s} {'yes' if model == chosen else '':6s} {np.abs(cal.hard_iron_uT - offset).max():13.3f} "
            f"{matrix} {cal.residual_uT:11.3f} {100 * fe:9.2f} {cal.coverage:8.2f} {accuracy_level(fe, cal.coverage):8d}"
        )


def main() -> None:
    rng = np.random.default_rng(11)
    offset = np.array([20.0, -35.0, 12.0])
    print(f"{'data set':28s} {'model':10s} {'chosen':6s} {'offset err µT':>13s} {'matrix err %':>12s} {'residual µT':>11s} {'fit err %':>9s} {'coverage':>8s} {'accuracy':>8s}")
    for name, distortion in DISTORTIONS.items():
        d = rng.normal(size=(600, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        raw = (48.0 * d) @ np.linalg.inv(distortion).T + offset + rng.normal(0.0, 0.3, (600, 3))
        print_rows(name, raw, offset, distortion / np.cbrt(np.linalg.det(distortion)))
    folder = ROOT.parent / "shared" / "data" / "tyrex" / "calib_mag_Nexus5_d1"
    if folder.exists():
        rec = load_recording(folder)
        print_rows("tyrex Nexus 5 (vs Android)", rec.mag_uT[np.isfinite(rec.mag_uT[:, 0])], android_mag_bias_uT(folder)[-1], None)
        attitude_rows(ROOT.parent / "shared" / "data")


def attitude_rows(data: Path) -> None:
    """``mekf`` on the tyrex texting trial with each model's fit of the calibration recording."""
    from benchmarks.accuracy import Trial, load_trials, own_calibration, run_ours, score, with_own_calibration

    tyrex = [t for t in load_trials(data, quick=True) if t.name == "tyrex_texting"]
    if not tyrex:
        return
    (trial,) = tyrex
    _, samples = own_calibration(data)
    print(f"\n{'tyrex texting, mekf cold, field calibrated by':52s} {'total °':>8s} {'heading °':>10s} {'incl °':>8s}")
    rows: list[tuple[str, Trial, float | None]] = [("Android's starting hard-iron offset", trial, None)]
    rows += [(f"the {model} fit of calib_mag_Nexus5_d1", with_own_calibration(data, trial, cal), cal.field_uT) for model in FIT_MODELS for cal in [fit_model(samples, model)]]
    for label, t, field_uT in rows:
        r = score(t, *run_ours("mekf", t.log, mag_ref_norm_uT=field_uT)[:2])
        print(f"{label:52s} {r['total']:8.2f} {r['heading']:10.2f} {r['incl']:8.2f}")


if __name__ == "__main__":
    main()
