"""The SQLite calibration store, on real files."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from service.core.calibration import MagCalibration
from service.store import CalibrationStore


def _cal(offset: float) -> MagCalibration:
    return MagCalibration("hard_iron", np.array([offset, 2.0, 3.0]), np.eye(3), 48.0, 0.4, 0.8, 500)


def test_revisions_history_and_reset_survive_reopening(tmp_path: Path) -> None:
    """Revisions increment per device, history is kept, a reset is a revision, and all of it is on disk."""
    path = tmp_path / "c.sqlite3"
    store = CalibrationStore(path)
    assert store.store("a", _cal(1.0), "command")[1] == 1
    assert store.store("a", _cal(5.0), "set")[1] == 2
    assert store.store("b", _cal(9.0), "fit")[1] == 1
    assert store.store("b", None, "reset")[1] == 2
    store.close()
    store.close()  # idempotent

    again = CalibrationStore(path)
    latest = again.load_latest()
    stored_a, rev_a = latest["a"]
    assert rev_a == 2 and stored_a is not None and stored_a.calibration.hard_iron_uT[0] == 5.0 and stored_a.source == "set"
    assert latest["b"] == (None, 2)
    assert [r for _, r in again.history("a")] == [2, 1]
    assert again.store("b", _cal(3.0), "command")[1] == 3
    again.close()
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert db.execute("SELECT COUNT(*) FROM calibrations").fetchone()[0] == 5


def test_remembered_gyro_biases_are_replaced_per_device_and_survive_reopening(tmp_path: Path) -> None:
    """One row per device: a later save replaces it; what was saved is there after reopening,
    beside the calibrations."""
    path = tmp_path / "c.sqlite3"
    store = CalibrationStore(path)
    store.save_biases([("a", [0.01, -0.02, 0.03], [1e-3, 1e-3, 2e-3]), ("b", [0.0, 0.0, 0.07], [3e-3, 3e-3, 3e-3])])
    store.save_biases([("a", [0.011, -0.021, 0.031], [5e-4, 5e-4, 5e-4])])
    store.save_biases([])
    assert store.store("a", _cal(1.0), "command")[1] == 1
    store.close()
    again = CalibrationStore(path)
    biases = again.load_biases()
    assert set(biases) == {"a", "b"}
    bias_a, sigma_a, saved = biases["a"]
    assert np.allclose(bias_a, [0.011, -0.021, 0.031]) and np.allclose(sigma_a, 5e-4) and saved > 1e9
    assert np.allclose(biases["b"][0], [0.0, 0.0, 0.07])
    assert again.load_latest()["a"][1] == 1
    again.close()
