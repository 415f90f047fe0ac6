"""Codec and models without a bus: golden bytes and the error code of every rejection."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.errors import ProtocolError
from schemas.messages import AttitudeBatch, CalibrationCommand, CalibrationRecord, DeviceInfo, DeviceState, ErrorMessage, RawBatch, ServiceStatus, fast_raw_arrays
from service.core.batch_kernel import check_batch
from service.core.device import decode_batch, raw_arrays
from service.core.wire_kernel import FALLBACK as WIRE_FALLBACK
from service.core.wire_kernel import OK as WIRE_OK
from service.core.wire_kernel import decode_raw

ROOT = Path(__file__).resolve().parents[1]

GOOD: dict[str, Any] = {
    "v": 1,
    "seq": 3,
    "t": [0.0, 0.01],
    "acc": [[0.0, 0.0, 9.81], [0.0, 0.1, 9.8]],
    "gyr": [[0.001, 0.0, 0.0], [0.0, 0.002, 0.0]],
    "mag": [None, [20.0, 5.0, -40.0]],
}


def test_golden_bytes_of_a_raw_batch() -> None:
    """The wire format is pinned: a RawBatch map encodes to exactly these bytes (float64, str keys)."""
    msg = {"v": 1, "seq": 0, "t": [0.5], "acc": [[0.0, 0.0, 9.81]], "gyr": [[0.0, 0.0, 0.0]], "mag": [None]}
    assert encode(msg).hex() == (
        "86a17601a373657100a17491cb3fe0000000000000a36163639193cb0000000000000000cb0000000000000000cb40239eb851eb851fa36779729193cb0000000000000000cb0000000000000000cb0000000000000000a36d616791c0"
    )


def test_golden_bytes_of_an_error_map() -> None:
    """Error replies and diagnostics: {"v": 1, "error", "message", ...context}."""
    err = ProtocolError("non_finite", "gyr[0, 2] is not finite", seq=7)
    assert encode(err.to_wire()) == bytes.fromhex("84a17601a56572726f72aa6e6f6e5f66696e697465a76d657373616765b76779725b302c20325d206973206e6f742066696e697465a373657107")


def test_valid_batch_decodes_with_nil_mag_rows() -> None:
    """Nil magnetometer rows become NaN rows; unknown keys are ignored (forward compatible)."""
    b = decode(RawBatch, msgpack.packb({**GOOD, "future_key": {"x": 1}}))
    assert b.t.shape == (2,) and b.acc.shape == (2, 3)
    assert b.mag is not None and np.isnan(b.mag[0]).all() and b.mag[1, 2] == -40.0


REJECTIONS: list[tuple[dict[str, Any], str, str]] = [
    ({"t": [0.0, 0.0]}, "non_monotonic_time", "t[1]"),
    ({"t": [0.02, 0.01]}, "non_monotonic_time", "not after"),
    ({"acc": [[0.0, 0.0], [0.0, 0.0]]}, "bad_shape", "expected shape (N, 3)"),
    ({"acc": [[0.0, 0.0, 9.8]]}, "bad_shape", "1 rows but t has 2"),
    ({"gyr": [[0.0, 0.0, float("nan")], [0.0, 0.0, 0.0]]}, "non_finite", "gyr[0, 2]"),
    ({"acc": [[0.0, 0.0, float("inf")], [0.0, 0.0, 9.8]]}, "non_finite", "acc[0, 2]"),
    ({"mag": [[1.0, 2.0], None]}, "bad_shape", "mag"),
    ({"seq": -1}, "bad_request", "seq"),
    ({"seq": "one"}, "bad_request", "seq"),
    ({"v": 2}, "bad_request", "v"),
    ({"frame": "XYZ"}, "bad_request", "frame"),
    ({"t": []}, "bad_shape", "at least one sample"),
    ({"t": [0.001 * i for i in range(4097)]}, "too_large", "at most 4096"),
    ({"acc": "lots"}, "bad_request", "expected an array"),
    # finite, but no sensor's (it would overflow the filters: 1e124 rad/s squared is infinite)
    ({"gyr": [[0.0, 0.0, 0.0], [-1.6e124, 0.0, 0.0]]}, "out_of_range", "gyr[1, 0] = -1.6e+124 rad/s"),
    ({"acc": [[0.0, 0.0, 9.8], [0.0, 100001.0, 9.8]]}, "out_of_range", "at most 100000 m/s²"),
    ({"mag": [None, [20.0, 5.0, 1e300]]}, "out_of_range", "mag[1, 2]"),
]


@pytest.mark.parametrize(("change", "code", "words"), REJECTIONS)
def test_every_rejection_maps_to_its_code_and_says_what_was_wrong(change: dict[str, Any], code: str, words: str) -> None:
    """Each malformed batch gets the protocol code and a message naming the field/index/shape."""
    with pytest.raises(ProtocolError) as err:
        decode(RawBatch, msgpack.packb({**GOOD, **change}))
    assert err.value.code == code
    assert words in err.value.message


@pytest.mark.parametrize(
    "change",
    [
        {},
        {"mag": None},
        {"mag": [[float("nan")] * 3, [20.0, 5.0, -40.0]]},
        {"frame": "FLU", "future_key": 1},
        {"t": [0, 1]},
        {"acc": [[0.0], [0.0]]},
        {"acc": [[0.0, 0.0, 9.8, 1.0], [0.0, 0.0, 9.8, 1.0]]},
        {"mag": [[1.0, float("nan"), 2.0], None]},
        {"mag": [None]},
        {"t": [0.0, "x"]},
        {"t": 0.5},
        {"v": True},
        {"seq": True},
        {"seq": 2**40},
        {"gyr": [[0.0, 0.0, 0.0], None]},
        {"gyr": [[1e4, -1e4, 0.0], [0.0, 0.0, 0.0]], "acc": [[1e5, 0.0, -1e5], [0.0, 0.0, 9.8]], "mag": [None, [1e5, -1e5, 0.0]]},  # the limits themselves
        *[change for change, _, _ in REJECTIONS],
    ],
)
def test_fast_path_agrees_with_the_model(change: dict[str, Any]) -> None:
    """The service's fast path (``raw_arrays``) accepts exactly what ``RawBatch`` accepts, with
    the same arrays, and rejects with the model's code and message; well-formed batches do take
    the fast path."""
    payload = msgpack.packb({**GOOD, **change})
    obj = msgpack.unpackb(payload)
    try:
        model = decode(RawBatch, payload)
    except ProtocolError as err:
        for fast_path in (lambda: raw_arrays(obj), lambda: decode_batch(payload)):
            with pytest.raises(ProtocolError) as fast_err:
                fast_path()
            assert (fast_err.value.code, fast_err.value.message) == (err.code, err.message)
        assert decode_raw(np.frombuffer(payload, dtype=np.uint8))[0] == WIRE_FALLBACK
        return
    for seq, frame, t, acc, gyr, mag in (raw_arrays(obj), decode_batch(payload)):
        assert (seq, frame) == (model.seq, model.frame)
        for a, b in ((t, model.t), (acc, model.acc), (gyr, model.gyr)):
            assert a.shape == b.shape and np.array_equal(a, b)
        assert (mag is None) == (model.mag is None)
        if mag is not None and model.mag is not None:
            assert np.array_equal(mag, model.mag, equal_nan=True)
    fast = fast_raw_arrays(obj)
    assert fast is not None and check_batch(fast[2], fast[3], fast[4], fast[5] if fast[5] is not None else fast[3])
    if "future_key" not in change:  # unknown keys are left to the model
        assert decode_raw(np.frombuffer(payload, dtype=np.uint8))[0] == WIRE_OK


@pytest.mark.parametrize(
    "payload",
    [
        # float32 numbers, integers of every width, a 16-bit array header, keys in another order
        msgpack.packb({"seq": 200, "gyr": [[0, 0, 0]], "v": 1, "t": [1], "acc": [[0, 0, 9]]}),
        msgpack.packb({"seq": 70000, "gyr": [[0, -1, 200]] * 20, "v": 1, "t": [float(i) for i in range(20)], "acc": [[-40000, 40000, 9]] * 20, "frame": "RFU"}),
        msgpack.packb({"v": 1, "seq": 5, "t": [0.5, 1], "acc": [[0.0, 0.0, 9.8]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2, "mag": None}, use_single_float=True),
        msgpack.packb({"v": 1, "seq": 5, "t": [0.25], "acc": [[0.1, 0.0, 9.8]], "gyr": [[0.0, 0.0, 0.0]], "mag": [[float("nan")] * 3], "frame": None}, use_single_float=True),
    ],
)
def test_compiled_decoder_reads_every_plain_encoding(payload: bytes) -> None:
    """The compiled decoder takes float32, every integer width and any key order, with the
    model's values."""
    assert decode_raw(np.frombuffer(payload, dtype=np.uint8))[0] == WIRE_OK
    model = decode(RawBatch, payload)
    seq, frame, t, acc, gyr, mag = decode_batch(payload)
    assert (seq, frame) == (model.seq, model.frame)
    assert np.array_equal(t, model.t) and np.array_equal(acc, model.acc) and np.array_equal(gyr, model.gyr)
    assert (mag is None) == (model.mag is None)
    if mag is not None and model.mag is not None:
        assert np.array_equal(mag, model.mag, equal_nan=True)


