"""The one module that owns the bus: subscribers, queryables, publishers, liveliness.

Threads:
- raw batches arrive in a zenoh FIFO channel that the worker itself drains: no Python
  callback thread per message, so the worker never waits for the GIL behind one (each
  ``put`` releases the GIL; a callback thread would take it every time). When there is no
  work the worker polls the channel at 0.1-1 ms, at 0.1-0.2 ms for 0.1 s after a run of
  several batches, and at up to 10 ms once no batch has come for 1 s (commands wake it at
  once; the first batch after a second of silence may wait up to 10 ms). Idle, the aligner
  takes 0.7 % of a core here instead of 3.5 % (a 20 ms poll: the same 0.7 %).
- DeviceInfo samples wait in a channel of their own, drained by the worker right after the raw
  one, so that a DeviceInfo sent before a batch is applied before it.
- zenoh's callback threads only enqueue (state queries, calibration commands)
  or answer read-only calibration and status queries from snapshots; they never run numerics.
- one worker thread owns every ``Device``: it drains commands (state queries among them)
  first, then runs of up to 32 batches: the core, the store, and the run's AttitudeBatches
  published back to back. Single writer, no locks around filter state.
- a short-lived writer thread saves the well-known gyro biases the worker collected, every
  ``gyro_bias_save_s`` (one transaction; at stop the worker's last ones are saved in place).

Overload policy: the batch queue (``fair_queue.FairQueue``: arrival order, one lane per
device) holds at most ``queue_batches`` batches; when full, the oldest batch is dropped whole
(never half a batch), unless its device holds less than its fair share of the queue: then the
oldest of a device above its share goes, so a device that floods loses its own batches and a
calm one nothing. Drops are counted in ``batches_dropped`` and
reported to the device as an ``overloaded`` diagnostic, a few devices per pass of the worker's
loop (a thousand at once would stall the batches after them).

A device that has not streamed here yet (no route: its first batch, or a DeviceInfo before it)
waits in a second such queue, the newcomers'; while streaming devices' batches wait, newcomers
get a quarter of the worker, and their drops are reported to a few devices a second in all. The
aligner holds at most ``max_devices`` devices: beyond, the devices silent for 10 s are
forgotten to make room, else the new one is refused ``overloaded`` (``devices_refused``). So a
client that invents a device name per batch costs the streaming devices neither batches nor
more than a bounded memory (``benchmarks/floods.py`` ``new-names``).
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import gc
import json
import logging
import sqlite3
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import zenoh

from schemas.codec import ENCODING, decode, decode_map, encode
from schemas.errors import ProtocolError
from schemas.messages import CalibrationCommand, DeviceInfo, valid_device
from service import __version__
from service.core import kernel_cache
from service.core.batch_kernel import check_batch, new_mag_samples
from service.core.calibration import MagCalibration
from service.core.device import FILTERS, WIRE_BUFFER_BYTES, Device, StoredCalibration, bias_above_alignment, calibration_record, decode_batch, fit_and_gate
from service.fair_queue import FairQueue
from service.settings import ServiceSettings
from service.stop import StopFlag
from service.store import CalibrationStore
from service.zenoh_config import SessionOpenError, open_session

log = logging.getLogger("imu_aligner")
_POLL_MIN_S, _POLL_MAX_S = 1e-4, 1e-3  # the idle worker's poll of the raw channel
_POLL_BUSY_S, _BUSY_FOR_S = 2e-4, 0.1  # the poll's ceiling for 0.1 s after a run of several batches
_POLL_QUIET_S, _QUIET_AFTER_S = 0.01, 1.0  # the poll once no batch has come for 1 s (idle CPU)
_RUN_BATCHES = 32  # batches handled between two looks at the raw channel, the clock and the store
_SIGNAL_POLL_S = 0.2  # how often the main thread looks for a signal while it waits
_HANDOVER_S = 0.2  # an auto pool member's clean stop: how long it answers after leaving the pool
# a stop waits this long for the worker's batch in hand before it says why it waits, and this
# long in all (a first run's kernel compilation holds the worker for up to ≈35 s)
_STOP_QUIET_S, _STOP_WORKER_S = 0.5, 10.0
_KERNELS_READY = threading.Event()  # the warm-up compiled or loaded the hot path's kernels (this process)
_HANDOVER_WAIT_S = 2.0  # how long a member holds a device's batches for the state its previous owner is writing
_JOIN_HOLD_S = 1.5  # a member that joins a pool holds the devices it gains this long for their states
_HELD_MAX_BATCHES = 1000  # a held device's batches beyond this: it starts afresh instead (memory stays bounded)
_INFO_CHANNEL = 4096  # DeviceInfo samples waiting for the worker
_QUEUED_WAIT_S = 3.0  # a state query for a device whose first batches are queued waits this long at most for them (less than the CLI query timeout, 5 s)
_QUERIES_WAITING = 1000  # state and calibration queries waiting for the worker; more: overloaded
_DEVICE_LINES_PER_MIN = 100  # INFO lines about single devices a minute (``_LogBudget``)
_CROWDED_FORGET_S = 10.0  # at max_devices, devices silent this long are forgotten for new ones
_CROWDED_SLICE, _CROWDED_EVERY_S = 500, 0.05  # ... looked at this many at a time, at most this often
_NEWCOMERS_RUN_S = 0.002  # a run of batches ends once newcomers have had this long of it
_DECLARE_AT_BATCH = 2  # a device's attitude publisher is declared at this batch (the ones before: ``_Put``)
_NEWCOMER_DIAG_PER_S = 5  # devices not streaming yet told of their drops or refusal a second, all together (a name per batch: one each)
_BATCH_TIME_PER_COMMAND_TIME = 3.0  # while batches wait, they get this much of the worker's time per unit a command took
_INFO_KEPT = 4  # a device's DeviceInfos applied per pass of the worker (older ones of the same pass: dropped)
_HELD_POLL_S = 0.01  # how often the worker looks for the states of held devices
_HELD_PER_PASS = 8  # held devices resumed per pass of the worker's loop: the queue's batches go between
_OVERLAP_STATUS_WAIT_S = 2.0  # how long an instance waits for another aligner's status to tell how it shards
_POOL_NAME_WAIT_S = 12.0  # how long a new pool member waits for an old one of its name to go


class _Put:
    """A device's first AttitudeBatch, published without a publisher of its own (``session.put``:
    the same key, encoding and order). zenoh 1.10's ``declare_publisher`` costs more the more
    publishers the session has (each declaration scans them all), and so does a put to a key
    without one (``benchmarks/zenoh_keys.py``); a client inventing a device name per batch
    made the aligner declare one per name, each slower than the last, and its worker spent
    182 of 187 samples there. The publisher is declared at the device's second batch
    (``_DECLARE_AT_BATCH``), so the names that send once never have one."""

    __slots__ = ("key", "session")

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.session, self.key = session, key

    def put(self, wire: bytes) -> None:
        self.session.put(self.key, wire, encoding=_ENC)


class _Held:
    """A device in transit to this pool member: its batches since it came, held until its
    previous owner's state (``Device.handover_state``) is in the store or the wait is over."""

    __slots__ = ("batches", "since", "source", "state", "until")

    def __init__(self, since: float, row: tuple[str, bytes | None] | None, until: float) -> None:
        self.since = since
        self.source, self.state = row if row is not None else ("", None)
        self.until = until  # then it starts afresh, state or not
        self.batches: list[tuple[str, Any]] = []  # (raw key, payload), or (info key, _Info)


class _Info:
    """A DeviceInfo in its device's lane of the worker's queue (``_pull_info``), among the
    raw samples: decoded, or its payload, decoded when its turn comes (``_apply_info``)."""

    __slots__ = ("info", "key", "name", "stamp")

    def __init__(self, key: str, name: str, info: DeviceInfo | bytes, stamp: Any) -> None:
        self.key, self.name, self.info = key, name, info
        self.stamp = stamp  # its zenoh timestamp (None: not stamped)


def _drained(sub: Any, limit: int) -> Iterator[Any]:
    """Up to ``limit`` samples a FIFO-channel subscriber holds now, oldest first (none once
    ``stop`` has undeclared it)."""
    for _ in range(limit):
        try:
            sample = sub.try_recv()
        except zenoh.ZError:  # undeclared by stop()
            return
        if sample is None:
            return
        yield sample


def _stamp(item: Any) -> Any:
    """The zenoh timestamp of a queue item (``_Info`` or a raw sample), None if not stamped."""
    return item.stamp if type(item) is _Info else item.timestamp


def _stamp_order(item: Any) -> int:
    """A sort key: the timestamp's time (NTP64; one router's clock, so a device's items sort
    in the order they came), unstamped items last."""
    stamp = _stamp(item)
    return stamp.get_time_as_ntp64() if stamp is not None else 1 << 64


class ServiceStartError(RuntimeError):
    """The aligner cannot start as configured (the message says why)."""


_DIAG_PER_PASS = 8  # drop diagnostics sent per pass of the worker's loop
_PUT_GROUP = 8  # AttitudeBatches published together (at most this many batches of delay)
_ENC = zenoh.Encoding(ENCODING)
_LIBC_NAME = ctypes.util.find_library("c") if sys.platform.startswith("linux") else None
_LIBC = ctypes.CDLL(_LIBC_NAME) if _LIBC_NAME else None
if _LIBC is not None and not hasattr(_LIBC, "malloc_trim"):  # not glibc
    _LIBC = None
_TRIM_AFTER_BATCHES = 500  # a backlog this long (or the whole queue), once drained, gives its memory back


