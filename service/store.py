"""Durable calibration store: SQLite in WAL mode, one row per stored revision.

History is kept; the latest revision of a device applies. A ``reset`` is stored as a
revision whose model is NULL (a tombstone), so revisions never repeat. Every write is one
transaction committed with ``synchronous=FULL`` before the caller replies, so a stored
calibration survives ``kill -9`` and power loss alike.

``handovers`` carries a device's whole streaming state from one ``--shard auto`` member to the
next when it moves (one row per device in transit, deleted when taken; ``AlignerService``).

The same file keeps each device's last well-known gyro bias (``gyro_biases``, one row per
device, no history): the aligner saves them all in one transaction every
``gyro_bias_save_s`` and when it stops, and a device's filter starts from its row.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from service.core.calibration import MagCalibration
from service.core.device import StoredCalibration

log = logging.getLogger("imu_aligner")

SCHEMA = """
CREATE TABLE IF NOT EXISTS calibrations (
    device TEXT NOT NULL,
    revision INTEGER NOT NULL,
    model TEXT,                 -- NULL: the calibration was reset at this revision
    hard_iron_uT TEXT,          -- JSON float[3]
    soft_iron TEXT,             -- JSON float[3][3]
    field_uT REAL,
    residual_uT REAL,
    coverage REAL,
    samples INTEGER,
    source TEXT NOT NULL,
    updated_unix_s REAL NOT NULL,
    PRIMARY KEY (device, revision)
);
CREATE TABLE IF NOT EXISTS gyro_biases (
    device TEXT PRIMARY KEY,
    bias_frd_rad_s TEXT NOT NULL,   -- JSON float[3], the filter's body frame FRD
    sigma_frd_rad_s TEXT NOT NULL,  -- JSON float[3], its 1-σ when it was saved
    updated_unix_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS handovers (
    device TEXT PRIMARY KEY,
    from_instance TEXT NOT NULL,
    state BLOB,                 -- MessagePack of Device.handover_state; NULL: coming (the member is stopping)
    updated_unix_s REAL NOT NULL
);
"""

HANDOVER_MAX_AGE_S = 30.0  # a handover row older than this is stale (its stream has moved on): ignored, deleted


BUSY_TIMEOUT_MS = 2000


class CalibrationStore:
    """SQLite calibration store. Thread-safe; writes are serialised by a lock."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        # a write waits this long for another process's lock (a second shard on the same file
        # holds it for milliseconds); the worker waits with it, so it is kept short
        self._db.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        """Close the database (idempotent)."""
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None  # type: ignore[assignment]

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Cursor]:
        """One write transaction under the lock: committed (``synchronous=FULL``) when the
        block ends, rolled back if it raises."""
        with self._lock:
            cur = self._db.cursor()
            cur.execute("BEGIN IMMEDIATE")
            try:
                yield cur
                cur.execute("COMMIT")
            except BaseException:
                cur.execute("ROLLBACK")
                raise

    def store(self, device: str, cal: MagCalibration | None, source: str) -> tuple[StoredCalibration | None, int]:
        """Store a new revision (``cal`` None: a reset); returns (stored, revision)."""
        now = time.time()
        with self._transaction() as cur:
            row = cur.execute("SELECT COALESCE(MAX(revision), 0) FROM calibrations WHERE device = ?", (device,)).fetchone()
            revision = int(row[0]) + 1
            if cal is None:
                cur.execute(
                    "INSERT INTO calibrations (device, revision, source, updated_unix_s) VALUES (?, ?, ?, ?)",
                    (device, revision, source, now),
                )
            else:
                cur.execute(
                    "INSERT INTO calibrations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        device,
                        revision,
                        cal.model,
                        json.dumps(cal.hard_iron_uT.tolist()),
                        json.dumps(cal.soft_iron.tolist()),
                        cal.field_uT,
                        cal.residual_uT,
                        cal.coverage,
                        cal.samples,
                        source,
                        now,
                    ),
                )
        stored = None if cal is None else StoredCalibration(cal, revision, now, source)
        return stored, revision

    def load_latest(self) -> dict[str, tuple[StoredCalibration | None, int]]:
        """Latest revision of every device: device → (stored or None after a reset, revision)."""
        with self._lock:
            rows = self._db.execute(
                """SELECT c.* FROM calibrations c
                   JOIN (SELECT device, MAX(revision) AS r FROM calibrations GROUP BY device) m
                   ON c.device = m.device AND c.revision = m.r"""
            ).fetchall()
        return {row[0]: (_row_to_stored(row), int(row[1])) for row in rows}  # a row that cannot be read: no calibration

    def latest(self, device: str) -> tuple[StoredCalibration | None, int] | None:
        """The latest revision of one device (as ``load_latest``), None when it has none."""
        with self._lock:
            row = self._db.execute("SELECT * FROM calibrations WHERE device = ? ORDER BY revision DESC LIMIT 1", (device,)).fetchone()
        return None if row is None else (_row_to_stored(row), int(row[1]))

    def revision(self, device: str, revision: int) -> StoredCalibration | None:
        """One stored revision (None: a reset, or no such revision)."""
        with self._lock:
            row = self._db.execute("SELECT * FROM calibrations WHERE device = ? AND revision = ?", (device, revision)).fetchone()
        return None if row is None else _row_to_stored(row)

    def history(self, device: str) -> list[tuple[StoredCalibration | None, int]]:
        """All revisions of a device, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM calibrations WHERE device = ? ORDER BY revision DESC", (device,)).fetchall()
        return [(_row_to_stored(r), int(r[1])) for r in rows]

    def save_biases(self, rows: list[tuple[str, list[float], list[float]]]) -> None:
        """Replace the remembered gyro bias of each (device, bias FRD rad/s, 1-σ rad/s), in
        one transaction."""
        if not rows:
            return
        now = time.time()
        with self._transaction() as cur:
            cur.executemany(
                "INSERT OR REPLACE INTO gyro_biases VALUES (?, ?, ?, ?)",
                [(device, json.dumps(bias), json.dumps(sigma), now) for device, bias, sigma in rows],
            )

    def mark_handovers(self, instance: str, devices: list[str]) -> None:
        """Say that ``instance`` is about to hand these devices over (rows without a state,
        filled by ``save_handovers``): their new owner waits for the state instead of starting
        afresh."""
        now = time.time()
        with self._transaction() as cur:
            cur.executemany("INSERT OR REPLACE INTO handovers VALUES (?, ?, NULL, ?)", [(d, instance, now) for d in devices])

    def save_handovers(self, instance: str, states: dict[str, bytes | None]) -> None:
        """The handed-over state of each device (None: it has none worth taking, and the row
        ``mark_handovers`` wrote for it goes), in one transaction."""
        now = time.time()
        with self._transaction() as cur:
            cur.executemany("INSERT OR REPLACE INTO handovers VALUES (?, ?, ?, ?)", [(d, instance, b, now) for d, b in states.items() if b is not None])
            cur.executemany("DELETE FROM handovers WHERE device = ? AND from_instance = ? AND state IS NULL", [(d, instance) for d, b in states.items() if b is None])

    def purge_handovers(self) -> int:
        """Delete the handover rows gone stale (devices handed over that no member took, their
        stream ended); returns how many."""
        with self._transaction() as cur:
            return cur.execute("DELETE FROM handovers WHERE updated_unix_s < ?", (time.time() - HANDOVER_MAX_AGE_S,)).rowcount

    def take_handover(self, device: str) -> tuple[str, bytes | None] | None:
        """(from instance, state) of a device in transit, None when there is none (or only a
        stale row, which goes). A row with its state is deleted as it is read: taken once; a
        row without one (``mark_handovers``: the state is coming) stays."""
        return self.take_handovers([device]).get(device)

    def take_handovers(self, devices: list[str]) -> dict[str, tuple[str, bytes | None]]:
        """``take_handover`` for many devices at once: one read (per 500 names) and at most one
        delete, so a member holding hundreds of devices looks for their states cheaply."""
        rows = []
        with self._lock:  # a plain read first: most devices a member meets are in nobody's transit
            for i in range(0, len(devices), 500):
                part = devices[i : i + 500]
                marks = ",".join("?" * len(part))
                rows += self._db.execute(f"SELECT device, from_instance, state, updated_unix_s FROM handovers WHERE device IN ({marks})", part).fetchall()  # noqa: S608 - placeholders only
        if not rows:
            return {}
        oldest = time.time() - HANDOVER_MAX_AGE_S
        taken = [(r[0], r[3]) for r in rows if r[2] is not None or float(r[3]) < oldest]
        if taken:
            with self._transaction() as cur:  # taken once (the rows read above, not newer ones)
                cur.executemany("DELETE FROM handovers WHERE device = ? AND updated_unix_s = ?", taken)
        return {str(r[0]): (str(r[1]), None if r[2] is None else bytes(r[2])) for r in rows if float(r[3]) >= oldest}

    def load_biases(self) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
        """device → (bias FRD rad/s, 1-σ rad/s, saved at unix s)."""
        with self._lock:
            rows = self._db.execute("SELECT device, bias_frd_rad_s, sigma_frd_rad_s, updated_unix_s FROM gyro_biases").fetchall()
        return {row[0]: parsed for row in rows if (parsed := self._bias_of_row(row)) is not None}

    def bias(self, device: str) -> tuple[np.ndarray, np.ndarray, float] | None:
        """One device's remembered gyro bias (as ``load_biases``), None when it has none."""
        with self._lock:
            row = self._db.execute("SELECT device, bias_frd_rad_s, sigma_frd_rad_s, updated_unix_s FROM gyro_biases WHERE device = ?", (device,)).fetchone()
        return None if row is None else self._bias_of_row(row)

    def _bias_of_row(self, row: tuple) -> tuple[np.ndarray, np.ndarray, float] | None:  # type: ignore[type-arg]
        d, b, s, u = row
        try:
            bias, sigma = np.array(json.loads(b), dtype=np.float64), np.array(json.loads(s), dtype=np.float64)
            if bias.shape != (3,) or sigma.shape != (3,) or not (np.all(np.isfinite(bias)) and np.all(np.isfinite(sigma))):
                raise ValueError("not two finite float[3]")
        except (ValueError, TypeError) as err:  # a damaged row costs that device its remembered bias, nothing else
            log.error("store %s: the gyro bias of %s cannot be read (%s); it starts without one", self.path, d, err)
            return None
        return bias, sigma, float(u)


