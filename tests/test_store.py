"""The SQLite calibration store, on real files."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from service.core.calibration import MagCalibration
from service.store import CalibrationStore


@contextmanager
def raw_db(path: Path) -> Iterator[sqlite3.Connection]:
    """A plain connection to the store's file: committed, then closed. (``with
    sqlite3.connect(...)`` commits but leaves the connection open; Python 3.13 warns of it
    when it is collected, and the warnings-as-errors run failed at its end.)"""
    db = sqlite3.connect(path)
    try:
        with db:
            yield db
    finally:
        db.close()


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
    with raw_db(path) as db:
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


def test_a_damaged_row_costs_its_device_only_and_the_aligner_still_starts(tmp_path: Path) -> None:
    """A calibration row and a gyro-bias row damaged outside the aligner (not JSON, a wrong
    shape): the store reads every other row, the damaged device runs uncalibrated (its revision
    kept, so the next one is 2), and ``imu-aligner serve`` starts on the file and says which row."""
    from tests.conftest import ServiceProcess, client_config, get_replies, wait_for

    path = tmp_path / "c.sqlite3"
    store = CalibrationStore(path)
    store.store("good", _cal(1.0), "command")
    store.store("bad", _cal(2.0), "command")
    store.save_biases([("good", [0.01, 0.0, 0.0], [0.001] * 3), ("bad", [0.02, 0.0, 0.0], [0.001] * 3)])
    store.close()
    db = sqlite3.connect(path)
    db.execute("UPDATE calibrations SET hard_iron_uT = 'garbage' WHERE device = 'bad'")
    db.execute("UPDATE gyro_biases SET bias_frd_rad_s = '[1, 2]' WHERE device = 'bad'")
    db.commit()
    db.close()
    again = CalibrationStore(path)
    latest = again.load_latest()
    assert latest["bad"] == (None, 1) and latest["good"][0] is not None
    assert set(again.load_biases()) == {"good"}
    assert again.store("bad", _cal(3.0), "set")[1] == 2
    again.close()
    db = sqlite3.connect(path)
    db.execute("UPDATE calibrations SET soft_iron = '[[1, 0], [0, 1]]' WHERE device = 'bad' AND revision = 2")
    db.commit()
    db.close()
    import zenoh

    svc = ServiceProcess(tmp_path, store=path).start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        wait_for(lambda: get_replies(session, "aligner/test/status", timeout_s=1.0), 10, what="the aligner up on the damaged store")
        ((_, ok, good),) = get_replies(session, "imu/good/calibration")
        assert ok and good["status"] == "calibrated" and good["hard_iron_uT"] == [1.0, 2.0, 3.0]
        ((_, ok, bad),) = get_replies(session, "imu/bad/calibration")
        assert ok and bad["status"] == "none" and bad["revision"] == 2
        assert "revision 2 of bad's calibration cannot be read" in svc.output() and "the gyro bias of bad cannot be read" in svc.output()
    finally:
        session.close()
        svc.stop()


def test_a_handover_is_announced_filled_taken_once_and_goes_stale(tmp_path: Path) -> None:
    """``handovers``: an announced row (no state yet) is seen but stays; its state, once saved,
    is taken once; a device saved without a state frees its taker; a row past
    ``HANDOVER_MAX_AGE_S`` is ignored and deleted; all of it through a second connection, as
    two pool members see one file."""
    from service.store import HANDOVER_MAX_AGE_S

    path = tmp_path / "c.sqlite3"
    giver, taker = CalibrationStore(path), CalibrationStore(path)
    giver.mark_handovers("m1", ["a", "b", "c"])
    assert taker.take_handover("a") == ("m1", None) and taker.take_handover("a") == ("m1", None)
    assert taker.take_handover("nobody") is None
    giver.save_handovers("m1", {"a": b"\x81\xa1v\x01", "b": None})
    assert taker.take_handover("a") == ("m1", b"\x81\xa1v\x01")
    assert taker.take_handover("a") is None  # taken once
    assert taker.take_handover("b") is None  # nothing to wait for
    with raw_db(path) as db:
        db.execute("UPDATE handovers SET updated_unix_s = updated_unix_s - ? WHERE device = 'c'", (HANDOVER_MAX_AGE_S + 1.0,))
    assert taker.take_handover("c") is None
    with raw_db(path) as db:
        assert db.execute("SELECT COUNT(*) FROM handovers").fetchone()[0] == 0
    giver.mark_handovers("m1", ["d", "e"])
    with raw_db(path) as db:
        db.execute("UPDATE handovers SET updated_unix_s = updated_unix_s - ? WHERE device = 'd'", (HANDOVER_MAX_AGE_S + 1.0,))
    assert taker.purge_handovers() == 1 and taker.take_handover("e") == ("m1", None)
    # many at once (read in parts of 500 names): the ready one taken, the announced one seen
    giver.save_handovers("m1", {"f": b"\x80"})
    names = [f"n{i}" for i in range(1200)] + ["e", "f"]
    assert taker.take_handovers(names) == {"e": ("m1", None), "f": ("m1", b"\x80")}
    assert taker.take_handovers(names) == {"e": ("m1", None)}
    giver.close()
    taker.close()