@pytest.mark.parametrize("filter_name", ["paper", "mekf"])
def test_compiled_attitude_bytes_equal_msgpack(filter_name: str) -> None:
    """The service's AttitudeBatch bytes (compiled float arrays) equal msgpack's encoding of the
    same message, batch after batch."""
    from clients.publish import raw_batches, simulated_phone
    from clients.simulation import simulate
    from service.core.device import Device, DeviceDefaults

    rec = simulate(simulated_phone(1, 100.0), 6.0, "wave", seed=2)
    a, b = Device("dev-1", DeviceDefaults(filter=filter_name)), Device("dev-1", DeviceDefaults(filter=filter_name))
    for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 17):
        arrays = decode_batch(encode(msg))
        assert encode(a.process_arrays(*arrays)) == b.process_to_wire(*arrays)


@pytest.mark.parametrize("filter_name", ["paper", "mekf"])
def test_hot_path_equals_the_full_path(filter_name: str) -> None:
    """``Device.wire_from_payload`` (one compiled call) gives the full path's bytes and state
    for plain batches in every shape the wire allows (frames given or not, nil magnetometer
    rows, batches without a magnetometer, a gap in ``seq``, a stored calibration), and declines,
    changing nothing, what the full path must handle: a restart, out-of-order times, another
    encoding, a calibration being collected."""
    from clients.publish import raw_batches, simulated_phone
    from clients.simulation import simulate
    from service.core.calibration import MagCalibration
    from service.core.device import Device, DeviceDefaults, StoredCalibration

    rec = simulate(simulated_phone(1, 100.0), 8.0, "wave", seed=5)
    hot, full = Device("dev-1", DeviceDefaults(filter=filter_name)), Device("dev-1", DeviceDefaults(filter=filter_name))
    cal = StoredCalibration(MagCalibration(model="hard_iron", hard_iron_uT=np.array([3.0, -2.0, 1.0]), soft_iron=np.eye(3), field_uT=48.0), 1, 0.0, "set")
    msgs = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 13))
    taken = 0
    for i, msg in enumerate(msgs):
        if i == 10:
            for dev in (hot, full):
                dev.set_calibration(cal, 1)
        msg = dict(msg)
        if i % 3 == 1:
            msg["mag"] = None  # no magnetometer in this batch
        if i % 4 == 2:
            msg.pop("frame", None)  # the device's frame
        if i == 20:
            msg["seq"] = msg["seq"] + 5  # a gap
        if i > 20:
            msg["seq"] = msg["seq"] + 5
        payload = encode(msg)
        done = hot.wire_from_payload(payload)
        assert done is not None, f"batch {i}"
        taken += 1
        wire = full.process_to_wire(*decode_batch(payload))
        assert done == (wire, len(msg["t"]))
        assert hot.state() == full.state()
    assert taken == len(msgs) and hot.gaps == 5
    before = encode(hot.state())
    last = msgs[-1]
    declined = [
        {**last, "seq": 0, "t": [x + 100.0 for x in last["t"]]},  # a restart
        {**last, "seq": last["seq"] + 6},  # times not after the last batch
        {**last, "seq": last["seq"] + 6, "t": [x + 100.0 for x in last["t"]], "extra": 1},  # not the plain form
    ]
    for msg in declined:
        assert hot.wire_from_payload(encode(msg)) is None
        assert encode(hot.state()) == before
    hot.collect = []
    assert hot.wire_from_payload(encode({**last, "seq": last["seq"] + 6, "t": [x + 100.0 for x in last["t"]]})) is None


