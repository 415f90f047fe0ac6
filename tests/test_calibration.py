"""Hard-iron least squares (paper eq. 4-9) and the quality gates, against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import ProtocolError
from service.core.calibration import COVERAGE_REGIONS, FitError, apply_calibration, coverage, fit_hard_iron, region_index
from service.core.device import CalibrationGates, fit_and_gate


def _sphere(n: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_hard_iron_fit_recovers_offset_and_field_from_200_noisy_samples() -> None:
    """200 samples over the sphere, 0.4 µT noise, 400 µT offset as on the Nexus 5: offset and B within 0.5 µT."""
    rng = np.random.default_rng(7)
    offset = np.array([57.8, -73.7, 411.1])
    field = 47.0
    raw = offset + field * _sphere(200, rng) + rng.normal(0.0, 0.4, (200, 3))
    cal = fit_hard_iron(raw)
    assert np.max(np.abs(cal.hard_iron_uT - offset)) < 0.5
    assert abs(cal.field_uT - field) < 0.5
    assert 0.2 < cal.residual_uT < 0.6  # the noise, seen through |·|
    assert cal.coverage > 0.7
    assert np.allclose(np.linalg.norm(apply_calibration(raw, cal), axis=1).mean(), field, atol=0.5)


def test_degenerate_samples_are_refused() -> None:
    """Samples on a circle (a device turned about one axis only) cannot determine the sphere."""
    angles = np.linspace(0, 2 * np.pi, 100)
    raw = np.stack([30 * np.cos(angles), 30 * np.sin(angles), np.zeros_like(angles)], axis=1) + 10.0
    with pytest.raises(FitError):
        fit_hard_iron(raw)


def test_regions_are_equal_area() -> None:
    """Uniform directions fill the 120 regions evenly (equal area), so coverage is meaningful."""
    rng = np.random.default_rng(1)
    counts = np.bincount(region_index(_sphere(240000, rng)), minlength=COVERAGE_REGIONS)
    assert np.min(counts) > 0.9 * 2000 and np.max(counts) < 1.1 * 2000


def test_half_sphere_is_a_poor_fit_and_few_samples_insufficient() -> None:
    """Gates: a hemisphere sweep is refused as poor_fit with its coverage; 50 samples are insufficient."""
    rng = np.random.default_rng(3)
    d = _sphere(2000, rng)
    d = d[d[:, 2] > 0.0]  # the upper half only
    raw = 20.0 + 50.0 * d + rng.normal(0, 0.3, d.shape)
    with pytest.raises(ProtocolError) as err:
        fit_and_gate(raw, CalibrationGates())
    assert err.value.code == "poor_fit"
    assert err.value.context["coverage"] < 0.6
    assert coverage(raw, np.full(3, 20.0)) <= 0.55
    with pytest.raises(ProtocolError) as err2:
        fit_and_gate(raw[:50], CalibrationGates())
    assert err2.value.code == "insufficient_data"


@pytest.mark.parametrize(
    ("truth_model", "distortion"),
    [
        ("hard_iron", np.eye(3)),
        ("diagonal", np.diag([1.12, 0.92, 1.0])),
        ("ellipsoid", np.array([[1.08, 0.06, -0.03], [0.06, 0.95, 0.04], [-0.03, 0.04, 1.02]])),
    ],
)
def test_each_model_is_recovered_and_chosen_by_the_evidence(truth_model: str, distortion: np.ndarray) -> None:
    """Hard iron, diagonal and full soft iron with 0.3 µT noise: offset within 0.5 µT, soft-iron
    matrix within 1 % (normalised to det 1), and the information criterion picks the true model."""
    from service.core.calibration import fit_best, fit_model_name

    rng = np.random.default_rng(11)
    offset = np.array([20.0, -35.0, 12.0])
    raw = (48.0 * _sphere(600, rng)) @ np.linalg.inv(distortion).T + offset + rng.normal(0.0, 0.3, (600, 3))
    cal, bic = fit_best(raw)
    assert fit_model_name(cal) == truth_model, bic
    assert np.max(np.abs(cal.hard_iron_uT - offset)) < 0.5
    expected = distortion / np.cbrt(np.linalg.det(distortion))
    assert np.max(np.abs(cal.soft_iron - expected)) < 0.01
    assert np.allclose(cal.soft_iron, cal.soft_iron.T)
    calibrated = apply_calibration(raw, cal)
    assert abs(np.linalg.norm(calibrated, axis=1).mean() - cal.field_uT) < 0.1  # the calibrated field has the fitted strength


def test_poor_fit_names_the_empty_regions_and_accuracy_levels() -> None:
    """A refusal says which regions to turn through; accuracy levels follow the documented table."""
    from service.core.calibration import accuracy_level

    rng = np.random.default_rng(12)
    d = _sphere(3000, rng)
    raw = 10.0 + 45.0 * d[d[:, 2] > 0.0] + rng.normal(0, 0.3, (int((d[:, 2] > 0).sum()), 3))
    with pytest.raises(ProtocolError) as err:
        fit_and_gate(raw, CalibrationGates())
    assert "uncovered regions" in err.value.message and len(err.value.context["empty_regions"]) >= 55
    assert [accuracy_level(0.01, 0.9), accuracy_level(0.04, 0.7), accuracy_level(0.08, 0.5), accuracy_level(0.2, 0.9)] == [3, 2, 1, 0]


def test_automatic_calibration_finds_the_offset_and_follows_a_magnet() -> None:
    """Auto calibration on a tumbling phone proposes the true offset (within 1 µT); after a magnet
    is stuck to the case (+30 µT hard iron) it proposes the new offset, because the old one no
    longer fits the live field."""
    from clients.simulation import SimulatedPhone, simulate
    from schemas.messages import RawBatch
    from service.core.device import Device, DeviceDefaults, StoredCalibration

    phone = SimulatedPhone()
    dev = Device("auto", DeviceDefaults())
    dev.auto = True
    stored = []

    def stream(rec: object, seq0: int) -> None:
        for i, start in enumerate(range(0, len(rec.t_s), 50)):  # type: ignore[attr-defined]
            sl = slice(start, start + 50)
            dev.process(RawBatch(v=1, seq=seq0 + i, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame))  # type: ignore[attr-defined]
            if dev.pending_auto is not None:
                stored.append(dev.pending_auto)
                dev.set_calibration(StoredCalibration(dev.pending_auto, len(stored), 0.0, "auto"), len(stored))
                dev.pending_auto = None

    stream(simulate(phone, 60.0, "tumble", seed=31), 0)
    assert stored and np.max(np.abs(stored[-1].hard_iron_uT - phone.hard_iron_uT)) < 1.0
    n_before = len(stored)
    magnet = SimulatedPhone(hard_iron_uT=phone.hard_iron_uT + np.array([30.0, 0.0, -10.0]))
    stream(simulate(magnet, 90.0, "tumble", seed=32, t0_s=61.0), 2000)
    assert len(stored) > n_before
    assert np.max(np.abs(stored[-1].hard_iron_uT - magnet.hard_iron_uT)) < 1.0


def test_world_magnetic_model_expectation_and_gates() -> None:
    """The WMM (pygeomag) gives the field at Olsztyn (≈ 50.9 µT, dip ≈ 69.4°); a fit of a 50.9 µT,
    69°-dip field there passes; the same fit claimed at the equator is refused as poor_fit."""
    from service.core.geomag import expected_field

    wmm = expected_field(53.78, 20.49, 120.0, 2026.95)
    assert 49.5 < wmm.field_uT < 52.5 and 68.0 < wmm.inclination_deg < 71.0
    rng = np.random.default_rng(13)
    # device attitudes spread over the sphere; field and gravity rotated together
    q = rng.normal(size=(800, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    from service.core.rotations import quat_to_matrix

    body_from_ned = np.transpose(quat_to_matrix(q), (0, 2, 1))
    dip = np.radians(wmm.inclination_deg)
    field_ned = wmm.field_uT * np.array([np.cos(dip), 0.0, np.sin(dip)])
    mag = body_from_ned @ field_ned + np.array([10.0, -20.0, 5.0]) + rng.normal(0, 0.3, (800, 3))
    acc = body_from_ned @ np.array([0.0, 0.0, -9.80665])  # specific force at rest: "up"
    cal = fit_and_gate(mag, CalibrationGates(), acc_m_s2=acc, location=(53.78, 20.49, 120.0))
    assert abs(cal.extra["field_error_uT"]) < 0.5 and abs(cal.extra["inclination_error_deg"]) < 0.5
    with pytest.raises(ProtocolError) as err:
        fit_and_gate(mag, CalibrationGates(), acc_m_s2=acc, location=(0.0, -30.0, 0.0))
    assert err.value.code == "poor_fit" and "World Magnetic Model" in err.value.message
