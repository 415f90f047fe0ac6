"""MessagePack straight to arrays and back, compiled: the RawBatch and AttitudeBatch hot path.

``decode_raw`` reads a RawBatch payload (a MessagePack map) into float64 arrays without building
Python objects and checks it as ``batch_kernel.check_batch`` does. It accepts only the plain
form: the keys ``v``, ``seq``, ``t``, ``acc``, ``gyr``, optional ``mag`` and ``frame``, each once;
numbers as float64, float32 or integers; nil magnetometer rows. Anything else (another key, a
boolean, a wrong shape, trailing bytes, any error) returns ``FALLBACK``, and the caller decodes
the payload with ``msgpack`` and the ``RawBatch`` model, which either accepts it or names the
error. So the fast path never accepts what the model would reject, nor reports an error itself.

``encode_rows`` writes the float arrays of an AttitudeBatch (``t``, ``q``, ``rpy``, ``cov``,
``gyro_bias``, ``gyro_bias_sigma``) with their keys, byte for byte what ``msgpack.packb`` writes
for the same lists; of the rows ``published_rows`` keeps (all of them unless the service
decimates).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from numba import njit

from service.core.batch_kernel import ALIGN_NEXT_PUBLISH, ROW_COV, ROW_Q, ROW_RPY, SUM_BIAS_IN, SUM_BSIG_IN, THR_PUBLISH, batch_status, check_batch, finish_rows
from service.core.rotations import FRD_FROM_FRAME

OK, FALLBACK, RESTART, OUT_OF_ORDER = 0, 1, 2, 3  # RESTART, OUT_OF_ORDER: ``open_batch`` only
MAX_SAMPLES = 4096
FRAME_NAMES = ("FRD", "FLU", "RFU")  # frame codes 0, 1, 2; -1: none given
FRAME_CODES = {name: code for code, name in enumerate(FRAME_NAMES)}
FRD_FROM_CODE = np.stack([FRD_FROM_FRAME[name] for name in FRAME_NAMES])  # by frame code (constant)

# The AttitudeBatch's float arrays, in wire order: (key, source, first column, width), the
# source as ``encode_rows`` reads it: 0 ``t``, 1 the rows, 2 the batch summary
_ATT_ARRAYS = (("t", 0, 0, 1), ("q", 1, ROW_Q, 4), ("rpy", 1, ROW_RPY, 3), ("cov", 1, ROW_COV, 9), ("gyro_bias", 2, SUM_BIAS_IN, 3), ("gyro_bias_sigma", 2, SUM_BSIG_IN, 3))
_ATT_KEY_BYTES = [msgpack.packb(k) for k, *_ in _ATT_ARRAYS]
ATT_KEYS = np.frombuffer(b"".join(_ATT_KEY_BYTES), dtype=np.uint8).copy()
ATT_COLS = np.array([[source, col, width, sum(map(len, _ATT_KEY_BYTES[:i])), len(_ATT_KEY_BYTES[i])] for i, (_, source, col, width) in enumerate(_ATT_ARRAYS)], dtype=np.int64)

_K_V, _K_SEQ, _K_T, _K_ACC, _K_GYR, _K_MAG, _K_FRAME = range(7)


@njit(cache=True)
def _uint(buf: np.ndarray, pos: int, nbytes: int) -> int:
    """Big-endian unsigned integer of ``nbytes`` (the caller keeps it below 2⁶³)."""
    v = 0
    for i in range(nbytes):
        v = (v << 8) | int(buf[pos + i])
    return v


@njit(cache=True)
def _integer(buf: np.ndarray, pos: int) -> tuple[bool, int, int]:
    """A non-negative integer below 2⁶³ (any MessagePack int encoding)."""
    n = buf.shape[0]
    if pos >= n:
        return False, 0, pos
    b = int(buf[pos])
    if b <= 0x7F:
        return True, b, pos + 1
    if 0xCC <= b <= 0xCF or 0xD0 <= b <= 0xD3:
        size = 1 << ((b - 0xCC) if b <= 0xCF else (b - 0xD0))
        small_unsigned = b <= 0xCE  # uint8-32: any value; uint64 and the signed: top bit clear
        if pos + 1 + size <= n and (small_unsigned or int(buf[pos + 1]) < 0x80):
            return True, _uint(buf, pos + 1, size), pos + 1 + size
    return False, 0, pos


@njit(cache=True)
def _container(buf: np.ndarray, pos: int, fix_lo: int, fix_hi: int, b16: int) -> tuple[int, int]:
    """Length of an array (fix 0x90-0x9f, 0xdc, 0xdd) or map (0x80-0x8f, 0xde, 0xdf); -1: not one."""
    n = buf.shape[0]
    if pos >= n:
        return -1, pos
    b = int(buf[pos])
    if fix_lo <= b <= fix_hi:
        return b - fix_lo, pos + 1
    if b == b16 and pos + 3 <= n:
        return _uint(buf, pos + 1, 2), pos + 3
    if b == b16 + 1 and pos + 5 <= n:
        return _uint(buf, pos + 1, 4), pos + 5
    return -1, pos


@njit(cache=True)
def _string(buf: np.ndarray, pos: int) -> tuple[int, int, int]:
    """(start, length, next position) of a str; length -1: not a str."""
    n = buf.shape[0]
    if pos >= n:
        return 0, -1, pos
    b = int(buf[pos])
    if 0xA0 <= b <= 0xBF:
        ln, start = b - 0xA0, pos + 1
    elif b == 0xD9 and pos + 2 <= n:
        ln, start = int(buf[pos + 1]), pos + 2
    elif b == 0xDA and pos + 3 <= n:
        ln, start = _uint(buf, pos + 1, 2), pos + 3
    else:
        return 0, -1, pos
    if start + ln > n:
        return 0, -1, pos
    return start, ln, start + ln


@njit(cache=True)
def _is(buf: np.ndarray, start: int, ln: int, word: str) -> bool:
    if ln != len(word):
        return False
    for i in range(ln):
        if int(buf[start + i]) != ord(word[i]):
            return False
    return True


@njit(cache=True)
def _key(buf: np.ndarray, start: int, ln: int) -> int:
    if _is(buf, start, ln, "v"):
        return _K_V
    if _is(buf, start, ln, "seq"):
        return _K_SEQ
    if _is(buf, start, ln, "t"):
        return _K_T
    if _is(buf, start, ln, "acc"):
        return _K_ACC
    if _is(buf, start, ln, "gyr"):
        return _K_GYR
    if _is(buf, start, ln, "mag"):
        return _K_MAG
    if _is(buf, start, ln, "frame"):
        return _K_FRAME
    return -1


@njit(cache=True)
def _table(buf: np.ndarray, pos: int, out: np.ndarray, nested: bool, nil_ok: bool) -> int:
    """N numbers (``nested`` False: a flat array into ``out[:, 0]``) or N rows of ``out.shape[1]``
    numbers (nil rows, when allowed, become NaN rows) into ``out``; returns the next position,
    or -1 for anything but float64, float32 and integers up to 32 bits. One call per array:
    the number parse is inlined here (a call per number, passing arrays, would cost reference
    counting ten times the parse)."""
    w64 = np.empty(1, dtype=np.uint64)
    f64 = w64.view(np.float64)
    w32 = np.empty(1, dtype=np.uint32)
    f32 = w32.view(np.float32)
    n = buf.shape[0]
    width = out.shape[1] if nested else 1
    for k in range(out.shape[0]):
        if nested:
            if pos >= n:
                return -1
            h = int(buf[pos])
            if nil_ok and h == 0xC0:
                for i in range(width):
                    out[k, i] = math.nan
                pos += 1
                continue
            if h != 0x90 + width:
                return -1  # rows are short fixed arrays
            pos += 1
        for i in range(width):
            if pos >= n:
                return -1
            b = int(buf[pos])
            if b == 0xCB and pos + 9 <= n:
                u = np.uint64(0)
                for j in range(8):
                    u = (u << np.uint64(8)) | np.uint64(buf[pos + 1 + j])
                w64[0] = u
                x = f64[0]
                pos += 9
            elif b <= 0x7F:
                x = float(b)
                pos += 1
            elif b >= 0xE0:
                x = float(b - 256)
                pos += 1
            elif b == 0xCA and pos + 5 <= n:
                u32 = np.uint32(0)
                for j in range(4):
                    u32 = (u32 << np.uint32(8)) | np.uint32(buf[pos + 1 + j])
                w32[0] = u32
                x = float(f32[0])
                pos += 5
            else:
                size = 1 if (b == 0xCC or b == 0xD0) else 2 if (b == 0xCD or b == 0xD1) else 4 if (b == 0xCE or b == 0xD2) else 0
                if size == 0 or pos + 1 + size > n:
                    return -1  # uint64/int64, booleans and the rest: the slow path decides
                v = 0
                for j in range(size):
                    v = (v << 8) | int(buf[pos + 1 + j])
                if b >= 0xD0 and v >= 1 << (8 * size - 1):  # signed
                    v -= 1 << (8 * size)
                x = float(v)
                pos += 1 + size
            out[k, i] = x
    return pos


@njit(cache=True)
def decode_raw(buf: np.ndarray) -> tuple[int, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """RawBatch bytes → (code, seq, frame code, t, acc, gyr, mag, has mag); see the module doc."""
    t = np.empty(0)
    acc = np.empty((0, 3))
    gyr = np.empty((0, 3))
    mag = np.empty((0, 3))
    fail = (FALLBACK, 0, -1, t, acc, gyr, mag, False)
    entries, pos = _container(buf, 0, 0x80, 0x8F, 0xDE)
    if entries < 0:
        return fail
    seen = np.zeros(7, dtype=np.bool_)
    n = -1
    seq, frame, has_mag = 0, -1, False
    for _ in range(entries):
        start, ln, pos = _string(buf, pos)
        if ln < 0:
            return fail
        key = _key(buf, start, ln)
        if key < 0 or seen[key]:
            return fail  # unknown keys are the model's business (it ignores them), as are duplicates
        seen[key] = True
        if key == _K_V:
            ok, v, pos = _integer(buf, pos)
            if not ok or v != 1:
                return fail
        elif key == _K_SEQ:
            ok, seq, pos = _integer(buf, pos)
            if not ok:
                return fail
        elif key == _K_FRAME:
            if pos < buf.shape[0] and int(buf[pos]) == 0xC0:
                pos += 1
                continue
            start, ln, pos = _string(buf, pos)
            # literals, not FRAME_NAMES: a global tuple of str is unpickled at every call
            frame = 0 if _is(buf, start, ln, "FRD") else 1 if _is(buf, start, ln, "FLU") else 2 if _is(buf, start, ln, "RFU") else -1
            if frame < 0:
                return fail
        elif key == _K_MAG and pos < buf.shape[0] and int(buf[pos]) == 0xC0:
            pos += 1
        else:
            m, pos = _container(buf, pos, 0x90, 0x9F, 0xDC)
            if m < 1 or m > MAX_SAMPLES or (n >= 0 and m != n):
                return fail
            if n < 0:
                n = m
                t = np.empty(n)
                acc = np.empty((n, 3))
                gyr = np.empty((n, 3))
                mag = np.empty((n, 3))
            if key == _K_T:
                pos = _table(buf, pos, t.reshape((n, 1)), False, False)
            else:
                pos = _table(buf, pos, acc if key == _K_ACC else gyr if key == _K_GYR else mag, True, key == _K_MAG)
            if pos < 0:
                return fail
            if key == _K_MAG:
                has_mag = True
    if pos != buf.shape[0] or not (seen[_K_V] and seen[_K_SEQ] and seen[_K_T] and seen[_K_ACC] and seen[_K_GYR]):
        return fail
    # the model's value rules: finite numbers (a magnetometer row may be all NaN), times increasing
    if not check_batch(t, acc, gyr, mag if has_mag else acc):
        return fail
    return OK, seq, frame, t, acc, gyr, mag, has_mag


@njit(cache=True)
def _put_array_header(out: np.ndarray, pos: int, n: int) -> int:
    if n <= 15:
        out[pos] = 0x90 | n
        return pos + 1
    if n <= 0xFFFF:
        out[pos] = 0xDC
        out[pos + 1] = (n >> 8) & 0xFF
        out[pos + 2] = n & 0xFF
        return pos + 3
    out[pos] = 0xDD
    for i in range(4):
        out[pos + 1 + i] = (n >> (24 - 8 * i)) & 0xFF
    return pos + 5


@njit(cache=True)
def published_rows(t: np.ndarray, period: float, align: np.ndarray, keep: np.ndarray) -> int:
    """The rows an AttitudeBatch carries (protocol: "the service may be configured to decimate;
    then rows are a subset"), their indices into ``keep``; returns how many.

    ``period`` 0: every row. Otherwise a row is published once its time reaches the device's
    next due time (``align[ALIGN_NEXT_PUBLISH]``, carried from batch to batch), which then moves
    on by ``period`` (to the row's time + ``period`` after a gap), so a stream is published at
    1/``period`` rows per second whatever its batch size. A batch without a due row still
    carries its last row: one AttitudeBatch per RawBatch, never an empty one (so batches of
    one sample are never decimated). A hundredth of a sample period of timing jitter is
    tolerated."""
    n = t.shape[0]
    if period <= 0.0:
        for i in range(n):
            keep[i] = i
        return n
    m = 0
    due = align[ALIGN_NEXT_PUBLISH]
    slack = 0.01 * (t[n - 1] - t[0]) / (n - 1) if n > 1 else 0.0
    for i in range(n):
        if math.isnan(due) or t[i] + slack >= due:
            keep[m] = i
            m += 1
            due = due + period if not math.isnan(due) and t[i] - due < period else t[i] + period
    align[ALIGN_NEXT_PUBLISH] = due
    if m == 0:
        keep[0] = n - 1
        m = 1
    return m


@njit(cache=True)
def encode_rows(t: np.ndarray, rows: np.ndarray, summary: np.ndarray, cols: np.ndarray, keys: np.ndarray, keep: np.ndarray, m: int, out: np.ndarray) -> int:
    """Key/value pairs of an AttitudeBatch's float arrays into ``out``; returns the byte count.

    ``cols`` rows are (source, first column, width, key offset, key length in ``keys``, the
    keys' MessagePack bytes). Source 0 is ``t`` itself (float64[N]); source 1 the N × width
    array ``rows[:, col:col + width]`` as an array of arrays (width ≤ 15: fixarray); source 2
    the one array ``summary[col:col + width]``. Of ``t`` and the rows, the ``m`` rows whose
    indices are in ``keep``. Floats are float64, as ``msgpack.packb`` writes Python floats.
    Everything inline: no call per number."""
    w = np.empty(1)
    wu = w.view(np.uint64)
    pos = 0
    for c in range(cols.shape[0]):
        source, col, width, k0, kn = cols[c, 0], cols[c, 1], cols[c, 2], cols[c, 3], cols[c, 4]
        for i in range(kn):
            out[pos + i] = keys[k0 + i]
        pos += kn
        pos = _put_array_header(out, pos, width if source == 2 else m)
        for kk in range(1 if source == 2 else m):
            k = keep[kk]
            if source == 1:
                out[pos] = 0x90 | width
                pos += 1
            for i in range(1 if source == 0 else width):
                if source == 0:
                    w[0] = t[k]
                elif source == 1:
                    w[0] = rows[k, col + i]
                else:
                    w[0] = summary[col + i]
                u = wu[0]
                out[pos] = 0xCB
                for b in range(8):
                    out[pos + 1 + b] = np.uint8((u >> np.uint64(56 - 8 * b)) & np.uint64(0xFF))
                pos += 9
    return pos


@njit(cache=True)
def open_batch(buf: np.ndarray, has_last: bool, last_seq: int, last_t: float, frame: int, out: np.ndarray) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """The start of every ``run_wire``: ``decode_raw``, then the order against the device's last
    batch: ``RESTART`` (seq 0 after a stream) and ``OUT_OF_ORDER`` (a first time not after the
    last one) are left to the caller's full path, as are ``FALLBACK`` and a batch whose
    AttitudeBatch would not fit ``out``; nothing has changed then. Returns (code, seq, FRD from
    the batch's frame (else ``frame``, the device's), t, acc, gyr, mag, has_mag); without a
    magnetometer the ``mag`` rows are NaN (no sample)."""
    code, seq, fc, t, acc, gyr, mag, has_mag = decode_raw(buf)
    if code == OK and has_last:
        if seq == 0:
            code = RESTART
        elif not t[0] > last_t:
            code = OUT_OF_ORDER
    if code == OK and out.shape[0] < out_size(t.shape[0]):
        code = FALLBACK
    if code == OK and not has_mag:
        mag[:, :] = math.nan
    # a copy: a global array is read-only in numba, and a read-only frame would compile a
    # second run_device (and what it calls) beside the one the full path uses
    frame_m = FRD_FROM_CODE[fc if fc >= 0 else frame].copy()
    return code, seq, frame_m, t, acc, gyr, mag, has_mag


@njit(cache=True)
def close_batch(
    rows: np.ndarray, t: np.ndarray, thr: np.ndarray, use_yaw: bool, guard_on: bool, frame_m: np.ndarray, align: np.ndarray, summary: np.ndarray, last: np.ndarray, out: np.ndarray
) -> tuple[int, int]:
    """After the estimator: ``finish_rows`` (into the device's ``summary``), the last row into
    the device's ``last`` (what a state query reports), ``batch_status`` and the AttitudeBatch's
    float arrays into ``out`` (``encode_rows``; at least ``out_size(n)`` bytes); returns
    (status, byte count). Nothing is allocated or returned as an array: boxing an array for
    Python costs an unpickle per call."""
    finish_rows(rows, thr, use_yaw, guard_on, frame_m, summary)
    last[:] = rows[rows.shape[0] - 1]
    status = batch_status(rows, summary, t, align)
    keep = np.empty(t.shape[0], dtype=np.int64)
    m = published_rows(t, thr[THR_PUBLISH], align, keep)
    size = encode_rows(t, rows, summary, ATT_COLS, ATT_KEYS, keep, m, out)
    return status, size


@njit(cache=True)
def no_batch(code: int, seq: int) -> tuple[int, int, int, int, float, float, int]:
    """What a fused ``run_wire`` returns when ``open_batch`` did not give OK."""
    return code, seq, 0, 0, 0.0, 0.0, 0


@njit(cache=True)
def out_size(n: int) -> int:
    """Bytes an AttitudeBatch's float arrays of ``n`` rows can take (``encode_rows``)."""
    return n * 160 + 128