def test_missing_key_and_undecodable_payloads() -> None:
    """A missing required key is bad_request; bytes that are not a msgpack map are decode_error."""
    with pytest.raises(ProtocolError) as err:
        decode(RawBatch, msgpack.packb({k: v for k, v in GOOD.items() if k != "gyr"}))
    assert err.value.code == "bad_request" and "gyr" in err.value.message
    for payload in (b"\xc1\x00", b"", msgpack.packb([1, 2, 3]), b"\x92\x01"):
        with pytest.raises(ProtocolError) as err2:
            decode(RawBatch, payload)
        assert err2.value.code == "decode_error"


@pytest.mark.parametrize(
    "hint", [{"acc_noise_m_s2": 1e300}, {"gyr_noise_rad_s": 2e4}, {"mag_noise_uT": 0.0}, {"acc_bias_m_s2": -0.01}, {"acc_bias_m_s2": float("nan")}, {"rate_hz": float("inf")}, {"alt_m": float("nan")}]
)
def test_device_info_refuses_hints_no_sensor_has(hint: dict[str, float]) -> None:
    """Noise hints beyond the sensor's range (they overflowed the filters: every attitude NaN),
    non-positive ones and non-finite rates or altitudes are bad_request naming the field; the
    limits themselves are accepted."""
    with pytest.raises(ProtocolError) as err:
        decode(DeviceInfo, msgpack.packb({"v": 1, "model": "x", **hint}))
    assert err.value.code == "bad_request" and next(iter(hint)) in err.value.message
    DeviceInfo.model_validate({"v": 1, "acc_noise_m_s2": 1e5, "gyr_noise_rad_s": 1e4, "mag_noise_uT": 1e5, "acc_bias_m_s2": 0.0, "alt_m": -400.0})


