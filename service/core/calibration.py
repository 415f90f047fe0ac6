"""Magnetometer calibration: a pure model, a pure fit, and sphere coverage.

Storing a calibration is another module's job (``service.store``).

Model (PROTOCOL.md): ``calibrated = soft_iron · (raw - hard_iron)`` in the device's own
input axes (before any frame conversion), µT.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Equal-area regions: bands of equal height in z (Archimedes: equal height ⇒ equal area),
# each split into equal longitude sectors.
COVERAGE_BANDS = 10
COVERAGE_SECTORS = 12
COVERAGE_REGIONS = COVERAGE_BANDS * COVERAGE_SECTORS  # 120 equal-area regions


@dataclass(frozen=True)
class MagCalibration:
    """A magnetometer calibration (what is stored and applied).

    Attributes:
        model: ``"hard_iron"`` or ``"ellipsoid"``.
        hard_iron_uT: offset V, µT, shape (3,).
        soft_iron: shape (3, 3), dimensionless; identity for ``hard_iron``.
        field_uT: fitted field strength B, µT.
        residual_uT: RMS of |calibrated| - B over the samples used, µT.
        coverage: share of the equal-area sphere regions the samples cover, 0..1.
        samples: number of samples used.
    """

    model: str
    hard_iron_uT: FloatArray
    soft_iron: FloatArray
    field_uT: float
    residual_uT: float = 0.0
    coverage: float = 0.0
    samples: int = 0
    extra: dict[str, float] = field(default_factory=dict)


def apply_calibration(mag_raw_uT: FloatArray, cal: MagCalibration) -> FloatArray:
    """Calibrated field ``soft_iron · (raw - hard_iron)``, µT, shape (N, 3)."""
    return (np.asarray(mag_raw_uT, dtype=np.float64) - cal.hard_iron_uT) @ cal.soft_iron.T


def region_index(directions: FloatArray) -> NDArray[np.int64]:
    """Equal-area region (0..COVERAGE_REGIONS-1) of each direction, shape (N, 3) → (N,)."""
    d = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    band = np.clip(((d[:, 2] + 1.0) * 0.5 * COVERAGE_BANDS).astype(np.int64), 0, COVERAGE_BANDS - 1)
    lon = np.arctan2(d[:, 1], d[:, 0])
    sector = np.clip(((lon + np.pi) / (2 * np.pi) * COVERAGE_SECTORS).astype(np.int64), 0, COVERAGE_SECTORS - 1)
    return band * COVERAGE_SECTORS + sector


def coverage(mag_raw_uT: FloatArray, hard_iron_uT: FloatArray) -> float:
    """Share of equal-area sphere regions hit by the directions of ``raw - hard_iron``."""
    if len(mag_raw_uT) == 0:
        return 0.0
    regions = region_index(np.asarray(mag_raw_uT) - hard_iron_uT)
    return float(np.unique(regions).size) / COVERAGE_REGIONS


class FitError(ValueError):
    """The samples cannot determine a fit (too few, or degenerate geometry)."""


def fit_hard_iron(mag_raw_uT: FloatArray) -> MagCalibration:
    """Hard-iron least squares (paper eq. 4-9).

    Eq. 4: ``|B_p - V|² = B²`` expands to ``|B_p|² = 2 V·B_p + (B² - |V|²)``, linear in
    ``β = (2V, B² - |V|²)``: ``Y = X β`` with rows ``X_i = (B_p,i, 1)`` and ``Y_i = |B_p,i|²``
    (eq. 6-7). Departures from the print:
    - eq. 5 puts absolute values around both terms; the residual is the signed difference.
    - eq. 6 prints ``X^T β``; with X built row per sample as there, the model is ``X β``.
    - eq. 9 solves the normal equations ``(XᵀX)⁻¹XᵀY``; with raw offsets of ≈400 µT that squares
      an already poor condition number. We centre the samples on their mean first (the model is
      translation-equivariant) and solve with an SVD-based least squares; the solution is
      the same minimiser of eq. 8.

    Args:
        mag_raw_uT: raw field samples, µT, shape (N, 3), N >= 4, spread over the sphere.

    Raises:
        FitError: too few samples or a degenerate (planar, collinear) spread.
    """
    raw = np.asarray(mag_raw_uT, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != 3 or raw.shape[0] < 4:
        raise FitError(f"need at least 4 samples of shape (N, 3), got {raw.shape}")
    centre = raw.mean(axis=0)
    x = raw - centre
    design = np.hstack([x, np.ones((x.shape[0], 1))])  # eq. 6, X
    target = np.sum(x * x, axis=1)  # eq. 6, Y
    beta, _, rank, sv = np.linalg.lstsq(design, target, rcond=None)  # eq. 8-9
    if rank < 4 or sv[-1] < 1e-9 * sv[0]:
        raise FitError("samples are degenerate (all in a plane or a line); turn the device through more orientations")
    offset_local = 0.5 * beta[:3]
    b2 = beta[3] + offset_local @ offset_local
    if not np.isfinite(b2) or b2 <= 0.0:
        raise FitError("fit gives a non-positive field strength; samples are not on a sphere")
    hard_iron = centre + offset_local
    field_uT = float(np.sqrt(b2))
    residual = np.linalg.norm(raw - hard_iron, axis=1) - field_uT
    return MagCalibration(
        model="hard_iron",
        hard_iron_uT=hard_iron,
        soft_iron=np.eye(3),
        field_uT=field_uT,
        residual_uT=float(np.sqrt(np.mean(residual * residual))),
        coverage=coverage(raw, hard_iron),
        samples=int(raw.shape[0]),
    )


def calibration_metrics(mag_raw_uT: FloatArray, cal: MagCalibration) -> tuple[float, float]:
    """(residual_uT, coverage) of a calibration over the given raw samples."""
    calibrated = apply_calibration(mag_raw_uT, cal)
    resid = np.linalg.norm(calibrated, axis=1) - cal.field_uT
    return float(np.sqrt(np.mean(resid * resid))), coverage(mag_raw_uT, cal.hard_iron_uT)


def identity_calibration() -> MagCalibration:
    """No calibration: raw field passes through unchanged (``mag_calibrated`` is false)."""
    return MagCalibration(model="hard_iron", hard_iron_uT=np.zeros(3), soft_iron=np.eye(3), field_uT=0.0)


FIT_MODELS = ("hard_iron", "diagonal", "ellipsoid")


def _soft_iron_from_quadric(m: FloatArray) -> tuple[FloatArray, float]:
    """For ``(x - V)ᵀ M (x - V) = 1`` with M symmetric positive definite: ``W = sqrtm(M)`` scaled to
    det 1 and the field strength B, so that ``|W (x - V)| = B`` on the ellipsoid.

    Normalising det W = 1 keeps the calibrated field at the ellipsoid's mean radius
    (geometric mean of its semi-axes), the fitted strength.
    """
    vals, vecs = np.linalg.eigh(0.5 * (m + m.T))
    if np.any(vals <= 0):
        raise FitError("the samples do not lie on an ellipsoid (the fitted quadric is not positive definite)")
    root = vecs @ np.diag(np.sqrt(vals)) @ vecs.T
    det_root = float(np.prod(np.sqrt(vals)))
    scale = det_root ** (-1.0 / 3.0)  # B: geometric mean of the semi-axes 1/sqrt(vals)
    return root / det_root ** (1.0 / 3.0), scale


def fit_ellipsoid(mag_raw_uT: FloatArray, diagonal: bool = False) -> MagCalibration:
    """Ellipsoid fit: 10 parameters (full soft iron) or 7 (``diagonal``: axis scale factors only).

    Quadric ``xᵀ A x + bᵀ x = 1`` in the centred samples, solved by linear least squares
    (the algebraic fit of NXP AN4246 / Ozyagcilar 2012); then ``V = -A⁻¹ b / 2``,
    ``M = A / (1 + Vᵀ A V)``, and ``W`` from :func:`_soft_iron_from_quadric`. The soft-iron
    matrix is symmetric and normalised (det 1), so the calibrated field has the fitted strength.

    Raises:
        FitError: too few samples, degenerate spread, or not an ellipsoid.
    """
    raw = np.asarray(mag_raw_uT, dtype=np.float64)
    need = 7 if diagonal else 10
    if raw.ndim != 2 or raw.shape[1] != 3 or raw.shape[0] < need + 2:
        raise FitError(f"need at least {need + 2} samples of shape (N, 3), got {raw.shape}")
    centre = raw.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((raw - centre) ** 2, axis=1))))
    x = (raw - centre) / scale  # centred and scaled: a well-conditioned design matrix
    px, py, pz = x[:, 0], x[:, 1], x[:, 2]
    if diagonal:
        design = np.stack([px * px, py * py, pz * pz, px, py, pz], axis=1)
    else:
        design = np.stack([px * px, py * py, pz * pz, 2 * px * py, 2 * px * pz, 2 * py * pz, px, py, pz], axis=1)
    coef, _, rank, sv = np.linalg.lstsq(design, np.ones(len(x)), rcond=None)
    if rank < design.shape[1] or sv[-1] < 1e-8 * sv[0]:
        raise FitError("samples are degenerate for an ellipsoid fit; turn the device through more orientations")
    if diagonal:
        a = np.diag(coef[:3])
        b = coef[3:6]
    else:
        a = np.array([[coef[0], coef[3], coef[4]], [coef[3], coef[1], coef[5]], [coef[4], coef[5], coef[2]]])
        b = coef[6:9]
    try:
        v_local = -0.5 * np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        raise FitError("singular quadric; turn the device through more orientations") from None
    k = 1.0 + float(v_local @ a @ v_local)
    if k <= 0:
        raise FitError("the samples do not lie on an ellipsoid")
    w, field_local = _soft_iron_from_quadric(a / k)
    hard_iron = centre + scale * v_local
    cal = MagCalibration(
        model="ellipsoid",
        hard_iron_uT=hard_iron,
        soft_iron=w,
        field_uT=field_local * scale,
        extra={"fit": 7.0 if diagonal else 10.0},
    )
    residual, cov = calibration_metrics(raw, cal)
    return MagCalibration(cal.model, cal.hard_iron_uT, cal.soft_iron, cal.field_uT, residual, cov, int(raw.shape[0]), cal.extra)


def fit_model(mag_raw_uT: FloatArray, model: str) -> MagCalibration:
    """Fit one named model: ``hard_iron`` (4), ``diagonal`` (7) or ``ellipsoid`` (10 parameters)."""
    if model == "hard_iron":
        return fit_hard_iron(mag_raw_uT)
    if model == "diagonal":
        return fit_ellipsoid(mag_raw_uT, diagonal=True)
    if model == "ellipsoid":
        return fit_ellipsoid(mag_raw_uT, diagonal=False)
    raise ValueError(f"unknown fit model {model!r}; expected one of {FIT_MODELS}")


def fit_model_name(cal: MagCalibration) -> str:
    """The fit that produced a calibration: hard_iron, diagonal or ellipsoid."""
    if cal.model == "hard_iron":
        return "hard_iron"
    return "diagonal" if np.allclose(cal.soft_iron, np.diag(np.diag(cal.soft_iron))) else "ellipsoid"


def fit_best(mag_raw_uT: FloatArray) -> tuple[MagCalibration, dict[str, float]]:
    """Fit all three models and keep the one the evidence supports.

    More parameters are accepted only where they lower the residual by more than noise
    explains: the Bayesian information criterion ``n ln(RSS/n) + k ln n`` over the residuals
    ``|calibrated| - B`` (µT) picks the model. Returns the choice and every model's BIC.
    """
    n = len(mag_raw_uT)
    fits: dict[str, MagCalibration] = {}
    bic: dict[str, float] = {}
    for name, k in (("hard_iron", 4), ("diagonal", 7), ("ellipsoid", 10)):
        try:
            cal = fit_model(mag_raw_uT, name)
        except FitError:
            continue
        fits[name] = cal
        bic[name] = n * float(np.log(max(cal.residual_uT, 1e-9) ** 2)) + k * float(np.log(n))
    if not fits:
        raise FitError("no model fits these samples; turn the device through all orientations")
    best = min(bic, key=lambda m: bic[m])
    return fits[best], bic


def accuracy_level(fit_error: float, cov: float) -> int:
    """Android-like accuracy 0-3 from fit error (residual / field) and sphere coverage.

    3 (high): fit error ≤ 3 % and coverage ≥ 0.75; 2 (medium): ≤ 5 % and ≥ 0.6;
    1 (low): ≤ 10 % and ≥ 0.4; 0 (unreliable) otherwise. (MotionCal calls a fit good below
    ≈ 3.5 % fit error with a small sphere gap.)
    """
    if fit_error <= 0.03 and cov >= 0.75:
        return 3
    if fit_error <= 0.05 and cov >= 0.6:
        return 2
    if fit_error <= 0.10 and cov >= 0.4:
        return 1
    return 0