def _trim_heap() -> None:
    """Give the C heap's free pages back to the system (glibc ``malloc_trim``; elsewhere nothing).

    Measured with ``benchmarks/load.py --devices 1000 --batch 10``: the memory per device beyond
    the empty service was 13.8-22.3 KB over 11 runs without it (median 17.6; the start's backlog,
    when every device is new at once, left its high-water mark resident), 12.4-16.5 KB over 8
    runs with it. Latency and CPU per sample did not change."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _warm_up_kernels() -> None:
    """Compile (first run on a machine) or load the numba kernels of the hot path."""
    from service.core.device import DeviceDefaults

    first = {"v": 1, "seq": 0, "t": [0.0, 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2, "mag": [[20.0, 0.0, -40.0], None], "frame": "FLU"}
    second = {**first, "seq": 1, "t": [0.02, 0.03]}
    for name in FILTERS:
        dev = Device("warm-up", DeviceDefaults(filter=name))
        dev.process_to_wire(*decode_batch(encode(first)))  # the full path
        if dev.wire_from_payload(encode(second)) is None:  # the hot path
            raise RuntimeError("the hot path declined the warm-up batch")
    t, acc, gyr, mag = np.array([0.0, 0.01]), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3))
    check_batch(t, acc, gyr, mag)


def _readable_seq(payload: bytes) -> int | None:
    """The ``seq`` of a rejected batch, when it carried a readable one (for its diagnostic)."""
    try:
        seq = decode_map(payload).get("seq")
    except ProtocolError:
        return None
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


class _LogBudget:
    """INFO lines about single devices, at most ``per_min`` a minute; the others are counted
    and summed up in one line when the next minute's first comes. A fleet starting, a pool
    handing a thousand devices over, or a client inventing a device name per batch would
    otherwise write a line per device (thousands a second)."""

    def __init__(self, per_min: int) -> None:
        self.per_min = per_min
        self.since, self.lines, self.held_back = -1e9, 0, 0

    def info(self, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self.since >= 60.0:
            if self.held_back:
                log.info("%d lines about single devices not written in the last %.0f s (at most %d a minute)", self.held_back, now - self.since, self.per_min)
            self.since, self.lines, self.held_back = now, 0, 0
        if self.lines < self.per_min:
            self.lines += 1
            log.info(fmt, *args)
        else:
            self.held_back += 1


class _RateLimiter:
    """Token bucket per device for diagnostics (forgotten all at once at 100,000 devices, so
    a client inventing names cannot grow it without bound)."""

    def __init__(self, per_s: float, burst: float) -> None:
        self.per_s, self.burst = per_s, burst
        self.tokens: dict[str, tuple[float, float]] = {}

    def allow(self, key: str) -> bool:
        now = time.monotonic()
        found = self.tokens.get(key)
        if found is None and len(self.tokens) >= 100_000:
            self.tokens.clear()
        tokens, last = found or (self.burst, now)
        tokens = min(self.burst, tokens + (now - last) * self.per_s)
        if tokens >= 1.0:
            self.tokens[key] = (tokens - 1.0, now)
            return True
        self.tokens[key] = (tokens, now)
        return False


def shard_of(device: str, shards: int) -> int:
    """The shard that owns ``device`` among ``shards``: CRC-32 of its name, so every instance,
    on any machine and in any run, computes the same owner."""
    return zlib.crc32(device.encode()) % shards


def pool_owner(device: str, members: tuple[str, ...]) -> str:
    """The member of an ``auto`` pool that owns ``device``: rendezvous (highest random weight)
    hashing, the CRC-32 of member and device name. Every member computes the same owner from
    the same members; when one leaves only its devices move (spread over the others), and when
    it comes back it gets the same ones back."""
    return max(members, key=lambda m: (zlib.crc32(f"{m}/{device}".encode()), m))


class AlignerService:
    """The aligner: start, run until stopped, stop (twice is fine)."""

    def __init__(self, settings: ServiceSettings, session: zenoh.Session | None = None) -> None:
        self.settings = settings
        self.defaults = settings.device_defaults()
        self.devices: dict[str, Device] = {}
        self.store = CalibrationStore(settings.store)
        self._own_session = session is None
        self._session = session
        self._batches = FairQueue(settings.queue_batches)  # the worker's own: raw samples (and _Info) by raw key
        # the same for devices that have not streamed here yet (no route, ``_queue``): while the
        # others' batches wait, these get a quarter of the worker (``_newcomer_debt``), so a client
        # that invents a device name per batch cannot crowd the streaming devices out
        self._newcomers = FairQueue(settings.queue_batches, transient=True)
        self._newcomer_debt = 0.0
        self._device_log = _LogBudget(_DEVICE_LINES_PER_MIN)  # "new device ..." and handover lines
        self._crowded_due = 0.0  # no look for devices to forget for a new one before (``_room_for``)
        self._crowded_names: list[str] = []  # the devices still to look at in this round
        self._crowded_forgotten = 0  # forgotten for new ones since the last log line
        self._crowded_logged_at = -1e9
        self._refusal_logged_at = -1e9
        self._newcomer_diag = _RateLimiter(_NEWCOMER_DIAG_PER_S, _NEWCOMER_DIAG_PER_S)  # one bucket for all refusals (``_refuse``)
        self._waiting: list[tuple[str, Any]] = []  # DeviceInfos and the batches after them, for one pass (``_queue_pass``)
        self._raw_sub: Any = None
        self._channel_batches = 0
        self._commands: collections.deque[tuple[str, Any]] = collections.deque()
        self._queries_waiting = 0  # state and calibration queries in _commands (at most _QUERIES_WAITING)
        # the worker's time the waiting batches are owed for the commands it ran meanwhile: while
        # batches wait, commands get a quarter of the worker (a client asking imu/*/state in a
        # loop once kept every batch waiting)
        self._command_debt = 0.0
        self._cv = threading.Condition()
        self._stop = threading.Event()  # the worker's: set by stop()
        self._stop_requested = StopFlag()  # wait()'s: set by request_stop() (a signal handler: no lock)
        self._stopped = False
        self._worker: threading.Thread | None = None
        self._decl: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._snap_calib: dict[str, dict[str, Any]] = {}
        self._snap_calib_t: dict[str, float] = {}
        self._calib_dirty: set[str] = set()
        self._diag_limit = _RateLimiter(settings.diagnostics_per_s, max(settings.diagnostics_per_s, 5.0))
        self.started_mono = time.monotonic()
        self.counters = {"samples_in": 0, "batches_in": 0, "batches_rejected": 0, "batches_dropped": 0, "infos_dropped": 0, "devices_refused": 0}
        self._rate_window: collections.deque[list[float]] = collections.deque()  # [start, samples] per 0.1 s
        self._routes: dict[str, tuple[Device, Any]] = {}  # raw key → device and its attitude publisher
        self._wire_buffer = np.empty(WIRE_BUFFER_BYTES, dtype=np.uint8)  # the worker's encoder scratch
        self._dropped: dict[str, int] = {}  # raw key → batches (info key → DeviceInfos) dropped since the last collection
        self._newcomers_dropped = 0  # devices among them whose batches the newcomers' queue dropped (a few a second are told)
        self._drop_reports: dict[str, int] = {}  # raw key → dropped batches (info key → DeviceInfos) to report
        self._dropped_reported = time.monotonic()
        self._stored_biases: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # for devices not seen yet
        self._bias_saved_at: dict[str, int] = {}  # device → its batch count when its bias was last saved
        self._bias_due = time.monotonic() + settings.gyro_bias_save_s
        self._bias_writer: threading.Thread | None = None
        # forgetting silent devices (``forget_after_s``): what a device's next batch needs back
        # (its calibration and revision, its DeviceInfo), and each device's activity as last seen
        self._dormant: dict[str, tuple[StoredCalibration | None, int, DeviceInfo | None]] = {}
        self._activity: dict[str, tuple[int, float]] = {}  # device → (batches + rejected, since when)
        self._forget_every = min(max(settings.forget_after_s / 4.0, 0.25), 60.0)
        self._forget_due = time.monotonic() + self._forget_every
        # a backlog's buffers (zenoh's and the queued payloads) stay in the C heap once freed and
        # the process keeps them resident: once a long backlog has drained, they go back to the
        # system, at most once a second (``_trim_heap``, 0.5-1 ms at 1,000 devices)
        self._trim_after = min(_TRIM_AFTER_BATCHES, settings.queue_batches)
        self._backlog_peak = 0  # the most batches queued since the heap was last trimmed
        self._trimmed_at = 0.0
        # sharding (``shard``): this instance serves the devices whose shard_of is its index;
        # raw keys already judged, so the judgement costs one dict lookup per batch
        # ``auto`` (``_pool``): the live members' instance names instead, and every device's
        # DeviceInfo kept, since the owner may change (``_infos_seen``)
        self._pool: tuple[str, ...] | None = None
        if settings.shard == "auto":
            self._shard, self._shards = 0, 1
            self._pool = (settings.instance,)
        else:
            self._shard, self._shards = settings.shard
        self._sharded = self._shards > 1 or self._pool is not None
        self._mine: dict[str, bool] = {}
        self._infos_seen: dict[str, DeviceInfo] = {}
        self._pool_token: Any = None
        self._info_sub: Any = None
        # handovers (``--shard auto``): a device that moves from one member to another carries
        # its whole streaming state through the store (``_take_held``); meanwhile its batches wait
        self._held: dict[str, _Held] = {}
        self._held_batches = 0  # in all of them; at most queue_batches (then devices start afresh)
        # devices whose state this member wrote for another, resumed from another's, and started
        # afresh although handed over (the state refused, or announced and not written in time)
        self._handovers = {"given": 0, "resumed": 0, "afresh": 0}
        self._held_due = 0.0
        self._join_hold_until = 0.0  # set when joining a pool that has members: they will hand devices over
        self._pool_settled_at = 0.0  # _HANDOVER_WAIT_S after the pool last changed: devices may be in transit
        self._waiting_queries: list[tuple[float, str, zenoh.Query]] = []  # state queries for a device in transit (until, name, query)
        p = settings.imu_prefix
        self.key_raw = f"{p}/*/raw"
        self.key_info = f"{p}/*/info"
        self.key_state = f"{p}/*/state"
        self.key_calib = f"{p}/*/calibration"
        self.key_status = f"{settings.aligner_prefix}/{settings.instance}/status"
        if self._pool is None:
            self._load_store()

    # ----- lifecycle -----------------------------------------------------------------
    def _load_store(self) -> None:
        """The calibrations and remembered biases of the devices this instance owns. An auto
        pool member (once it knows the members, ``_join_pool``) keeps only their calibration
        records, for the queries: it reads each device's calibration and bias when it takes the
        device (``_take_over``), as for the devices it gains later."""
        latest = self.store.load_latest()
        if self._pool is not None:
            for name, (stored, revision) in latest.items():
                if self._owns(name):
                    self._snap_calib[name] = calibration_record(name, stored, revision, None)
            return
        for name, (stored, revision) in latest.items():
            if not self._owns(name):  # a store shared with the other shards' instances
                continue
            dev = self._device(name, log_new=False)
            dev.set_calibration(stored, revision)
            self._snap_calib[name] = dev.record()
        # a remembered bias does not make a device known (no state, no calibration record): it
        # waits for the device's first message
        for name, (bias, sigma, _saved) in self.store.load_biases().items():
            if not self._owns(name):
                continue
            if name in self.devices:
                self.devices[name].set_remembered_bias(bias, sigma)
            else:
                self._stored_biases[name] = (bias, sigma)

    def _save_biases(self, wait: bool) -> None:
        """Save the gyro bias of every device that streamed since its last save and whose bias
        is known well (``Device.remember_bias``), in one transaction; off the worker thread
        unless ``wait`` (at stop). A crash loses at most ``gyro_bias_save_s`` of them."""
        rows = [row for name, dev in self.devices.items() if (row := self._bias_row(name, dev, dev.remember_bias())) is not None]
        self._write_biases_off_worker(rows, wait)

    def _bias_row(self, name: str, dev: Device, known: tuple[np.ndarray, np.ndarray] | None) -> tuple[str, list[float], list[float]] | None:
        """The store row of a device's remembered bias, when it has one and streamed since its
        last save (then counted as saved)."""
        if known is None or dev.batches == self._bias_saved_at.get(name, 0):
            return None
        self._bias_saved_at[name] = dev.batches
        return name, known[0].tolist(), known[1].tolist()

    def _write_biases_off_worker(self, rows: list[tuple[str, list[float], list[float]]], wait: bool) -> None:
        if self._bias_writer is not None:
            self._bias_writer.join()  # one save at a time (they take milliseconds, once a minute)
            self._bias_writer = None
        if wait:
            self.store.save_biases(rows)
        elif rows:
            self._bias_writer = threading.Thread(target=self._write_biases, args=(rows,), name="bias-writer", daemon=True)
            self._bias_writer.start()

    def _write_biases(self, rows: list[tuple[str, list[float], list[float]]]) -> None:
        try:
            self.store.save_biases(rows)
        except Exception:  # a failed save loses remembered biases only; the service goes on
            log.exception("saving %d gyro biases failed", len(rows))

    def start(self) -> None:
        """Open the session (unless given one) and declare everything."""
        # zenoh's callback threads and the worker share the GIL; the default 5 ms switch
        # interval would add up to 5 ms of latency to every batch
        sys.setswitchinterval(0.0005)
        s = self.settings
        if self._session is None:
            mode = s.mode if s.mode is not None else (None if s.zenoh_config is not None else "router")
            try:  # a port in use, an endpoint that does not parse, ...: one line, no traceback
                self._session = open_session(
                    mode=mode,
                    listen=s.listen if s.listen else None,
                    connect=s.connect if s.connect else None,
                    config_file=s.zenoh_config,
                    embedded_defaults=s.zenoh_config is None,
                    max_devices=s.max_devices,
                )
            except SessionOpenError as err:
                raise ServiceStartError(str(err)) from None
        sess = self._session
        # compile (first run on a machine) or load (later) the mekf kernel off the hot path
        if not kernel_cache.kernels_cached("mekf_kernel.run_wire-*.nbi"):
            where = kernel_cache.CACHE_DIR or "NUMBA_CACHE_DIR"
            log.info("first run on this machine: compiling the numerical kernels into %s (about 35 s on 2 cores); batches wait in the queue meanwhile", where)
        threading.Thread(target=self._warm_up, name="kernel-warm-up", daemon=True).start()
        # the channel must not fill while the worker is inside one batch: a full channel would
        # push back on the publishers instead of letting the queue drop its oldest batches
        self._channel_batches = 2 * self.settings.queue_batches + 256
        # subscribed before a pool member declares its token: the batches of the devices the
        # others release when they see it come are all here (the worker sorts them out later)
        self._raw_sub = sess.declare_subscriber(self.key_raw, zenoh.handlers.FifoChannel(self._channel_batches))
        self._decl.append(self._raw_sub)
        if self._pool is not None:
            self._join_pool(sess)  # declares the rest before its pool token
        else:
            self._declare_inputs(sess)
            self._watch_other_aligners(sess)
        self._decl.append(sess.liveliness().declare_token(f"{s.aligner_prefix}/{s.instance}"))
        self._worker = threading.Thread(target=self._run, name="aligner-worker", daemon=True)
        self._worker.start()
        log.info(
            "imu-aligner %s started: instance=%s mode=%s listen=%s connect=%s store=%s devices_in_store=%d",
            __version__,
            s.instance,
            self._mode_of(),
            s.listen,
            s.connect,
            s.store,
            len(self.devices),
        )
        why = bias_above_alignment(self.defaults.filter_params.acc_bias_m_s2, self.defaults.thresholds)
        if why is not None:
            log.warning("every device without a DeviceInfo acc_bias_m_s2 of its own: %s", why)

    def _declare_inputs(self, sess: zenoh.Session) -> None:
        """The DeviceInfo subscriber and the queryables."""
        # DeviceInfo in a channel too, drained by the worker right after the raw one: a DeviceInfo
        # sent before a batch is then applied before it (as a callback it could come later:
        # seen once in 200 devices that sent their DeviceInfo and first batch back to back)
        self._info_sub = sess.declare_subscriber(self.key_info, zenoh.handlers.FifoChannel(_INFO_CHANNEL))
        self._decl.append(self._info_sub)
        self._decl.append(sess.declare_queryable(self.key_state, self._on_state_query))
        self._decl.append(sess.declare_queryable(self.key_calib, self._on_calib_query))
        self._decl.append(sess.declare_queryable(self.key_status, self._on_status_query))

    def _join_pool(self, sess: zenoh.Session) -> None:
        """Declare this instance's pool token, learn the members already there (before the
        first batch, so that it takes only its own devices from the start) and follow the
        members coming and going."""
        s = self.settings
        pool_key = f"{s.aligner_prefix}/*/pool"
        # a member of our name already there would serve the same devices: it may be this
        # instance's previous run, killed on a machine whose links have not closed yet, which
        # the others notice within zenoh's lease (10 s by default); anything else is a mistake
        deadline = time.monotonic() + _POOL_NAME_WAIT_S
        while True:
            members = {self._member_of(str(r.ok.key_expr)) for r in sess.liveliness().get(pool_key, timeout=1.0) if r.ok is not None}
            if s.instance not in members:
                break
            if time.monotonic() > deadline:
                raise ServiceStartError(f"another aligner named {s.instance!r} is in the auto pool on {s.aligner_prefix}/*/pool; give each instance its own --instance")
            time.sleep(0.5)
        if members:  # they hand this member its devices (``_pool_changed``) as they see it come
            self._join_hold_until = time.monotonic() + _JOIN_HOLD_S
        try:
            self.store.purge_handovers()  # devices handed over once that nobody took (their stream ended)
        except sqlite3.Error as err:
            log.warning("the store's stale handovers could not be deleted: %s", err)
        self._pool = tuple(sorted(members | {s.instance}))
        # answering before the others see this member come: once they see it, they release its
        # devices and answer no query for them (a member that answered only later left a gap
        # in which nobody answered a device's state query)
        self._declare_inputs(sess)
        self._pool_token = sess.liveliness().declare_token(f"{s.aligner_prefix}/{s.instance}/pool")
        self._decl.append(self._pool_token)
        # an instance on the bus outside the pool (unsharded or --shard K/N) answers devices
        # the pool answers too: say so (the operator's choice, not refused)
        outside = sorted({str(r.ok.key_expr)[len(s.aligner_prefix) + 1 :] for r in sess.liveliness().get(f"{s.aligner_prefix}/*", timeout=1.0) if r.ok is not None} - set(self._pool))
        if outside:
            log.warning("aligners on the bus outside the auto pool: %s; they and the pool may answer the same devices twice (start every instance with --shard auto)", ", ".join(outside))
        self._load_store()
        # history: a member that came between the get above and this subscriber is not missed
        # (the tokens already known arrive again and change nothing)
        self._decl.append(sess.liveliness().declare_subscriber(pool_key, self._on_pool, history=True))
        log.info("auto pool: %d members (%s)", len(self._pool), ", ".join(self._pool))

    def _watch_other_aligners(self, sess: zenoh.Session) -> None:
        """An unsharded or ``--shard K/N`` instance warns of every other aligner on the bus that
        answers devices it answers too (their consumers then get two AttitudeBatches per
        RawBatch and two replies per query): one already there when it starts, and one that
        comes later. The other instance says the same of this one. A pool checks its outsiders
        when it joins (``_join_pool``)."""
        s = self.settings
        if any(r.ok is not None for r in sess.liveliness().get(f"{s.aligner_prefix}/{s.instance}", timeout=1.0)):
            log.warning("another aligner named %r is on this bus; both answer the same keys (give each instance its own --instance)", s.instance)

        def on_token(sample: zenoh.Sample) -> None:
            other = str(sample.key_expr)[len(s.aligner_prefix) + 1 :]
            if sample.kind == zenoh.SampleKind.PUT and other != s.instance and not self._stop.is_set():
                threading.Thread(target=self._warn_if_overlapping, args=(sess, other), name="overlap-check", daemon=True).start()

        self._decl.append(sess.liveliness().declare_subscriber(f"{s.aligner_prefix}/*", on_token, history=True))

    def _warn_if_overlapping(self, sess: zenoh.Session, other: str) -> None:
        """Ask ``other``'s status how it shares the devices and warn when it shares ours."""
        try:
            replies = [r.ok for r in sess.get(f"{self.settings.aligner_prefix}/{other}/status", timeout=_OVERLAP_STATUS_WAIT_S) if r.ok is not None]
            status = msgpack.unpackb(replies[0].payload.to_bytes()) if replies else None
        except Exception as err:  # a session closing under us, a reply that is not ours
            log.debug("the status of aligner %r could not be read: %s", other, err)
            return
        if not isinstance(status, dict):
            return  # gone already, or not an aligner of this protocol
        mine = "unsharded" if self._shards == 1 else f"--shard {self._shard}/{self._shards}"
        pool, shard = status.get("pool"), status.get("shard")
        if pool is not None:
            theirs, overlaps = f"in the auto pool {', '.join(map(str, pool))}", True
        elif isinstance(shard, list) and len(shard) == 2:
            theirs, overlaps = f"--shard {shard[0]}/{shard[1]}", self._shards == 1 or shard[1] != self._shards or shard[0] == self._shard
        else:
            theirs, overlaps = "unsharded", True
        if overlaps:
            log.warning(
                "aligner %r (%s) is on this bus and answers devices this one (%s) answers: each of them gets two AttitudeBatches per RawBatch and two replies per query "
                "(run every instance with --shard auto, or --shard K/N with one N and distinct K)",
                other,
                theirs,
                mine,
            )

    def _member_of(self, token_key: str) -> str:
        return token_key[len(self.settings.aligner_prefix) + 1 : -len("/pool")]

    def _on_pool(self, sample: zenoh.Sample) -> None:
        with self._cv:
            self._commands.append(("pool", (self._member_of(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)))
            self._cv.notify()

    def _pool_changed(self, member: str, alive: bool) -> None:
        """A member came or went: the devices this instance no longer owns are released (their
        bias saved, everything else dropped: the new owner reads the calibration from the
        store); the ones it gains are taken when their next batch comes."""
        current = set(self._pool or ())
        members = current | {member} if alive else current - {member}
        members.add(self.settings.instance)  # our own token's coming and going is no news
        if tuple(sorted(members)) == self._pool:
            return
        self._pool = tuple(sorted(members))
        self._pool_settled_at = time.monotonic() + _HANDOVER_WAIT_S
        self._mine.clear()
        released = [name for name in list(self.devices) if not self._owns(name)]
        if released and alive:  # to the member that came: their states, for it to go on from
            self._save_handovers({name: self.devices[name] for name in released})
        for name in [n for n in self._held if not self._owns(n)]:
            self._held_batches -= len(self._held.pop(name).batches)  # in transit to this member, now another's: its batches are the other's to answer
        rows = [row for name in released if (row := self._drop_device(name)) is not None]
        for name in [n for n in self._snap_calib if not self._owns(n)]:
            del self._snap_calib[name]
        for name in [n for n in self._dormant if not self._owns(n)]:
            del self._dormant[name]
        for name in [n for n in self._stored_biases if not self._owns(n)]:
            del self._stored_biases[name]
        self._write_biases_off_worker(rows, wait=False)
        log.info("auto pool: %s %s; %d members (%s); released %d devices, %d remain", member, "joined" if alive else "left", len(self._pool), ", ".join(self._pool), len(released), len(self.devices))

    def _save_handovers(self, devices: dict[str, Device | None]) -> None:
        """The handover state of each device (``Device.handover_state``) into the store, for
        the member that takes it; a device without one frees its new owner from waiting."""
        states: dict[str, bytes | None] = {}
        for name, dev in devices.items():
            snap = dev.handover_state() if dev is not None else None
            states[name] = None if snap is None else msgpack.packb(snap)
        try:
            self.store.save_handovers(self.settings.instance, states)
        except sqlite3.Error as err:
            log.warning("handing over %d devices: the store could not be written (%s); they start afresh on the others", len(states), err)
            return
        given = sum(b is not None for b in states.values())
        self._handovers["given"] += given
        log.info("auto pool: handed %d devices over (%d with a state to go on from)", len(states), given)

    def _hold(self, name: str, key: str, payload: bytes) -> bool:
        """A batch of a device new to this pool member: held (True) while its previous owner's
        state may still come (``mark_handovers`` said so, or this member has just joined and the
        others are releasing its devices); then ``_take_held`` goes on from the state."""
        held = self._held.get(name)
        if held is None:
            if not valid_device(name):
                return False  # rejected on the full path, as anywhere
            try:
                row = self.store.take_handover(name)
            except sqlite3.Error as err:
                log.error("taking over %s: the store could not be read (%s); it starts afresh", name, err)
                return False
            if row is None and time.monotonic() >= self._join_hold_until:
                return False  # nobody hands it over: a new device, or its owner failed
            if self._held_batches >= self.settings.queue_batches:
                return False  # held batches are queued batches too: the queue's bound holds
            now = time.monotonic()
            # a state announced is waited for up to _HANDOVER_WAIT_S; otherwise until the join window ends
            held = self._held[name] = _Held(now, row, now + _HANDOVER_WAIT_S if row is not None else self._join_hold_until)
            self._held_due = 0.0
        held.batches.append((key, payload))
        self._held_batches += 1
        if len(held.batches) >= _HELD_MAX_BATCHES or self._held_batches >= self.settings.queue_batches:
            held.until = 0.0  # started afresh at the next look
            self._held_due = 0.0
        return True

    def _take_held(self) -> None:
        """Held devices whose state has come, or whose wait is over: resumed (or started
        afresh), and their held batches run in order, those their previous owner answered
        skipped."""
        now = time.monotonic()
        self._held_due = now + _HELD_POLL_S
        outgoing: list[tuple[Any, bytes]] = []
        waiting = [name for name, held in self._held.items() if held.state is None]
        try:
            rows = self.store.take_handovers(waiting) if waiting else {}
        except sqlite3.Error:
            rows = {}
        for name, row in rows.items():  # every state read is kept: it was taken from the store
            held = self._held[name]
            held.source, held.state = row
            if row[1] is None:  # announced, not written yet
                held.until = max(held.until, held.since + _HANDOVER_WAIT_S)
        resumed = 0
        for name, held in list(self._held.items()):
            if held.state is None and now < held.until:
                continue
            if resumed >= _HELD_PER_PASS:
                self._held_due = now  # the others at the next pass, after a run of the queue's batches
                break
            del self._held[name]
            self._held_batches -= len(held.batches)
            resumed += 1
            dev = self._device(name)
            last_seq = None
            if held.state is not None:
                try:
                    snap = msgpack.unpackb(held.state)
                    why = dev.resume(snap) if isinstance(snap, dict) else "not a map"
                except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as err:
                    why = f"not MessagePack ({err})"
                if why is None:
                    self._handovers["resumed"] += 1
                    last_seq = dev.last_seq
                    self._device_log.info("device %s: goes on from %s's state at seq %s (%d batches held)", name, held.source, last_seq, len(held.batches))
                else:
                    log.warning("device %s: the state handed over by %s cannot be resumed (%s); it starts afresh", name, held.source, why)
            else:
                self._device_log.info("device %s: no state handed over; it starts afresh (%d batches held)", name, len(held.batches))
            if last_seq is None and held.source:  # announced or written, but not resumed
                self._handovers["afresh"] += 1
            for key, payload in held.batches:
                if type(payload) is _Info:  # sent while held: after the state, in order
                    self._apply_info(payload)
                    continue
                if last_seq is not None and (seq := _readable_seq(payload)) is not None and 0 < seq <= last_seq:
                    continue  # answered by the previous owner
                try:
                    self._handle_batch(key, payload, outgoing)
                except Exception:
                    log.exception("internal error while handling a batch")
                if len(outgoing) >= _PUT_GROUP:
                    self._put_all(outgoing)
        self._put_all(outgoing)

    @staticmethod
    def _warm_up() -> None:
        t0 = time.monotonic()
        _warm_up_kernels()
        took = time.monotonic() - t0
        _KERNELS_READY.set()
        if took > 2.0:  # compiled, not loaded: say why the first batches waited
            log.info("numerical kernels compiled in %.0f s (the first run on this machine; later runs load them from numba's cache in under a second)", took)
        # numba and zenoh leave a few hundred thousand long-lived objects: moved out of the
        # cyclic collector's view, so its full passes (tens of ms each) stop pausing the worker;
        # per-batch garbage is acyclic and freed by reference counting anyway
        gc.collect()
        gc.freeze()

    def _mode_of(self) -> str:
        """The session's mode as configured (for the start log line)."""
        s = self.settings
        if s.mode is not None:
            return s.mode
        if s.zenoh_config is not None:
            try:
                return str(json.loads(zenoh.Config.from_file(str(s.zenoh_config)).get_json("mode")))
            except (zenoh.ZError, ValueError):
                return "from " + str(s.zenoh_config)
        return "router"

    def stop(self) -> None:
        """Drain the worker, undeclare, close the store and the session. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        handing: list[str] = []
        if self._pool_token is not None and len(self._pool or ()) > 1 and self._worker is not None:
            # a clean stop hands over: say which devices' states are coming, leave the pool and
            # keep answering while the others learn of it, so that no batch falls between; the
            # states are written once the worker has stopped, and their new owners go on from
            # them, holding the devices' batches meanwhile (``_take_held``)
            handing = [name for name, dev in list(self.devices.items()) if dev.streamed]
            try:
                self.store.mark_handovers(self.settings.instance, handing)
            except sqlite3.Error as err:
                log.warning("handing over: the store could not be written (%s); the devices start afresh on the others", err)
                handing = []
            try:
                self._pool_token.undeclare()
                self._decl.remove(self._pool_token)
            except zenoh.ZError as err:
                log.warning("leaving the pool: %s", err)
            time.sleep(_HANDOVER_S)
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._worker is not None:
            # the batch in hand finishes, with its publisher still declared; queued batches are
            # not processed after stop (pending commands are). The worker is gone before the
            # raw subscriber is undeclared: zenoh refuses (RuntimeError "Already mutably
            # borrowed") an undeclare and a try_recv at the same time, in either thread
            self._worker.join(timeout=_STOP_QUIET_S)
            if self._worker.is_alive():  # a long batch in hand: on a first run, the kernels compiling
                why = "" if _KERNELS_READY.is_set() else " (the numerical kernels are compiling, the first run on this machine: numba cannot be interrupted)"
                log.info("stopping: waiting up to %.0f s for the batch in hand%s", _STOP_WORKER_S, why)
                self._worker.join(timeout=_STOP_WORKER_S - _STOP_QUIET_S)
                if self._worker.is_alive():
                    log.warning("stopping without the worker: its batch did not finish within %.0f s", _STOP_WORKER_S)
        if self._waiting_queries:  # state queries waiting for a device in transit: answered as it is
            self._answer_waiting_queries(float("inf"))
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except zenoh.ZError:  # already gone with a closed session
                pass
        self._decl.clear()
        abandoned = self._queued()
        self._batches.clear()
        self._newcomers.clear()
        self._waiting.clear()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        if abandoned:
            log.info("stopping: %d queued batches not processed", abandoned)
        if handing:
            self._save_handovers({name: self.devices.get(name) for name in handing})
        try:
            self._save_biases(wait=True)
        except Exception:
            log.exception("saving the gyro biases at stop failed")
        self.store.close()
        if self._own_session and self._session is not None:
            self._session.close()
        log.info(
            "imu-aligner stopped: devices=%d batches_in=%d rejected=%d dropped=%d", len(self.devices), self.counters["batches_in"], self.counters["batches_rejected"], self.counters["batches_dropped"]
        )

    def wait(self) -> None:
        """Block until ``stop`` is requested from another thread or a signal.

        In short waits: Python runs a signal handler in the main thread only, when it next runs
        Python code, and the kernel may deliver SIGTERM to any of zenoh's threads; an untimed
        wait would then never wake (seen once here: an aligner that ignored SIGTERM)."""
        while not self._stop_requested.wait(_SIGNAL_POLL_S):
            pass

    def request_stop(self) -> None:
        """Ask ``wait`` to return (safe from a signal handler: it takes no lock, ``StopFlag``); the
        worker goes on until ``stop``."""
        self._stop_requested.set()

    # ----- zenoh callbacks: enqueue only ---------------------------------------------
    def _read_channels(self) -> None:
        """One pass of the worker's reading: the raw channel, then the DeviceInfo one (so every
        DeviceInfo sent before a batch read is read too), into the queues."""
        fresh = self._pull_raw()
        self._queue_pass(fresh, self._pull_info())

    def _pull_raw(self) -> list[tuple[str, Any]]:
        """What the raw channel holds, this instance's devices only: queued by ``_queue`` after
        ``_pull_info``."""
        sub, sharded, mine = self._raw_sub, self._sharded, self._mine
        fresh: list[tuple[str, Any]] = []
        for sample in _drained(sub, self._channel_batches):
            key = str(sample.key_expr)
            if sharded:
                ours = mine.get(key)
                if ours is None:
                    ours = self._owns_key(key)
                if not ours:
                    continue  # another instance's device
            fresh.append((key, sample))
        return fresh

    def _queue(self, items: list[tuple[str, Any]]) -> None:
        """Into the worker's queues: raw samples, or ``_Info``; a device's into the newcomers'
        until it has a route (its first batch handled). Overload: when a queue is full the oldest
        item goes, whole (a calm device's spared while a flooder pays: ``FairQueue``), but a new
        device's first item when the newcomers' is full of one item a device (a client inventing
        names) goes itself; counted here, reported by the worker once a second per device (never
        one message per drop: that would feed the overload)."""
        queue, newcomers, routes, dropped_by = self._batches, self._newcomers, self._routes, self._dropped
        drops = info_drops = 0
        full = newcomers.cap
        for key, item in items:
            # a device's items are in one of the two queues at a time, so they run in order
            if newcomers.queued(key):
                target = newcomers
            elif key in routes or queue.queued(key):
                target = queue
            elif len(newcomers) >= full and not newcomers.crowded_by_one():
                # a device with nothing queued, while the newcomers fill their queue one item a
                # device: its item goes now, not the oldest (the same count of drops, at a tenth
                # of the cost: a client inventing a name per batch sends 160,000 a second); but
                # while one device holds more than its share (a flood under one name from its
                # first batch on, whose lane there never empties, or whose batches are all
                # refused), that device pays
                if type(item) is _Info:
                    info_drops += 1
                    self._newcomer_dropped(item.key)
                else:
                    drops += 1
                    self._newcomer_dropped(key)
                continue
            else:
                target = newcomers
            dropped = target.push(key, item)
            if dropped is not None:
                lost = target.last_dropped
                if type(lost) is _Info:
                    info_drops += 1
                    dropped = lost.key
                else:
                    drops += 1
                if target is newcomers:
                    self._newcomer_dropped(dropped)
                else:
                    dropped_by[dropped] = dropped_by.get(dropped, 0) + 1
        if drops:
            self.counters["batches_dropped"] += drops
        if info_drops:
            self.counters["infos_dropped"] += info_drops
        queued = self._queued()
        if queued > self._backlog_peak:
            self._backlog_peak = queued

    def _queued(self) -> int:
        """Items (batches and DeviceInfos) waiting in the worker's two queues."""
        return len(self._batches) + len(self._newcomers)

    def _newcomer_dropped(self, key: str) -> None:
        """One item of a device not streaming yet dropped: counted for its ``overloaded`` report,
        which goes to a few such devices a second in all (a client inventing a name per batch
        would otherwise be answered once per name, a put to a new key each: that would feed the
        overload)."""
        dropped_by = self._dropped
        if key in dropped_by:
            dropped_by[key] += 1
        elif self._newcomers_dropped < _NEWCOMER_DIAG_PER_S:
            self._newcomers_dropped += 1
            dropped_by[key] = 1

    def _queue_pass(self, fresh: list[tuple[str, Any]], infos: list[tuple[str, _Info]]) -> None:
        """One pass's batches (read first) and DeviceInfos (read right after) into the queue,
        each device's in the order they came.

        The two channels are read one after the other. Every DeviceInfo sent before a batch
        read is read too (the DeviceInfo channel is read after the raw one, up to its capacity,
        ``_pull_info``), but a batch sent before a DeviceInfo read may have come while the
        DeviceInfo channel was read, and be read only in the next pass. So a DeviceInfo waits
        here for one pass, and so do its device's batches stamped after it; then they go into
        the queue with the next pass's batches, in the order of their zenoh timestamps (a
        router stamps every sample it receives: the aligner in its default router mode, or the
        router it connects to). Without timestamps (peer mode) a DeviceInfo goes at once, ahead
        of the batches read in its pass: no batch sent after it misses it, and the batches sent
        within the few ms before it may take it too."""
        waiting, self._waiting = self._waiting, []
        if not waiting and not infos:
            self._queue(fresh)
            return
        unstamped = [(key, info) for key, info in infos if info.stamp is None]
        if unstamped:
            self._queue(unstamped)
        first: dict[str, Any] = {}  # raw key → the stamp of its earliest DeviceInfo of this pass
        for key, info in infos:
            if info.stamp is not None and (key not in first or info.stamp < first[key]):
                first[key] = info.stamp
        ready: list[tuple[str, Any]] = []
        for key, item in waiting + fresh:
            stamp = _stamp(item)
            later = first.get(key)
            if later is not None and (stamp is None or not stamp < later):
                self._waiting.append((key, item))
            else:
                ready.append((key, item))
        self._waiting.extend((key, info) for key, info in infos if info.stamp is not None)
        if waiting:  # the last pass's DeviceInfos and batches among this pass's batches
            ready.sort(key=lambda ki: _stamp_order(ki[1]))
        self._queue(ready)

    def _pull_info(self) -> list[tuple[str, _Info]]:
        """The DeviceInfo samples that came, as ``_Info`` items, which ``_queue_pass``
        puts in their devices' lanes of the queue among the batches in the order they came: a
        DeviceInfo applies to every batch sent after it and to none sent before it, whatever the
        backlog. Before, a DeviceInfo applied at once, also to the queued batches sent before it.

        At most the channel's capacity per pass: that empties what the channel held when the raw
        one was pulled (a FIFO), and a device that floods DeviceInfo cannot keep the worker here
        (while the channel is full, zenoh pushes back on the links it comes by). Of one device's
        DeviceInfos in a pass, its last ``_INFO_KEPT`` are taken in order and the older ones
        dropped: counted in ``infos_dropped`` and reported to the device as ``overloaded``, once
        a second (``_report_dropped``). Before, each became a command run before any batch, and
        a device putting DeviceInfo in a loop (560,000/s on loopback) stopped every device's
        batches and grew the aligner from 190 to 721-812 MB in 5 s (``benchmarks/floods.py``)."""
        sub = self._info_sub
        pulled: dict[str, collections.deque[Any]] = {}
        drops = 0
        newcomers, queue, routes = self._newcomers, self._batches, self._routes
        # a device with nothing queued loses its DeviceInfo now, before any work on it (a client
        # putting one under a new name each), when the newcomers' queue is full (as its batch
        # would: ``_queue``) or when the aligner holds its most devices (``_room_for``)
        crowded = self._pool is None and len(newcomers) >= newcomers.cap
        capped = self._pool is None and len(self.devices) >= self.settings.max_devices
        for sample in _drained(sub, _INFO_CHANNEL):
            key = str(sample.key_expr)
            kept = pulled.get(key)
            if kept is None:
                if crowded or capped:
                    raw = key[: -len("info")] + "raw"
                    if raw not in routes and not newcomers.queued(raw) and not queue.queued(raw):
                        if crowded:
                            drops += 1
                            self._newcomer_dropped(key)
                            continue
                        name = self._device_of(key)
                        if not self._room_for(name):
                            drops += 1
                            self._refuse(name, "DeviceInfo", None)
                            continue
                kept = pulled[key] = collections.deque(maxlen=_INFO_KEPT)
            elif len(kept) == _INFO_KEPT:
                drops += 1
                self._dropped[key] = self._dropped.get(key, 0) + 1
            kept.append(sample)
        if drops:
            self.counters["infos_dropped"] += drops
        items: list[tuple[str, _Info]] = []
        for key, kept in pulled.items():
            for sample in kept:
                item = self._take_info(key, sample.payload.to_bytes(), sample.timestamp)
                if item is not None:
                    items.append((key[: -len("info")] + "raw", item))
        return items

    def _take_info(self, key: str, payload: bytes, stamp: Any) -> _Info | None:
        """One DeviceInfo: to be applied in its device's lane (``_apply_info``), which decodes
        it when its turn comes (one client putting a DeviceInfo under a new name each kept the
        worker decoding 4,096 a pass, ≈60 ms, before the queues' fair share could drop them:
        ``benchmarks/floods.py`` ``new-info-names``), or a ``bad_request`` for its name on its
        diagnostics now. A pool member decodes it now and keeps every device's last one, its own
        or not (the owner may change: ``_take_over``)."""
        name = self._device_of(key)
        owned = self._owns(name)
        if not owned and self._pool is None:
            return None  # another shard's device (an invalid name too: one instance reports it)
        try:
            if not valid_device(name):
                raise ProtocolError("bad_request", f"device name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
            if self._pool is None:
                return _Info(key, name, payload, stamp)
            info = decode(DeviceInfo, payload)
        except ProtocolError as err:
            if owned:
                self._diagnose(name, err)
            return None
        if len(self._infos_seen) >= 100_000 and name not in self._infos_seen:
            self._infos_seen.clear()
        self._infos_seen[name] = info
        return _Info(key, name, info, stamp) if owned else None

    def _apply_info(self, item: _Info) -> None:
        """A DeviceInfo at its place in its device's lane. A pool member's device that is not
        here yet takes it from ``_infos_seen`` when it comes (``_take_over``); one held for its
        handover state, after the state (in its held batches' order)."""
        name = item.name
        if self._pool is not None and name not in self.devices:
            held = self._held.get(name)
            if held is not None:
                held.batches.append((item.key, item))
            return
        if not self._room_for(name):
            self.counters["infos_dropped"] += 1
            self._refuse(name, "DeviceInfo", None)
            return
        try:
            info = item.info if isinstance(item.info, DeviceInfo) else decode(DeviceInfo, item.info)
            self._device(name).apply_info(info)
        except ProtocolError as err:  # not a DeviceInfo, or an estimator this aligner does not offer
            self._diagnose(name, err)

    def _owns(self, name: str) -> bool:
        """Whether this instance serves the device (always, unsharded)."""
        pool = self._pool  # read once: the worker replaces it whole
        if pool is not None:
            return len(pool) == 1 or pool_owner(name, pool) == self.settings.instance
        return self._shards == 1 or shard_of(name, self._shards) == self._shard

    def _owns_key(self, key: str) -> bool:
        """``_owns`` for a raw key, judged once per key (until the pool changes)."""
        ours = self._mine.get(key)
        if ours is None:
            ours = self._owns(self._device_of(key))
            if len(self._mine) >= 100_000:
                self._mine.clear()  # keys of long-gone devices; judged again when they come back
            self._mine[key] = ours
        return ours

    def _device_of(self, key: str) -> str:
        parts = key.split("/")
        prefix_len = len(self.settings.imu_prefix.split("/"))
        return "/".join(parts[prefix_len:-1])

    def _matching(self, query_key: zenoh.KeyExpr, suffix: str, names: list[str]) -> list[str]:
        p = self.settings.imu_prefix
        return [n for n in names if query_key.intersects(zenoh.KeyExpr(f"{p}/{n}/{suffix}"))]

    def _others(self, key: str) -> bool:
        """A query on one device's key that another shard's instance answers: this one stays
        silent (a reply from each would give the querier two answers, one of them wrong)."""
        return self._sharded and self._is_literal(key) and not self._owns(self._device_of(key))

    @staticmethod
    def _is_literal(key: str) -> bool:
        return "*" not in key and "$" not in key

    def _reply_err(self, query: zenoh.Query, err: ProtocolError) -> None:
        query.reply_err(encode(err.to_wire()), encoding=_ENC)

    def _on_state_query(self, query: zenoh.Query) -> None:
        # answered by the worker, which owns the devices: the state is the one after the last
        # batch handled, never half of one, and no batch pays for a snapshot
        self._enqueue_query("state", query, query)

    def _enqueue_query(self, kind: str, query: zenoh.Query, arg: Any) -> None:
        """A query for the worker (a state query, a calibration command), unless
        ``_QUERIES_WAITING`` wait already: then ``overloaded`` at once, from zenoh's thread
        (one client asking in a loop would otherwise grow the queue without bound)."""
        with self._cv:
            room = self._queries_waiting < _QUERIES_WAITING
            if room:
                self._queries_waiting += 1
                self._commands.append((kind, arg))
                self._cv.notify()
        if not room:
            try:
                self._reply_err(query, ProtocolError("overloaded", f"{_QUERIES_WAITING} queries are waiting for this aligner already; ask again later"))
            finally:
                query.drop()

    def _answer_state(self, query: zenoh.Query, may_wait: bool = True) -> bool:
        """Reply to a state query; False when it waits instead (``_wait_for_device``)."""
        key = str(query.key_expr)
        if self._others(key):
            return True
        reported = set(self._reported_names())
        literal, device = self._is_literal(key), self._device_of(key)
        if may_wait and literal and device not in reported:
            until = self._device_expected_until(device)
            if until is None and self._raw_sub is not None and not self._stop.is_set():
                # a batch put before this query on the same link is in the raw channel already,
                # but may have come after this pass read it: read it now (a device's first
                # batch and the state query right behind it were answered unknown_device)
                self._read_channels()
                until = self._device_expected_until(device)
            if until is not None:
                self._waiting_queries.append((until, device, query))
                return False
        names = self._matching(query.key_expr, "state", sorted(reported | set(self._snap_calib)))
        if literal and not names:
            self._reply_err(query, ProtocolError("unknown_device", f"no device {device!r} has streamed to this aligner", device=device))
            return True
        for name in names:
            # a device known from the store only has not streamed: a fresh device's state, with its calibration
            state = self.devices[name].state() if name in reported else Device(name, self.defaults).state(holds_calibration="model" in self._snap_calib[name])
            query.reply(f"{self.settings.imu_prefix}/{name}/state", encode(state), encoding=_ENC)
        return True

    def _device_expected_until(self, name: str) -> float | None:
        """Until when the aligner expects a device it serves but does not know yet: one whose
        first batches wait in the queue (``_QUEUED_WAIT_S``: before, a state query sent right
        after a device's first batch was answered ``unknown_device`` while the batch waited
        behind others, or for the kernels of a starting aligner); or, in a pool, one held for
        its handover state, or any in the first ``_HANDOVER_WAIT_S`` after the pool changed (its
        previous owner is handing it over, or its next batch is on the way). None: not expected."""
        now = time.monotonic()
        key = f"{self.settings.imu_prefix}/{name}/raw"
        if self._batches.queued(key) or self._newcomers.queued(key):
            return now + _QUEUED_WAIT_S
        if self._pool is None:
            return None
        held = self._held.get(name)
        if held is not None:
            return max(held.until, now + _HELD_POLL_S)
        settle = max(self._pool_settled_at, self._join_hold_until)
        return settle if now < settle else None

    def _answer_waiting_queries(self, now: float) -> None:
        """The state queries that wait for a device whose batches are queued or in transit:
        answered once it is here (a moved one's state goes on from the handed-over one) or its
        wait is over. Before, a member answered
        them at once during a rolling restart: ``unknown_device`` for a streaming device, or a
        fresh ``initializing`` state for one with a stored calibration, beside the other
        member's ``aligned``."""
        still = []
        for until, name, query in self._waiting_queries:
            dev = self.devices.get(name)
            if now < until and not (dev is not None and (dev.batches or dev.rejected)):
                still.append((until, name, query))
                continue
            try:
                self._answer_state(query, may_wait=False)
            except Exception:
                log.exception("internal error while answering a state query")
            finally:
                query.drop()
        self._waiting_queries = still

    def _on_calib_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if self._others(key):
            return
        payload = query.payload
        if payload is not None and len(payload.to_bytes()) > 0:
            if not self._is_literal(key):
                self._reply_err(query, ProtocolError("bad_request", "calibration commands address one device; the key must not contain wildcards"))
                return
            self._enqueue_query("calib", query, (key, query, payload.to_bytes()))
            return
        # read by the worker too: from zenoh's threads, a client reading imu/*/calibration in a
        # loop took the GIL from the worker (300 devices streaming: p99 649 ms, ``benchmarks/floods.py``)
        self._enqueue_query("calib-read", query, query)

    def _answer_calibration(self, query: zenoh.Query) -> None:
        """Reply to a calibration query without a payload: the records, from the worker's
        snapshots (``_snap_calib``)."""
        key = str(query.key_expr)
        snaps = dict(self._snap_calib)
        names = self._matching(query.key_expr, "calibration", sorted(set(snaps) | set(self._reported_names())))
        if self._is_literal(key):
            device = self._device_of(key)
            if not valid_device(device):
                self._reply_err(query, ProtocolError("bad_request", f"device name {device!r} must match [A-Za-z0-9_.-]{{1,64}}"))
                return
            if device not in names:
                # (an auto pool member reads a device it owns but has not seen from the store)
                latest = self.store.latest(device) if self._pool is not None else None
                rec = calibration_record(device, *(latest or (None, 0)), None)
                query.reply(key, encode(rec), encoding=_ENC)
                return
        history = query.parameters.get("history") in ("true", "1", "")
        for name in names:
            rec = snaps.get(name) or calibration_record(name, None, 0, None)
            if history:
                # a short read under the store's lock; revisions are never rewritten
                rec = {**rec, "history": [calibration_record(name, stored, revision, None) for stored, revision in self.store.history(name)]}
            query.reply(f"{self.settings.imu_prefix}/{name}/calibration", encode(rec), encoding=_ENC)

    def _on_status_query(self, query: zenoh.Query) -> None:
        c = self.counters
        now = time.monotonic()
        window = list(self._rate_window)
        recent = [n for ts, n in window if now - ts <= 5.0]
        span = min(5.0, now - self.started_mono) or 1.0
        status: dict[str, Any] = {
            "v": 1,
            "instance": self.settings.instance,
            "version": __version__,
            "uptime_s": now - self.started_mono,
            "devices": len(self.devices),
            "samples_in": c["samples_in"],
            "batches_in": c["batches_in"],
            "batches_rejected": c["batches_rejected"],
            "batches_dropped": c["batches_dropped"],
            "infos_dropped": c["infos_dropped"],
            "devices_refused": c["devices_refused"],
            "samples_per_s": sum(recent) / span,
            "queue_batches": self._queued(),
        }
        pool = self._pool
        if pool is not None:
            status["shard"] = [pool.index(self.settings.instance), len(pool)]
            status["pool"] = list(pool)
            status["handovers"] = dict(self._handovers)
        elif self._shards > 1:
            status["shard"] = [self._shard, self._shards]
        params = query.parameters
        if params.get("devices") in ("true", "1", ""):
            # plain counters, read without the worker: each is whole, a batch may be between them
            status["per_device"] = {name: {"samples": d.samples, "batches": d.batches, "rejected": d.rejected, "gaps": d.gaps} for name, d in list(self.devices.items()) if d.batches or d.rejected}
        query.reply(self.key_status, encode(status), encoding=_ENC)

    # ----- worker --------------------------------------------------------------------
    def _run(self) -> None:
        idle_wait = _POLL_MIN_S
        # after a run of several batches (they come faster than one per poll) the poll stays short
        # for a while: the next ones are expected within milliseconds, and a 1-ms poll would add
        # up to 1 ms to them; a trickle of single batches lets it back off (idle CPU)
        busy_until = 0.0
        last_batch = 0.0  # when the last run of batches began
        while True:
            stopping = self._stop.is_set()
            if not stopping and self._raw_sub is not None:
                self._read_channels()
            now = time.monotonic()
            if self._dropped and now - self._dropped_reported >= 1.0:
                self._collect_dropped()
            if self._drop_reports:
                self._report_dropped()
            if now >= self._bias_due:
                self._bias_due = now + self.settings.gyro_bias_save_s
                self._save_biases(wait=False)
            if self.settings.forget_after_s > 0 and now >= self._forget_due:
                self._forget_due = now + self._forget_every
                self._forget_silent(now)
            if self._backlog_peak >= self._trim_after and not self._queued() and now - self._trimmed_at >= 1.0:
                self._backlog_peak, self._trimmed_at = 0, now
                _trim_heap()
            if self._held and now >= self._held_due:
                self._take_held()
            if self._waiting_queries:
                self._answer_waiting_queries(now)
            if self._calib_dirty and not self._queued():
                for name in list(self._calib_dirty):
                    self._refresh_calib(name)
            with self._cv:
                if not self._commands and (stopping or not (self._queued() or self._waiting)):
                    if stopping:
                        return
                    # nothing to do: poll the raw channel again soon (backing off to 1 ms);
                    # a command notifies at once
                    self._cv.wait(idle_wait)
                    after = time.monotonic()
                    ceiling = _POLL_BUSY_S if after < busy_until else _POLL_MAX_S if after - last_batch < _QUIET_AFTER_S else _POLL_QUIET_S
                    idle_wait = min(2.0 * idle_wait, ceiling)
                    continue
                idle_wait = _POLL_MIN_S
                command = None
                if not self._queued():
                    self._command_debt = 0.0
                if self._commands and (self._command_debt <= 0.0 or stopping):
                    command = self._commands.popleft()
                    if command[0] in ("state", "calib", "calib-read"):
                        self._queries_waiting -= 1
            if command is not None:
                started = time.perf_counter()
                try:
                    self._handle_command(*command)
                except Exception:  # the worker must survive anything; the failure is logged
                    log.exception("internal error while handling %s", command[0])
                if self._queued():  # the batches waiting get three times as long before the next command
                    self._command_debt += _BATCH_TIME_PER_COMMAND_TIME * (time.perf_counter() - started)
                continue
            if stopping:
                continue
            # a run of batches without the loop's checks; a command waiting ends the run, unless
            # commands have had their share of the worker (``_command_debt``)
            batches, newcomers, commands, stop = self._batches, self._newcomers, self._commands, self._stop
            pool_mode = self._pool is not None
            outgoing: list[tuple[Any, bytes]] = []
            last_batch = now
            if len(batches) + len(newcomers) >= 2:
                busy_until = now + _BUSY_FOR_S
            run_started = time.perf_counter()
            owed = self._command_debt > 0.0
            if not batches:
                self._newcomer_debt = 0.0  # nobody streaming waits: the newcomers may have it all
            streamed_s = 0.0  # the streaming devices' share of this run, while newcomers are owed
            newcomers_s = 0.0  # the newcomers' share of this run
            for _ in range(_RUN_BATCHES):
                if not (batches or newcomers) or (commands and not owed) or stop.is_set():
                    break
                # a newcomer goes when no streaming device's batch waits, or when the newcomers
                # have had no more than their share while they did (``_newcomer_debt``)
                newcomer = bool(newcomers) and (not batches or self._newcomer_debt <= 0.0)
                started = time.perf_counter() if newcomer or self._newcomer_debt > 0.0 else 0.0
                key, batch = newcomers.pop() if newcomer else batches.pop()
                if pool_mode and not self._owns_key(key):
                    continue  # queued before the pool changed: its new owner has it
                try:
                    if type(batch) is _Info:
                        self._apply_info(batch)
                    else:
                        self._handle_batch(key, batch.payload.to_bytes(), outgoing)
                except Exception:
                    log.exception("internal error while handling a batch")
                if started:
                    took = time.perf_counter() - started
                    if newcomer:
                        if batches:
                            self._newcomer_debt += _BATCH_TIME_PER_COMMAND_TIME * took
                        newcomers_s += took
                        if newcomers_s >= _NEWCOMERS_RUN_S:
                            break  # a look at the raw channel: a streaming device's batch may have come
                    else:
                        streamed_s += took
                if len(outgoing) >= _PUT_GROUP:
                    self._put_all(outgoing)
            self._put_all(outgoing)
            if streamed_s:
                self._newcomer_debt = max(0.0, self._newcomer_debt - streamed_s)
            if owed:
                self._command_debt = max(0.0, self._command_debt - (time.perf_counter() - run_started))

    @staticmethod
    def _put_all(outgoing: list[tuple[Any, bytes]]) -> None:
        """Publish the run's AttitudeBatches back to back: a ``put`` right after another costs
        a third of one after some work (zenoh's sender is still awake; measured here)."""
        for pub, wire in outgoing:
            try:
                pub.put(wire)
            except zenoh.ZError:  # undeclared by stop()
                log.warning("an AttitudeBatch could not be published: its publisher is gone")
        outgoing.clear()

    def _collect_dropped(self) -> None:
        """Once a second: the drops counted since, per device, join the reports to be sent."""
        for key, count in self._dropped.items():
            self._drop_reports[key] = self._drop_reports.get(key, 0) + count
        self._dropped = {}
        self._newcomers_dropped = 0
        self._dropped_reported = time.monotonic()

    def _report_dropped(self) -> None:
        """A few devices' drop diagnostics per pass of the loop: after an overload of a thousand
        devices, their thousand diagnostics sent at once would stall the batches that come next
        by tens of milliseconds (a backlog of its own). A report the device's diagnostics budget
        holds back is not lost: its count joins the next second's."""
        reports = self._drop_reports
        for _ in range(min(_DIAG_PER_PASS, len(reports))):
            key = next(iter(reports))
            count = reports.pop(key)
            if key.endswith("/info"):
                why = f"more than {_INFO_KEPT} came within one pass of the aligner (a few ms; the last {_INFO_KEPT} of a pass are applied), or its queue was full"
                err = ProtocolError("overloaded", f"{count} of this device's DeviceInfo messages were dropped: {why}", dropped=count)
            else:
                err = ProtocolError("overloaded", f"the aligner's queue was full; {count} of this device's oldest queued batches were dropped whole", dropped=count)
            if not self._diagnose(self._device_of(key), err):
                # its diagnostics budget went on other reports (a flood of invalid DeviceInfos
                # draws a bad_request each): the count waits for next second's report, whole
                self._dropped[key] = self._dropped.get(key, 0) + count

    def _refresh_calib(self, name: str) -> None:
        self._snap_calib[name] = self.devices[name].record()
        self._snap_calib_t[name] = time.monotonic()
        self._calib_dirty.discard(name)

    def _device(self, name: str, log_new: bool = True) -> Device:
        dev = self.devices.get(name)
        if dev is None:
            dev = Device(name, self.defaults)
            self.devices[name] = dev
            remembered = self._stored_biases.pop(name, None)
            if remembered is not None:
                dev.set_remembered_bias(*remembered)
            dormant = self._dormant.pop(name, None)
            if dormant is not None:  # back after being forgotten: its settings and calibration
                stored, revision, info = dormant
                if info is not None:
                    dev.apply_info(info)
                dev.set_calibration(stored, revision)
            elif self._pool is not None:  # new to this member of a pool: what the store and the bus know
                self._take_over(name, dev)
            if log_new:
                self._device_log.info("%s device %s", "returning" if dormant is not None else "new", name)
        return dev

    def _take_over(self, name: str, dev: Device) -> None:
        """A pool member's first sight of a device (new, or another member's until the pool
        changed): its latest calibration and remembered bias from the (shared) store, its last
        DeviceInfo from the bus. A store that cannot be read costs the calibration, logged."""
        info = self._infos_seen.get(name)
        if info is not None:
            dev.apply_info(info)
        try:
            latest = self.store.latest(name)
            bias = self.store.bias(name)
        except sqlite3.Error as err:
            log.error("taking over %s: the store could not be read (%s); it starts without a calibration", name, err)
            return
        if latest is not None:
            dev.set_calibration(*latest)
            self._snap_calib[name] = dev.record()
        if bias is not None:
            dev.set_remembered_bias(bias[0], bias[1])

    def _drop_device(self, name: str) -> tuple[str, list[float], list[float]] | None:
        """Remove a device from memory with what the service holds for it (its publisher,
        route, counters, snapshot time); its gyro bias is kept for its return (``_stored_biases``)
        and returned as the store row it owes, if any."""
        dev = self.devices.pop(name)
        self._activity.pop(name, None)
        pub = self._publishers.pop(name, None)
        if pub is not None:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._routes.pop(f"{self.settings.imu_prefix}/{name}/raw", None)
        known = dev.remember_bias()
        if known is not None:
            self._stored_biases[name] = known
        row = self._bias_row(name, dev, known)
        self._snap_calib_t.pop(name, None)
        self._calib_dirty.discard(name)
        self._bias_saved_at.pop(name, None)
        self._diag_limit.tokens.pop(name, None)
        return row

    def _forget_silent(self, now: float, limit: float | None = None, names: list[str] | None = None) -> int:
        """Forget the devices that sent nothing for ``forget_after_s``: a service that runs for
        months while phones come and go would otherwise keep every phone it ever saw (its filter,
        its publisher and zenoh's state for its keys: ≈7 KB each once silent, ``benchmarks/forget_memory.py``). What the device's next batch
        needs is kept (its calibration and revision, its DeviceInfo: frame, noise hints and
        estimator) and its gyro bias is saved; its attitude, which any gap longer than
        ``max_gap_s`` restarts anyway, and its counters go. A device being calibrated stays.
        ``limit`` and ``names``: silent for this long, among these (``_room_for``); returns how
        many were forgotten."""
        if names is None:
            self._batches.discard_idle()  # the queues' lanes of devices with nothing queued
            self._newcomers.discard_idle()
            names = list(self.devices)
        if limit is None:
            limit = self.settings.forget_after_s
        forgotten, rows = [], []
        for name in names:
            dev = self.devices.get(name)
            if dev is None:
                continue
            count = dev.batches + dev.rejected
            seen = self._activity.get(name)
            if seen is None or seen[0] != count:
                self._activity[name] = (count, now)
                continue
            if now - seen[1] < limit or dev.collect is not None:
                continue
            row = self._drop_device(name)
            if row is not None:
                rows.append(row)
            if dev.calibration is not None or dev.revision > 0 or dev.info is not None:
                self._dormant[name] = (dev.calibration, dev.revision, dev.info)
            if dev.revision == 0:
                self._snap_calib.pop(name, None)  # a record with nothing in it: answered as for any unknown name
            forgotten.append(name)
        if rows:
            self._write_biases_off_worker(rows, wait=False)
        if forgotten and limit == self.settings.forget_after_s:
            log.info("forgot %d devices silent for %.0f s (kept: %d calibrations or DeviceInfos); %d devices remain", len(forgotten), limit, len(self._dormant), len(self.devices))
        return len(forgotten)

    def _room_for(self, name: str) -> bool:
        """Whether a device may be made for ``name``: one known, or fewer than ``max_devices``.
        At the cap, the devices silent for ``_CROWDED_FORGET_S`` are forgotten to make room: a
        look at the next ``_CROWDED_SLICE`` devices every ``_CROWDED_EVERY_S`` (all of them a
        second at the default cap; one pass over all at once held the worker for ≈40 ms). A
        client that invents a device name per batch made a device of each, 85,000 in 5 s and
        150 MB (``benchmarks/floods.py`` ``new-names``); now it fills the cap, and its names are
        forgotten as they fall silent."""
        devices, cap = self.devices, self.settings.max_devices
        if name in devices or len(devices) < cap:
            return True
        now = time.monotonic()
        if now >= self._crowded_due:
            self._crowded_due = now + _CROWDED_EVERY_S
            if not self._crowded_names:
                self._crowded_names = list(devices)
            names = self._crowded_names[-_CROWDED_SLICE:]
            del self._crowded_names[-_CROWDED_SLICE:]
            self._crowded_forgotten += self._forget_silent(now, _CROWDED_FORGET_S, names)
            if self._crowded_forgotten and now >= self._crowded_logged_at + 60.0:
                log.info("forgot %d devices silent for %.0f s to make room for new ones (max_devices %d)", self._crowded_forgotten, _CROWDED_FORGET_S, cap)
                self._crowded_forgotten, self._crowded_logged_at = 0, now
        return len(devices) < cap

    def _refuse(self, name: str, what: str, payload: bytes | None) -> None:
        """A new device's batch or DeviceInfo dropped at ``max_devices`` (``_room_for``):
        counted, logged once a minute, and told ``overloaded`` (a few a second, all such
        devices together)."""
        self.counters["devices_refused"] += 1
        now = time.monotonic()
        if now >= self._refusal_logged_at + 60.0:
            self._refusal_logged_at = now
            log.warning("refusing new devices (%s among them): this aligner holds %d devices, its most (max_devices); %d refused so far", name, len(self.devices), self.counters["devices_refused"])
        if valid_device(name) and self._newcomer_diag.allow(""):
            self._diagnose(name, self._full_error(f"the {what} was dropped: send it again later"), None if payload is None else _readable_seq(payload))

    def _full_error(self, then: str) -> ProtocolError:
        """The ``overloaded`` error for a new device at ``max_devices``, and what became of it."""
        return ProtocolError("overloaded", f"this aligner holds its most devices ({self.settings.max_devices}, max_devices), none silent for {_CROWDED_FORGET_S:.0f} s; {then}")

    def _diagnose(self, device: str | None, err: ProtocolError, seq: int | None = None) -> bool:
        """``err`` on the device's diagnostics key; False when its diagnostics budget
        (``diagnostics_per_s``) held it back."""
        if device is None or not valid_device(device):
            log.warning("rejected input on an invalid key: %s", err)
            return True
        if not self._diag_limit.allow(device):
            return False
        msg = err.to_wire()
        msg["device"] = device
        if seq is not None:
            msg["seq"] = seq
        dev = self.devices.get(device)
        if dev is not None:
            msg["rejected"] = dev.rejected
        self._session.put(f"{self.settings.imu_prefix}/{device}/diagnostics", encode(msg), encoding=_ENC)  # type: ignore[union-attr]
        return True

    def _handle_batch(self, key: str, payload: bytes, outgoing: list[tuple[Any, bytes]]) -> None:
        """One RawBatch: its AttitudeBatch goes into ``outgoing`` (published by the worker, in
        order), a rejection to the device's diagnostics."""
        route = self._routes.get(key)
        if route is not None:  # a device seen before, whose plain in-order batch takes the hot path
            known, pub = route
            done = known.wire_from_payload(payload, self._wire_buffer)
            if done is not None:
                self.counters["batches_in"] += 1
                self.counters["samples_in"] += done[1]
                self._count_rate(done[1])
                outgoing.append((self._publisher(key, route) if type(pub) is _Put else pub, done[0]))
                if known.notes:
                    self._tell(known)
                return
        # the full path: a new device, or a batch the hot path declined (it changed nothing)
        name = self._device_of(key)
        if self._pool is not None and name not in self.devices and self._hold(name, key, payload):
            return  # in transit from another member: ``_take_held`` runs it
        if not self._room_for(name):
            self.counters["batches_dropped"] += 1
            self._refuse(name, "batch", payload)
            return
        self.counters["batches_in"] += 1
        seq: int | None = None
        try:
            # the same kernels as the hot path; anything the hot path declines is decoded here
            # with msgpack and the model, which gives the same bytes or names the error
            if name not in self.devices and not valid_device(name):
                raise ProtocolError("bad_request", f"device name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
            arrays = decode_batch(payload)
            seq = arrays[0]
            dev = self._device(name)
            wire = dev.process_to_wire(*arrays)
            n = len(arrays[2])
        except ProtocolError as err:
            if seq is None:
                seq = _readable_seq(payload)
            self.counters["batches_rejected"] += 1
            if valid_device(name):
                self._device(name).reject()
            self._diagnose(name, err, seq)
            return
        self.counters["samples_in"] += n
        now = self._count_rate(n)
        route = self._routes.get(key)
        if route is None or route[0] is not dev:
            pub = self._publishers.get(name) or _Put(self._session, f"{self.settings.imu_prefix}/{name}/attitude")  # type: ignore[arg-type]
            route = self._routes[key] = (dev, pub)
        outgoing.append((self._publisher(key, route) if type(route[1]) is _Put else route[1], wire))
        if dev.notes:
            self._tell(dev)
        if dev.pending_auto is not None:
            cal, dev.pending_auto = dev.pending_auto, None
            self._store(dev, cal, "auto")
            log.info("device %s: automatic calibration stored as revision %d (residual %.2f µT, coverage %.2f)", name, dev.revision, cal.residual_uT, cal.coverage)
        if dev.collect is not None:
            # collecting progress needs a provisional fit of everything collected: refreshed at
            # most twice a second under load, and whenever the worker runs out of work
            self._calib_dirty.add(name)
            if now - self._snap_calib_t.get(name, 0.0) >= 0.5:
                self._refresh_calib(name)

    def _tell(self, dev: Device) -> None:
        """What a device's data says of its units, once (``Device.notes``), within the budget of
        lines about single devices."""
        for line in dev.notes:
            self._device_log.info("device %s: %s", dev.name, line)
        dev.notes.clear()

    def _publisher(self, key: str, route: tuple[Device, Any]) -> Any:
        """The publisher for a device's batch: ``_Put`` for its first one, declared at its
        second (``_Put``), which the route keeps from then on; declared at the first already when
        more of the device's batches are queued behind it (a fleet that starts at once: two
        calls that cost more the more publishers there are would double its start,
        ``benchmarks/load.py`` 1000 × 10: p99 30 → 358 ms)."""
        dev, put = route
        if dev.batches < _DECLARE_AT_BATCH and not (self._newcomers.queued(key) or self._batches.queued(key)):
            return put
        pub = self._session.declare_publisher(put.key, encoding=_ENC)  # type: ignore[union-attr]
        self._publishers[dev.name] = pub
        self._routes[key] = (dev, pub)
        return pub

    def _reported_names(self) -> list[str]:
        """Devices with a state to report: they streamed, or had a batch rejected. A list of
        the dict's items is taken in one step, so zenoh's threads may call this too."""
        return [name for name, d in list(self.devices.items()) if d.batches or d.rejected]

    def _count_rate(self, n: int) -> float:
        """Samples in per 0.1 s over the last 5 s (for ``samples_per_s``); returns the time."""
        now = time.monotonic()
        window = self._rate_window
        if window and now - window[-1][0] < 0.1:
            window[-1][1] += n
        else:
            window.append([now, n])
            while now - window[0][0] > 5.0:
                window.popleft()
        return now

    def _handle_command(self, kind: str, arg: Any) -> None:
        if kind == "pool":
            self._pool_changed(*arg)
        elif kind == "calib":
            key, query, payload = arg
            try:
                rec = self._calibration_command(self._device_of(key), payload)
                query.reply(key, encode(rec), encoding=_ENC)
            except ProtocolError as err:
                self._reply_err(query, err)
            except sqlite3.Error as err:  # locked by another process past busy_timeout, disk full, read-only
                log.error("calibration command on %s: the store could not be written: %s", key, err)
                self._reply_err(query, ProtocolError("store_error", f"the calibration store could not be written ({err}); nothing was changed"))
            finally:
                query.drop()
        elif kind == "calib-read":
            try:
                self._answer_calibration(arg)
            finally:
                arg.drop()
        elif kind == "state":
            answered = True
            try:
                answered = self._answer_state(arg)
            finally:
                if answered:
                    arg.drop()

    def _calibration_command(self, name: str, payload: bytes) -> dict[str, Any]:
        if not valid_device(name):
            raise ProtocolError("bad_request", f"device name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
        cmd = decode(CalibrationCommand, payload)
        if not self._room_for(name):
            self.counters["devices_refused"] += 1
            raise self._full_error("send the command later")
        dev = self._device(name, log_new=False)
        gates = self.defaults.gates
        if cmd.action == "start":
            dev.collect, dev.collect_n = [], 0
        elif cmd.action == "cancel":
            dev.collect, dev.collect_n = None, 0
        elif cmd.action == "finish":
            if dev.collect is None:
                raise ProtocolError("bad_request", 'finish without start: send {"action": "start"} and turn the device first', device=name)
            both = dev.collected_with_acc()
            cal = fit_and_gate(both[:, :3], gates, cmd.fit, acc_m_s2=both[:, 3:], location=dev.location())
            self._store(dev, cal, "command")
            dev.collect, dev.collect_n = None, 0
        elif cmd.action == "reset":
            self._store(dev, None, "reset")
        elif cmd.action == "set":
            # the model validator guarantees these fields for "set"
            cal = MagCalibration(model=str(cmd.model), hard_iron_uT=np.asarray(cmd.hard_iron_uT), soft_iron=np.asarray(cmd.soft_iron), field_uT=float(cmd.field_uT or 0.0))
            self._store(dev, cal, "set")
        elif cmd.action == "fit":
            new = new_mag_samples(np.asarray(cmd.mag), np.full(3, np.nan))  # "fit" always carries mag (validator); a held repeat is no new sample
            cal = fit_and_gate(new[np.isfinite(new[:, 0])], gates, cmd.fit, location=dev.location())
            if cmd.store:
                self._store(dev, cal, "fit")
            else:
                rec = calibration_record(name, StoredCalibration(cal, dev.revision, time.time(), "fit"), dev.revision, None)
                rec["stored"] = False
                return rec
        elif cmd.action == "rollback":
            old = self.store.revision(name, int(cmd.revision or 0))
            if old is None:
                raise ProtocolError("bad_request", f"device {name!r} has no stored calibration at revision {cmd.revision}", device=name, revision=cmd.revision)
            self._store(dev, old.calibration, "rollback")
        rec = dev.record()
        self._snap_calib[name] = rec
        return rec

    def _store(self, dev: Device, cal: MagCalibration | None, source: str) -> None:
        """Store and apply a calibration; what a calibration query answers follows it."""
        stored, revision = self.store.store(dev.name, cal, source)  # committed before the reply
        dev.set_calibration(stored, revision)
        self._refresh_calib(dev.name)