def test_calibration_command_validation() -> None:
    """set needs model, hard_iron_uT and field_uT; a hard_iron model with a soft-iron matrix is refused."""
    ok = decode(CalibrationCommand, msgpack.packb({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1, 2, 3], "field_uT": 48.0}))
    assert ok.soft_iron is not None and np.allclose(ok.soft_iron, np.eye(3))
    bad = [
        ({"v": 1, "action": "set", "model": "hard_iron"}, "bad_request"),
        ({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1, 2], "field_uT": 48.0}, "bad_shape"),
        ({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1, 2, 3], "field_uT": 48.0, "soft_iron": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "bad_request"),
        ({"v": 1, "action": "explode"}, "bad_request"),
        ({"v": 1, "action": "fit"}, "bad_request"),
        ({"v": 1, "action": "fit", "mag": [[1, 2, float("nan")]]}, "non_finite"),
        # no sensor reads such offsets, no soft iron has such gains, and a mirror is no soft iron
        ({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1e10, 0, 0], "field_uT": 48.0}, "out_of_range"),
        ({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1, 2, 3], "field_uT": 1e300}, "bad_request"),
        ({"v": 1, "action": "set", "model": "ellipsoid", "hard_iron_uT": [1, 2, 3], "field_uT": 48.0, "soft_iron": [[1, 1e6, 0], [0, 1, 0], [0, 0, 1]]}, "out_of_range"),
        ({"v": 1, "action": "set", "model": "ellipsoid", "hard_iron_uT": [1, 2, 3], "field_uT": 48.0, "soft_iron": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "bad_request"),
    ]
    for payload, code in bad:
        with pytest.raises(ProtocolError) as err:
            decode(CalibrationCommand, msgpack.packb(payload))
        assert err.value.code == code, payload


def test_outgoing_models_accept_what_the_service_sends() -> None:
    """The service's own maps validate against the models (used by the bus tests on real replies)."""
    from service.core.device import Device, DeviceDefaults

    dev = Device("phone-1", DeviceDefaults())
    batch = decode(RawBatch, msgpack.packb(GOOD))
    att = dev.process(batch)
    AttitudeBatch.model_validate(att)
    DeviceState.model_validate(dev.state())
    CalibrationRecord.model_validate(dev.record())
    ErrorMessage.model_validate(ProtocolError("poor_fit", "x", coverage=0.1).to_wire())
    DeviceInfo.model_validate({"v": 1, "model": "Nexus 5", "frame": "RFU", "rate_hz": 200.0})
    ServiceStatus.model_validate(
        {"v": 1, "instance": "a", "version": "0", "uptime_s": 1.0, "devices": 1, "samples_in": 2, "batches_in": 1, "batches_rejected": 0, "batches_dropped": 0, "samples_per_s": 2.0}
    )
    assert len(att["t"]) == 2 and len(att["cov"][0]) == 9