def _row_to_stored(row: tuple) -> StoredCalibration | None:  # type: ignore[type-arg]
    """A stored revision, or None for a reset, and for a row that cannot be read (written by
    something else, or damaged): logged, and the device runs uncalibrated rather than the aligner
    not starting at all."""
    try:
        return _parse_row(row)
    except (ValueError, TypeError, KeyError) as err:
        log.error("store: revision %s of %s's calibration cannot be read (%s); it is treated as no calibration", row[1], row[0], err)
        return None


def _parse_row(row: tuple) -> StoredCalibration | None:  # type: ignore[type-arg]
    _device, revision, model, hard, soft, field_uT, residual, cov, samples, source, updated = row
    if model is None:
        return None
    if model not in ("hard_iron", "ellipsoid"):
        raise ValueError(f"model {model!r}")
    hard_iron, soft_iron = np.array(json.loads(hard), dtype=np.float64), np.array(json.loads(soft), dtype=np.float64)
    if hard_iron.shape != (3,) or soft_iron.shape != (3, 3) or not (np.all(np.isfinite(hard_iron)) and np.all(np.isfinite(soft_iron)) and np.isfinite(float(field_uT))):
        raise ValueError("not a finite float[3] offset, float[3][3] matrix and field")
    cal = MagCalibration(
        model=model,
        hard_iron_uT=hard_iron,
        soft_iron=soft_iron,
        field_uT=float(field_uT),
        residual_uT=float(residual or 0.0),
        coverage=float(cov or 0.0),
        samples=int(samples or 0),
    )
    return StoredCalibration(cal, int(revision), float(updated), source)