def test_compiled_decoder_agrees_with_the_model_on_damaged_payloads() -> None:
    """Truncated and byte-damaged RawBatches: whatever the compiled decoder accepts, the model
    accepts with the same values; whatever it declines, ``decode_batch`` (which then asks the
    model) accepts or rejects exactly as the model does."""
    from tests.mutants import PAYLOADS, mutants

    rng = np.random.default_rng(11)
    accepted = rejected = 0
    for payload in PAYLOADS:
        for m in mutants(payload, rng, 1500):
            try:
                model: RawBatch | None = decode(RawBatch, m)
            except ProtocolError:
                model = None
            if decode_raw(np.frombuffer(m, dtype=np.uint8))[0] == WIRE_OK:
                accepted += 1
                assert model is not None, m.hex()
                seq, frame, t, acc, gyr, mag = decode_batch(m)
                assert (seq, frame) == (model.seq, model.frame), m.hex()
                assert np.array_equal(t, model.t) and np.array_equal(acc, model.acc) and np.array_equal(gyr, model.gyr), m.hex()
                assert (mag is None) == (model.mag is None), m.hex()
                if mag is not None and model.mag is not None:
                    assert np.array_equal(mag, model.mag, equal_nan=True), m.hex()
                continue
            try:
                decode_batch(m)
                assert model is not None, m.hex()
            except ProtocolError:
                assert model is None, m.hex()
                rejected += 1
    # both verdicts occur often (damage inside a number leaves a valid batch)
    assert accepted > 300 and rejected > 1000, (accepted, rejected)


def test_compiled_decoder_stays_inside_the_payload(tmp_path: Path) -> None:
    """The compiled decoder never indexes outside the payload, whatever the damage: every
    mutant decoded in a subprocess compiled with NUMBA_BOUNDSCHECK=1 (an out-of-range index
    raises there; compiled normally it would read whatever memory follows)."""
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    run = subprocess.run([sys.executable, "-m", "tests.mutants", "5"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    total, accepted = map(int, run.stdout.split())
    assert total > 9000 and accepted > 500, run.stdout


@pytest.mark.parametrize("filter_name", ["paper", "mekf"])
def test_hot_path_takes_a_damaged_batch_whole_or_not_at_all(filter_name: str) -> None:
    """A device's next batch, damaged: the hot path either gives exactly the full path's bytes
    (the damage left a valid batch) or declines and changes nothing; the full path then
    accepts it as the model does or rejects it with the device untouched."""
    from clients.publish import raw_batches, simulated_phone
    from clients.simulation import simulate
    from service.core.device import Device, DeviceDefaults
    from tests.mutants import mutants

    rng = np.random.default_rng(3)
    rec = simulate(simulated_phone(2, 100.0), 12.0, "wave", seed=9)
    hot, full = Device("dev-1", DeviceDefaults(filter=filter_name)), Device("dev-1", DeviceDefaults(filter=filter_name))
    taken = declined = 0
    for i, msg in enumerate(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 2)):
        payload = encode(msg)
        if i >= 5:
            damaged = next(mutants(payload, rng, 1, truncations=False))
            before = encode(hot.state())
            done = hot.wire_from_payload(damaged)
            if done is not None:
                taken += 1
                assert done == (full.process_to_wire(*decode_batch(damaged)), len(decode(RawBatch, damaged).t))
                assert hot.state() == full.state()
                continue
            declined += 1
            assert encode(hot.state()) == before
        done = hot.wire_from_payload(payload)
        try:
            wire = full.process_to_wire(*decode_batch(payload))
        except ProtocolError as err:  # a damaged time taken above moved the device's clock on
            assert done is None and err.code == "out_of_order"
            continue
        assert done is not None and done[0] == wire and hot.state() == full.state()
    assert taken > 20 and declined > 100, (taken, declined)
