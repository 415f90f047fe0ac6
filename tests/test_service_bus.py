"""The service from the outside: ``imu-aligner serve`` in a subprocess, real zenoh clients."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from benchmarks.faults import glitched
from clients.publish import device_info, raw_batches, simulated_phone
from clients.simulation import Recording, SimulatedPhone, simulate
from schemas.codec import encode, validate
from schemas.messages import AttitudeBatch, CalibrationRecord, DeviceState, ErrorMessage, RawBatch, ServiceStatus
from service.bus import _LogBudget
from service.core.calibration import MagCalibration
from service.core.device import Device, DeviceDefaults, StoredCalibration
from tests.conftest import ROOT, Collector, ServiceProcess, client_config, free_port, get_replies, readme_blocks, wait_for, wait_listening

ENC = zenoh.Encoding("application/msgpack")
BLOCK = zenoh.CongestionControl.BLOCK  # a plain put drops under load; the tests must not


def _ready(session: zenoh.Session) -> None:
    wait_for(lambda: get_replies(session, "aligner/test/status", timeout_s=1.0), 10, what="status reply")


def _stream(session: zenoh.Session, device: str, rec: Any, batch: int = 10, seq0: int = 0) -> int:
    session.put(f"imu/{device}/info", encode(device_info(simulated_phone(0, 100.0))), encoding=ENC)
    n = 0
    for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, batch, seq0):
        session.put(f"imu/{device}/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
        n += 1
    return n


def _one_sample(seq: int, t: float) -> bytes:
    """A RawBatch of one level, still sample (no magnetometer) at ``t``."""
    return bytes(msgpack.packb({"v": 1, "seq": seq, "t": [t], "acc": [[0.0, 0.0, 9.81]], "gyr": [[0.0, 0.0, 0.0]]}))


def test_three_devices_stream_at_once_and_each_gets_every_row(service: ServiceProcess, client: zenoh.Session) -> None:
    """Three devices publishing concurrently each get one AttitudeBatch per batch with one row per sample."""
    _ready(client)
    att = Collector(client, "imu/*/attitude")
    recs = {f"phone{i}": simulate(simulated_phone(i, 100.0), 3.0, "wave", seed=i) for i in range(3)}
    threads = [threading.Thread(target=_stream, args=(client, name, rec)) for name, rec in recs.items()]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for name, rec in recs.items():
        key = f"imu/{name}/attitude"
        wait_for(lambda k=key: att.rows(k) == 300, 15, what=f"300 rows on {key}")  # type: ignore[misc]
        msgs = att.messages[key]
        assert [m["seq"] for m in msgs] == list(range(30))
        assert np.allclose(np.concatenate([m["t"] for m in msgs]), rec.t_s)
        for m in msgs:
            AttitudeBatch.model_validate(m)
        assert msgs[-1]["filter"] == "mekf"  # the service default
        assert msgs[0]["status"] in ("initializing", "aligning") and msgs[-1]["status"] in ("aligning", "aligned")
    att.close()
    states = get_replies(client, "imu/*/state")
    assert sorted(k for k, ok, _ in states if ok) == [f"imu/phone{i}/state" for i in range(3)]
    for _, _, st in states:
        DeviceState.model_validate(st)
        assert st["samples"] == 300 and st["batches"] == 30 and st["rejected"] == 0 and st["gaps"] == 0
    ((key, ok, status),) = get_replies(client, "aligner/test/status?devices=true")
    ServiceStatus.model_validate(status)
    assert ok and status["devices"] == 3 and status["samples_in"] == 900 and status["batches_rejected"] == 0
    assert set(status["per_device"]) == {"phone0", "phone1", "phone2"}
    tokens = [str(r.ok.key_expr) for r in client.liveliness().get("aligner/*", timeout=5) if r.ok is not None]
    assert tokens == ["aligner/test"]


def _command(session: zenoh.Session, device: str, payload: dict[str, Any]) -> tuple[bool, dict[str, Any]]:
    ((_, ok, body),) = get_replies(session, f"imu/{device}/calibration", payload=msgpack.packb(payload))
    return ok, body


def test_a_device_that_changes_its_estimator_is_told_the_new_one_in_every_batch(service: ServiceProcess, client: zenoh.Session) -> None:
    """A DeviceInfo that moves a streaming device from ``paper`` to ``mekf``: every AttitudeBatch
    after it names ``mekf``, also once the status and flags are again those of a ``paper``
    batch (the encoder's cached bytes for that combination once said ``paper``)."""
    _ready(client)
    att = Collector(client, "imu/switcher/attitude")
    rec = simulate(simulated_phone(0, 100.0), 4.0, "static", seed=2)
    msgs = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10))
    client.put("imu/switcher/info", encode({**device_info(simulated_phone(0, 100.0)), "filter": "paper"}), encoding=ENC)
    for msg in msgs[:20]:
        client.put("imu/switcher/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/switcher/attitude") == 200, 10, what="20 paper batches")
    client.put("imu/switcher/info", encode({**device_info(simulated_phone(0, 100.0)), "filter": "mekf"}), encoding=ENC)
    wait_for(lambda: get_replies(client, "imu/switcher/state")[0][2].get("filter") == "mekf", 10, what="the switch to mekf")
    for msg in msgs[20:]:
        client.put("imu/switcher/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/switcher/attitude") == 10 * len(msgs), 10, what="every batch")
    before, after = att.messages["imu/switcher/attitude"][:20], att.messages["imu/switcher/attitude"][20:]
    assert all(m["filter"] == "paper" for m in before) and all(m["filter"] == "mekf" for m in after), [(m["seq"], m["filter"]) for m in att.messages["imu/switcher/attitude"]]
    seen = {(m["status"], tuple(sorted(m["flags"].items()))) for m in before}
    assert any((m["status"], tuple(sorted(m["flags"].items()))) in seen for m in after)  # the case that once failed
    att.close()


def test_a_device_info_sent_just_before_the_first_batch_applies_to_it(service: ServiceProcess, client: zenoh.Session) -> None:
    """300 devices each send a DeviceInfo (estimator ``paper``, the service's default being
    ``mekf``) and, right after it, their first batches: every device's first AttitudeBatch is
    the paper filter's. DeviceInfo came through a callback thread once and could be overtaken
    by the batches behind it (1 device in 200-1,000 here)."""
    _ready(client)
    att = Collector(client, "imu/*/attitude")
    rec = simulate(simulated_phone(0, 100.0), 0.3, "static", seed=2)
    msgs = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10)]
    info = encode({**device_info(simulated_phone(0, 100.0)), "filter": "paper"})
    names = [f"early{i}" for i in range(300)]
    for name in names:
        client.put(f"imu/{name}/info", info, encoding=ENC)
        for msg in msgs:
            client.put(f"imu/{name}/raw", msg, encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: all(att.rows(f"imu/{n}/attitude") >= 10 * len(msgs) for n in names), 30, what="every device's batches")
    late = [n for n in names if att.messages[f"imu/{n}/attitude"][0]["filter"] != "paper"]
    assert late == [], f"{len(late)} devices' first batch ran before their DeviceInfo"
    att.close()


def test_a_device_info_applies_to_the_batches_sent_after_it_not_to_a_backlog_before_it(service: ServiceProcess, client: zenoh.Session) -> None:
    """20 devices put 60 batches each back to back (a backlog in the aligner's queue); halfway,
    one of them switches from ``paper`` to ``mekf``. Its batches sent before the DeviceInfo are
    ``paper``'s and those after it ``mekf``'s. A DeviceInfo once applied at once, also to the
    batches sent before it that were still queued."""
    _ready(client)
    att = Collector(client, "imu/*/attitude")
    rec = simulate(simulated_phone(0, 100.0), 6.0, "wave", seed=5)
    msgs = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10)]
    info = device_info(simulated_phone(0, 100.0))
    names = [f"busy{i}" for i in range(20)]
    for name in names:
        client.put(f"imu/{name}/info", encode({**info, "filter": "paper"}), encoding=ENC, congestion_control=BLOCK)
    switch = len(msgs) // 2
    for k, msg in enumerate(msgs):
        if k == switch:
            client.put("imu/busy0/info", encode({**info, "filter": "mekf"}), encoding=ENC, congestion_control=BLOCK)
        for name in names:
            client.put(f"imu/{name}/raw", msg, encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: all(att.rows(f"imu/{n}/attitude") == 10 * len(msgs) for n in names), 30, what="every batch answered")
    ((_, _, status),) = get_replies(client, "aligner/test/status")
    assert status["batches_dropped"] == 0
    filters = [m["filter"] for m in att.messages["imu/busy0/attitude"]]
    assert filters == ["paper"] * switch + ["mekf"] * (len(msgs) - switch), filters
    assert all(m["filter"] == "paper" for n in names[1:] for m in att.messages[f"imu/{n}/attitude"])
    att.close()


# the start of a client script run as ``python -c SCRIPT ENDPOINT ...``: its session ``s``
_CLIENT_SCRIPT = """
import collections, json, sys, threading, time, zenoh, msgpack
cfg = zenoh.Config()
cfg.insert_json5("mode", '"client"')
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
s = zenoh.open(cfg)
"""

_FLOODER = (
    _CLIENT_SCRIPT
    + """
pub = s.declare_publisher("imu/flooder/info")
answered = threading.Event()
answer = s.declare_subscriber("imu/flooder/attitude", lambda sample: answered.set())
infos = [msgpack.packb({"v": 1, "filter": f}) for f in ("mekf", "paper")] + [msgpack.packb({"v": 1, "filter": "none such"})]
print("flooding", flush=True)
n, end = 0, time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    pub.put(infos[n % 3])
    n += 1
s.put("imu/flooder/info", infos[1], congestion_control=zenoh.CongestionControl.BLOCK)  # the last: paper
# its first batch, after it on the same link: a batch put from another session may overtake a
# DeviceInfo still held back in the aligner's receive path (the flood fills its channel), and
# the aligner rightly applies a DeviceInfo only to the batches that came after it
s.put("imu/flooder/raw", bytes.fromhex(sys.argv[3]), encoding=zenoh.Encoding("application/msgpack"), congestion_control=zenoh.CongestionControl.BLOCK)
print(n, flush=True)
# closed only once its batch is answered (or 15 s on): a session closed right after a put
# behind a flood in its transmit queue may not have sent it yet
answered.wait(15.0)
s.close()
"""
)


def test_a_device_flooding_device_info_neither_stalls_the_others_nor_loses_their_device_info(service: ServiceProcess, client: zenoh.Session) -> None:
    """A device puts DeviceInfo in a loop for 3 s (hundreds of thousands; valid, switching
    estimators, and invalid) while another streams in real time and switches its estimator
    mid-stream. The calm device gets every batch answered, each by the estimator its last
    DeviceInfo before that batch chose; the flooder's last DeviceInfo is applied, the excess is
    counted and reported to it as ``overloaded``. Each DeviceInfo once became a queued command,
    run before any batch: the calm device's batches waited behind the whole flood (over a minute)."""
    _ready(client)
    att = Collector(client, "imu/*/attitude")
    diags = Collector(client, "imu/flooder/diagnostics")
    rec = simulate(simulated_phone(0, 100.0), 3.0, "wave", seed=4)
    msgs = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10)]
    info = device_info(simulated_phone(0, 100.0))
    with subprocess.Popen([sys.executable, "-c", _FLOODER, service.endpoint, "3.0", msgs[0].hex()], stdout=subprocess.PIPE, text=True) as flooder:
        try:
            assert flooder.stdout is not None and flooder.stdout.readline().strip() == "flooding"
            time.sleep(0.3)
            switch = len(msgs) // 2
            start = time.monotonic()
            for k, msg in enumerate(msgs):  # 100 Hz in batches of 10, in real time
                if k in (0, switch):
                    client.put("imu/calm/info", encode({**info, "filter": "paper" if k == 0 else "mekf"}), encoding=ENC)
                time.sleep(max(0.0, start + 0.1 * k - time.monotonic()))
                client.put("imu/calm/raw", msg, encoding=ENC, congestion_control=BLOCK)
            sent = int(flooder.stdout.readline())
            assert flooder.wait(20) == 0
        finally:
            flooder.kill()
    assert sent > 20_000, f"the flooder put only {sent} DeviceInfos"
    wait_for(lambda: att.rows("imu/calm/attitude") == 10 * len(msgs), 15, what="every batch of the calm device answered")
    calm = att.messages["imu/calm/attitude"]
    assert [m["seq"] for m in calm] == list(range(len(msgs)))
    assert [m["filter"] for m in calm] == ["paper"] * switch + ["mekf"] * (len(msgs) - switch)
    try:
        wait_for(lambda: att.rows("imu/flooder/attitude") == 10, 10, what="the flooder's batch answered")
    except AssertionError as err:  # did its batch reach the aligner at all (batches_in: the calm one's 30 and its 1)?
        raise AssertionError(f"{err}; the aligner's status: {get_replies(client, 'aligner/test/status')}") from None
    assert att.messages["imu/flooder/attitude"][0]["filter"] == "paper"  # its last DeviceInfo before it
    ((_, _, status),) = get_replies(client, "aligner/test/status")
    assert 0 < status["infos_dropped"] < sent, status
    wait_for(lambda: any(d["error"] == "overloaded" for d in diags.messages.get("imu/flooder/diagnostics", [])), 5, what="an overloaded diagnostic")
    reported = [d for d in diags.messages["imu/flooder/diagnostics"] if d["error"] == "overloaded"]
    assert all(d["dropped"] > 0 and "DeviceInfo" in d["message"] for d in reported), reported
    assert any(d["error"] == "bad_request" for d in diags.messages["imu/flooder/diagnostics"])  # its invalid ones
    att.close()
    diags.close()


_ASKER = (
    _CLIENT_SCRIPT
    + """
seen, lock = collections.Counter(), threading.Lock()
def on_reply(reply):
    kind = "ok" if reply.ok is not None else msgpack.unpackb(reply.err.payload.to_bytes()).get("error")
    with lock:
        seen[kind] += 1
print("asking", flush=True)
# for argv[2] s, and on until the aligner says overloaded (at most 15 s): on a loaded machine
# this process may ask too slowly to fill the aligner's query queue within the first seconds
n, start = 0, time.monotonic()
while (elapsed := time.monotonic() - start) < float(sys.argv[2]) or (not seen["overloaded"] and elapsed < 15.0):
    s.get(sys.argv[3], handler=on_reply, timeout=30.0)
    n += 1
time.sleep(1.0)
with lock:
    print(json.dumps({"asked": n, **seen}), flush=True)
s.close()
"""
)


@pytest.mark.parametrize("asked", ["imu/*/state", "imu/*/calibration"])
def test_a_client_asking_every_device_in_a_loop_does_not_stall_the_batches(service: ServiceProcess, client: zenoh.Session, asked: str) -> None:
    """300 devices stream in real time while another client asks ``imu/*/state`` (or
    ``imu/*/calibration``) in a loop for 3 s (about 2,000 queries/s, each answered with 300
    replies), and on until it is told ``overloaded`` (at most 15 s; a loaded machine slows the
    asker too): every batch is answered within 15 s of the end, and the queries the aligner has
    no room for are told ``overloaded``. State queries once ran before any batch and without
    bound: every batch of this run waited behind the whole backlog of queries (tens of
    seconds); calibration queries were answered from zenoh's threads, without bound, taking
    the GIL from the worker (p99 latency 0.65 s, ``benchmarks/floods.py``)."""
    _ready(client)
    att = Collector(client, "imu/*/attitude")
    rec = simulate(simulated_phone(0, 100.0), 3.0, "static", seed=6)
    msgs = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10)]
    names = [f"polled{i}" for i in range(300)]
    for name in names:
        client.put(f"imu/{name}/raw", msgs[0], encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: all(att.rows(f"imu/{n}/attitude") == 10 for n in names), 15, what="every device known")
    with subprocess.Popen([sys.executable, "-c", _ASKER, service.endpoint, "3.0", asked], stdout=subprocess.PIPE, text=True) as asker:
        try:
            assert asker.stdout is not None and asker.stdout.readline().strip() == "asking"
            start = time.monotonic()
            for k, msg in enumerate(msgs[1:], start=1):  # 100 Hz in batches of 10, in real time
                time.sleep(max(0.0, start + 0.1 * k - time.monotonic()))
                for name in names:
                    client.put(f"imu/{name}/raw", msg, encoding=ENC, congestion_control=BLOCK)
            wait_for(lambda: all(att.rows(f"imu/{n}/attitude") == 10 * len(msgs) for n in names), 15, what="every batch answered")
            seen = json.loads(asker.stdout.readline())
            assert asker.wait(10) == 0
        finally:
            asker.kill()
    assert seen["asked"] > 1000 and seen.get("ok", 0) > 0 and seen.get("overloaded", 0) > 0, seen
    assert all([m["seq"] for m in att.messages[f"imu/{n}/attitude"]] == list(range(len(msgs))) for n in names)
    att.close()


_PHONES = """
import json, resource, sys, zenoh, msgpack
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # a socket per session
sessions = []
for i in range(int(sys.argv[2])):
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    try:
        sessions.append(zenoh.open(cfg))
    except zenoh.ZError as err:
        print(json.dumps({"opened": i, "error": str(err)[:200]}), flush=True)
        break
batch = msgpack.packb({"v": 1, "seq": 0, "t": [0.0, 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2})
for i, s in enumerate(sessions):
    s.put(f"imu/phone{i}/raw", batch, congestion_control=zenoh.CongestionControl.BLOCK)
print(json.dumps({"opened": len(sessions)}), flush=True)
sys.stdin.read()  # until the test is done
for s in sessions:
    s.close()
"""


@pytest.mark.parametrize("router", ["the aligner", "zenohd"])
def test_more_phones_than_zenohs_default_session_limit_each_stream_from_its_own_session(router: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """1,100 phones, each with a zenoh session of its own (as phones in a building are), connect
    to the router, the aligner itself or zenohd serving deploy/zenohd.json5 with the aligner its
    client, and each one's first batch is answered. zenoh accepts 1,000 sessions by default: the
    1,001st phone could not connect to an aligner that holds 10,000 devices (its router's
    limit is now max_devices + 1,000). The aligner starts with a soft limit of 1,024 open
    files, as many systems give a process, and raises it itself."""
    phones = 1100
    behind = str(request.getfixturevalue("zenohd").endpoint) if router == "zenohd" else None
    svc = ServiceProcess(tmp_path, behind=behind)
    svc.open_files = (1024, 0)  # a common soft limit: the aligner raises its own towards max_devices + 1,000 sessions
    svc.start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        att = Collector(session, "imu/*/attitude")
        with subprocess.Popen([sys.executable, "-c", _PHONES, svc.endpoint, str(phones)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) as proc:
            try:
                assert proc.stdout is not None
                assert json.loads(proc.stdout.readline()) == {"opened": phones}
                wait_for(lambda: len(att.messages) == phones, 30, what=f"{phones} phones' first attitude")
                assert sorted(att.messages) == sorted(f"imu/phone{i}/attitude" for i in range(phones))
                ((_, ok, status),) = get_replies(session, "aligner/test/status")
                assert ok and status["devices"] == phones and status["batches_rejected"] == 0
            finally:
                proc.communicate(timeout=60)
        att.close()
        assert "Traceback" not in svc.output()
    finally:
        session.close()
        svc.stop()


def test_an_aligner_whose_hard_limit_of_open_files_is_below_its_sessions_says_so(tmp_path: Path) -> None:
    """Started with 1,024 / 1,500 open files (soft / hard), the aligner raises its soft limit to
    the hard one and warns, in one line naming both, that fewer than max_devices phones can
    connect; it still starts and answers."""
    svc = ServiceProcess(tmp_path)
    svc.open_files = (1024, 1500)
    svc.start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        warnings = [line for line in svc.output().splitlines() if "WARNING" in line and "open at most" in line]
        assert len(warnings) == 1 and "1500 files" in warnings[0] and "max_devices=10000" in warnings[0], svc.output()
    finally:
        session.close()
        svc.stop()


def test_mekfs_own_settings_come_from_the_settings_file(tmp_path: Path) -> None:
    """``[mekf]`` in ``serve --settings`` sets mekf's own settings for every device: with
    ``rest_min_s = 2`` a still, provisioned phone is aligned only after 2 s of rest, where the
    defaults align it within 1 s (the same stream through a ``Device`` with them). A name mekf
    does not have, or a value it cannot take, ends ``serve`` at once naming it."""
    settings = tmp_path / "settings.toml"
    settings.write_text("[mekf]\nrest_min_s = 2.0\n", encoding="utf-8")
    phone = simulated_phone(0, 100.0)
    rec = simulate(phone, 4.0, "static", seed=3)
    field = float(np.linalg.norm(phone.field_ned_uT))
    default = Device("still", DeviceDefaults())
    default.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), field), 1, 0.0), 1)
    for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10):
        default.process(validate(RawBatch, msg))
    assert default.state()["time_to_align_s"] < 1.0, default.state()
    svc = ServiceProcess(tmp_path, extra=["--settings", str(settings)]).start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        ok, body = _command(session, "still", {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": phone.hard_iron_uT.tolist(), "field_uT": field})
        assert ok and body["status"] == "calibrated", body
        _stream(session, "still", rec)
        wait_for(lambda: get_replies(session, "imu/still/state")[0][2].get("samples") == len(rec.t_s), 20, what="every sample of the still phone")
        ((_, ok, state),) = get_replies(session, "imu/still/state")
        assert ok and state["status"] == "aligned" and 2.0 <= state["time_to_align_s"] < 3.0, state
    finally:
        session.close()
        svc.stop()
    for table, words in (("nonsense = 1.0", "'nonsense' is not a setting of mekf"), ("acc_lp_tau_s = 0.0", "acc_lp_tau_s = 0.0: needs a finite value above 0")):
        settings.write_text(f"[mekf]\n{table}\n", encoding="utf-8")
        cmd = [sys.executable, "-m", "service.cli", "serve", "--store", str(tmp_path / "c.sqlite3"), "--settings", str(settings)]
        res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=30, check=False)
        assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_a_state_query_right_after_a_first_batch_waits_for_it_behind_a_backlog(service: ServiceProcess, client: zenoh.Session) -> None:
    """300 devices put their first batch back to back, and the last one's state is asked right
    after: the query waits for that batch, queued behind the others, and gets the device's
    state, with the batch counted. It was answered ``unknown_device`` while the batch waited."""
    _ready(client)
    rec = simulate(simulated_phone(0, 100.0), 0.1, "static", seed=7)
    (first,) = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10)]
    names = [f"queued{i}" for i in range(300)]
    for name in names:
        client.put(f"imu/{name}/raw", first, encoding=ENC, congestion_control=BLOCK)
    replies = get_replies(client, f"imu/{names[-1]}/state")
    assert [(ok, body.get("error")) for _, ok, body in replies] == [(True, None)], replies
    assert replies[0][2]["batches"] == 1 and replies[0][2]["samples"] == 10
    ((_, ok, body),) = get_replies(client, "imu/never-streamed/state")  # nothing queued: at once, as before
    assert not ok and body["error"] == "unknown_device"


def test_calibration_on_a_rotating_device_survives_kill_9(tmp_path: Path) -> None:
    """start → tumbling stream → finish stores an offset within 1 µT of the truth; a kill -9 and restart keep it;
    imu/*/calibration answers for every device the aligner knows."""
    svc = ServiceProcess(tmp_path).start()
    session = zenoh.open(client_config(svc.endpoint))
    svc2: ServiceProcess | None = None  # the restarted aligner, stopped in finally (an assertion after its start left it running)
    try:
        _ready(session)
        phone = simulated_phone(5, 100.0)
        ok, rec = _command(session, "tumbler", {"v": 1, "action": "start"})
        assert ok and rec["status"] == "collecting"
        tumble = simulate(phone, 60.0, "tumble", seed=3)
        n = _stream(session, "tumbler", tumble, batch=50)
        _stream(session, "plain", simulate(simulated_phone(1, 100.0), 1.0, "static", seed=1))
        wait_for(lambda: get_replies(session, "imu/tumbler/state")[0][2]["batches"] == n, 20, what="all tumble batches")
        # progress is refreshed at most twice a second under load (docs/PROTOCOL_NOTES.md)
        progress = wait_for(lambda: (r := get_replies(session, "imu/tumbler/calibration")[0][2])["collecting"]["samples"] > 1000 and r, 5, what="collecting progress")
        assert progress["status"] == "collecting" and progress["collecting"]["coverage"] > 0.6 and progress["collecting"]["empty"] == sorted(progress["collecting"]["empty"])
        ok, rec = _command(session, "tumbler", {"v": 1, "action": "finish"})
        assert ok, rec
        CalibrationRecord.model_validate(rec)
        assert rec["status"] == "calibrated" and rec["model"] == "hard_iron" and rec["revision"] == 1
        offset_err = np.abs(np.array(rec["hard_iron_uT"]) - phone.hard_iron_uT)
        assert offset_err.max() < 1.0, offset_err
        assert abs(rec["field_uT"] - 50.0) < 1.0
        ok, prov = _command(session, "provisioned", {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 45.0})
        assert ok and prov["revision"] == 1 and prov["status"] == "calibrated"

        everyone = {k: body for k, ok, body in get_replies(session, "imu/*/calibration") if ok}
        assert set(everyone) == {"imu/tumbler/calibration", "imu/plain/calibration", "imu/provisioned/calibration"}
        assert everyone["imu/plain/calibration"]["status"] == "none"

        svc.kill9()
        session.close()
        svc2 = ServiceProcess(tmp_path, store=svc.store).start()
        session = zenoh.open(client_config(svc2.endpoint))
        _ready(session)
        ((_, ok, after),) = get_replies(session, "imu/tumbler/calibration")
        assert ok and after["status"] == "calibrated" and after["revision"] == 1
        assert np.allclose(after["hard_iron_uT"], rec["hard_iron_uT"])
        assert {k for k, ok, _ in get_replies(session, "imu/*/calibration") if ok} == {"imu/tumbler/calibration", "imu/provisioned/calibration"}
        # a device known from the store alone has the empty state, which says it holds a calibration
        ((_, ok, empty),) = get_replies(session, "imu/provisioned/state")
        assert ok and empty["t"] is None and empty["samples"] == 0 and empty["status"] == "initializing", empty
        assert empty["flags"] == {"mag_calibrated": True, "mag_used": False, "at_rest": False, "accel_disturbed": False, "mag_disturbed": False, "attitude_reset": False}
        # the calibration applies to the stream after the restart
        _stream(session, "tumbler", simulate(phone, 1.0, "static", seed=9))
        wait_for(lambda: get_replies(session, "imu/tumbler/state")[0][2]["flags"]["mag_calibrated"], 10, what="calibrated stream")
    finally:
        session.close()
        if svc2 is not None:
            svc2.stop()
        svc.stop()


BAD_BATCHES: list[tuple[str, bytes]] = [
    ("decode_error", b"\xc1not msgpack"),
    ("decode_error", msgpack.packb([1, 2, 3])),
    ("bad_request", msgpack.packb({"v": 1, "seq": 1, "t": [1.0], "acc": [[0, 0, 9.8]]})),
    ("bad_request", msgpack.packb({"v": 2, "seq": 1, "t": [1.0], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0]]})),
    ("bad_shape", msgpack.packb({"v": 1, "seq": 1, "t": [1.0, 1.1], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0], [0, 0, 0]]})),
    ("bad_shape", msgpack.packb({"v": 1, "seq": 1, "t": [1.0], "acc": [[0, 0]], "gyr": [[0, 0, 0]]})),
    ("non_finite", msgpack.packb({"v": 1, "seq": 1, "t": [1.0], "acc": [[0, 0, float("nan")]], "gyr": [[0, 0, 0]]})),
    ("out_of_range", msgpack.packb({"v": 1, "seq": 1, "t": [6.0], "acc": [[0, 0, 9.8]], "gyr": [[-1.6e124, 0, 0]]})),  # a known device: the hot path sees it first
    ("non_monotonic_time", msgpack.packb({"v": 1, "seq": 1, "t": [1.0, 0.9], "acc": [[0, 0, 9.8]] * 2, "gyr": [[0, 0, 0]] * 2})),
    ("too_large", msgpack.packb({"v": 1, "seq": 1, "t": [0.001 * i for i in range(5000)], "acc": [[0, 0, 9.8]] * 5000, "gyr": [[0, 0, 0]] * 5000})),
]


def test_every_bad_input_gets_its_diagnostic_and_other_devices_keep_streaming(service: ServiceProcess, client: zenoh.Session) -> None:
    """Each rejection case: a diagnostic with its code on imu/{device}/diagnostics, counted, no state change;
    a good device streaming at the same time loses nothing."""
    _ready(client)
    diags = Collector(client, "imu/*/diagnostics")
    att = Collector(client, "imu/*/attitude")
    good = simulate(simulated_phone(2, 100.0), 4.0, "static", seed=2)
    stop = threading.Event()

    def stream_good() -> None:
        for msg in raw_batches(good.t_s, good.acc_m_s2, good.gyr_rad_s, good.mag_uT, 10):
            client.put("imu/good/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
            time.sleep(0.005)
            if stop.is_set():
                return

    th = threading.Thread(target=stream_good)
    th.start()
    # one accepted batch first, so that out_of_order has something to be out of order with
    client.put("imu/bad/raw", msgpack.packb({"v": 1, "seq": 0, "t": [5.0], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0]]}), encoding=ENC)
    wait_for(lambda: att.rows("imu/bad/attitude") == 1, 10, what="first bad-device row")
    cases = [*BAD_BATCHES, ("out_of_order", msgpack.packb({"v": 1, "seq": 1, "t": [4.0], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0]]}))]
    for _, payload in cases:
        client.put("imu/bad/raw", payload, encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: len(diags.messages.get("imu/bad/diagnostics", [])) == len(cases), 10, what="one diagnostic per bad batch")
    codes = [d["error"] for d in diags.messages["imu/bad/diagnostics"]]
    assert codes == [c for c, _ in cases]
    for d in diags.messages["imu/bad/diagnostics"]:
        ErrorMessage.model_validate(d)
        assert d["device"] == "bad" and d["message"]
    # a device restart (seq 0) with an earlier time is accepted and re-initialises
    client.put("imu/bad/raw", msgpack.packb({"v": 1, "seq": 0, "t": [1.0], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0]]}), encoding=ENC)
    wait_for(lambda: att.rows("imu/bad/attitude") == 2, 10, what="restart accepted")
    th.join()
    wait_for(lambda: att.rows("imu/good/attitude") == len(good.t_s), 15, what="every good row")
    assert "imu/good/diagnostics" not in diags.messages
    ((_, _, bad_state),) = get_replies(client, "imu/bad/state")
    assert bad_state["rejected"] == len(cases) and bad_state["batches"] == 2
    ((_, _, good_state),) = get_replies(client, "imu/good/state")
    assert good_state["rejected"] == 0 and good_state["samples"] == len(good.t_s)
    ((_, _, status),) = get_replies(client, "aligner/test/status")
    assert status["batches_rejected"] == len(cases)
    assert "Traceback" not in service.output()
    diags.close()
    att.close()


def test_the_readmes_device_example_runs_as_written(service: ServiceProcess, client: zenoh.Session) -> None:
    """The README's "Pointing a real device at it" snippet, in a subprocess, with only the
    aligner's host and port put in: its DeviceInfo and RawBatch carry the protocol's encoding,
    and the aligner answers with the device's attitude."""
    _ready(client)
    snippet = readme_blocks("python", after="## Pointing a real device at it")[0]
    assert "tcp/ALIGNER-HOST:7447" in snippet
    seen: list[tuple[str, str]] = []
    sub = client.declare_subscriber("imu/phone-42/**", lambda s: seen.append((str(s.key_expr), str(s.encoding))))
    try:
        res = subprocess.run([sys.executable, "-c", snippet.replace("tcp/ALIGNER-HOST:7447", service.endpoint)], cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
        assert res.returncode == 0, res.stderr
        wait_for(lambda: any(k == "imu/phone-42/attitude" for k, _ in seen), 10, what="the example device's attitude")
    finally:
        sub.undeclare()
    assert dict(seen) == {"imu/phone-42/info": "application/msgpack", "imu/phone-42/raw": "application/msgpack", "imu/phone-42/attitude": "application/msgpack"}, seen
    ((_, ok, state),) = get_replies(client, "imu/phone-42/state")
    assert ok and state["samples"] == 2 and state["rejected"] == 0, state


def test_a_second_source_under_one_device_name_is_named_in_the_diagnostic(service: ServiceProcess, client: zenoh.Session) -> None:
    """Two streams under one name (source A at t ≈ 10 s, source B started later at t ≈ 0 s):
    B's seq 0 is a restart and A's next batch is after it, so B's next batch is behind in
    time and in seq; its ``out_of_order`` diagnostic asks whether a second source streams as
    the device. A batch behind in time only (a repeated time, seq ahead) is not told so."""
    _ready(client)
    diags = Collector(client, "imu/twin/diagnostics")
    att = Collector(client, "imu/twin/attitude")

    def put(seq: int, t: float) -> None:
        client.put("imu/twin/raw", msgpack.packb({"v": 1, "seq": seq, "t": [t], "acc": [[0, 0, 9.8]], "gyr": [[0, 0, 0]]}), encoding=ENC, congestion_control=BLOCK)

    for seq in range(5):  # A
        put(seq, 10.0 + 0.1 * seq)
    put(0, 0.0)  # B starts: a restart
    put(5, 10.5)  # A goes on: after B's 0.0
    wait_for(lambda: att.rows("imu/twin/attitude") == 7, 10, what="A's five batches, B's restart and A's next")
    put(1, 0.1)  # B goes on: behind in time and seq
    put(6, 10.5)  # A repeats a time: behind in time, seq ahead
    wait_for(lambda: len(diags.messages.get("imu/twin/diagnostics", [])) == 2, 10, what="two diagnostics")
    behind, repeated = diags.messages["imu/twin/diagnostics"]
    assert behind["error"] == "out_of_order" and behind["seq"] == 1, behind
    assert "seq 1 is behind too: is a second source streaming as twin? give each its own device name" in behind["message"], behind
    assert repeated["error"] == "out_of_order" and repeated["seq"] == 6 and "second source" not in repeated["message"], repeated
    diags.close()
    att.close()


def test_bad_queries_get_error_replies_not_silence(service: ServiceProcess, client: zenoh.Session) -> None:
    """Unknown device state → unknown_device; bad command payloads → their codes; unknown calibration → status none."""
    _ready(client)
    ((_, ok, body),) = get_replies(client, "imu/nobody/state")
    assert not ok and body["error"] == "unknown_device"
    ((_, ok, body),) = get_replies(client, "imu/nobody/calibration")
    assert ok and body["status"] == "none" and body["revision"] == 0
    assert get_replies(client, "imu/*/state") == []
    for payload, code in [
        (b"\xc1", "decode_error"),
        (msgpack.packb({"v": 1, "action": "bogus"}), "bad_request"),
        (msgpack.packb({"v": 1, "action": "finish"}), "bad_request"),
        (msgpack.packb({"v": 1, "action": "fit", "mag": [[1.0, 2.0, 3.0]] * 10}), "insufficient_data"),
        (msgpack.packb({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1, 2]}), "bad_shape"),
    ]:
        ((_, ok, body),) = get_replies(client, "imu/nobody/calibration", payload=payload)
        assert not ok and body["error"] == code, (payload, body)
    ((_, ok, body),) = get_replies(client, "imu/*/calibration", payload=msgpack.packb({"v": 1, "action": "reset"}))
    assert not ok and body["error"] == "bad_request"
    # fit from payload, without storing: a record with the metrics, nothing stored
    rng = np.random.default_rng(4)
    d = rng.normal(size=(300, 3))
    mag = 10.0 + 47.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    ((_, ok, body),) = get_replies(client, "imu/nobody/calibration", payload=msgpack.packb({"v": 1, "action": "fit", "mag": mag.tolist(), "store": False}))
    assert ok and body["stored"] is False and np.allclose(body["hard_iron_uT"], 10.0, atol=0.1)
    # the same samples from a sample-and-hold stream (each repeated in 3 rows): each taken once
    ((_, ok, held),) = get_replies(client, "imu/nobody/calibration", payload=msgpack.packb({"v": 1, "action": "fit", "mag": np.repeat(mag, 3, axis=0).tolist(), "store": False}))
    assert ok and held["samples"] == body["samples"] == 300 and held["hard_iron_uT"] == body["hard_iron_uT"] and held["residual_uT"] == body["residual_uT"]
    ((_, ok, body),) = get_replies(client, "imu/nobody/calibration")
    assert body["status"] == "none"
    ((_, ok, body),) = get_replies(client, "imu/nobody/calibration", payload=msgpack.packb({"v": 1, "action": "fit", "mag": mag.tolist()}))
    assert ok and body["status"] == "calibrated" and body["revision"] == 1
    ((_, ok, body),) = get_replies(client, "imu/nobody/calibration", payload=msgpack.packb({"v": 1, "action": "reset"}))
    assert ok and body["status"] == "none" and body["revision"] == 2


def test_history_rollback_and_refusal_survive_kill_9(tmp_path: Path) -> None:
    """Revisions are kept newest first (``?history=true``); a refused fit keeps the previous
    calibration; rollback re-applies an old revision as a new one; all of it survives kill -9."""
    svc = ServiceProcess(tmp_path).start()
    session = zenoh.open(client_config(svc.endpoint))
    svc2: ServiceProcess | None = None  # the restarted aligner, stopped in finally (an assertion after its start left it running)
    try:
        _ready(session)
        rng = np.random.default_rng(8)
        d = rng.normal(size=(800, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ok, first = _command(session, "dev", {"v": 1, "action": "fit", "mag": (np.array([5.0, 6.0, 7.0]) + 47.0 * d).tolist()})
        assert ok and first["revision"] == 1 and first["source"] == "fit"
        ok, second = _command(session, "dev", {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [9.0, 9.0, 9.0], "field_uT": 47.0})
        assert ok and second["revision"] == 2
        half = np.array([1.0, 1.0, 1.0]) + 47.0 * d[d[:, 2] > 0]
        ok, refused = _command(session, "dev", {"v": 1, "action": "fit", "mag": half.tolist()})
        assert not ok and refused["error"] == "poor_fit" and refused["coverage"] < 0.6 and "uncovered" in refused["message"]
        ((_, _, current),) = get_replies(session, "imu/dev/calibration")
        assert current["revision"] == 2 and current["hard_iron_uT"] == [9.0, 9.0, 9.0]
        ok, rolled = _command(session, "dev", {"v": 1, "action": "rollback", "revision": 1})
        assert ok and rolled["revision"] == 3 and rolled["source"] == "rollback"
        assert np.allclose(rolled["hard_iron_uT"], first["hard_iron_uT"])
        ok, missing = _command(session, "dev", {"v": 1, "action": "rollback", "revision": 99})
        assert not ok and missing["error"] == "bad_request"
        svc.kill9()
        session.close()
        svc2 = ServiceProcess(tmp_path, store=svc.store).start()
        session = zenoh.open(client_config(svc2.endpoint))
        _ready(session)
        ((_, ok, rec),) = get_replies(session, "imu/dev/calibration?history=true")
        assert ok and rec["revision"] == 3
        assert [h["revision"] for h in rec["history"]] == [3, 2, 1]
        assert [h["source"] for h in rec["history"]] == ["rollback", "set", "fit"]
    finally:
        session.close()
        if svc2 is not None:
            svc2.stop()
        svc.stop()


def test_publish_rate_decimates_the_attitude_batches_over_zenoh(tmp_path: Path) -> None:
    """``serve --publish-rate-hz 20``: a 100 Hz phone in batches of 10 (one RawBatch every
    100 ms) gets one AttitudeBatch per RawBatch carrying the two rows due in it, 50 ms apart,
    through the hot path and the full path alike (the first batch); the state query still
    reports the latest sample and counts every one."""
    svc = ServiceProcess(tmp_path, extra=["--publish-rate-hz", "20"]).start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        att = Collector(session, "imu/thin/attitude")
        rec = simulate(simulated_phone(0, 100.0), 3.0, "wave", seed=4)
        n = _stream(session, "thin", rec)
        wait_for(lambda: len(att.messages.get("imu/thin/attitude", [])) == n, 10, what="one AttitudeBatch per RawBatch")
        msgs = att.messages["imu/thin/attitude"]
        assert [m["seq"] for m in msgs] == list(range(n)) and all(len(m["t"]) == len(m["q"]) == len(m["cov"]) == 2 for m in msgs)
        times = np.concatenate([m["t"] for m in msgs])
        assert np.allclose(np.diff(times), 0.05) and np.allclose(times, rec.t_s[::5])
        ((_, ok, state),) = get_replies(session, "imu/thin/state")
        assert ok and state["t"] == float(rec.t_s[-1]) and state["samples"] == len(rec.t_s)
        att.close()
    finally:
        session.close()
        svc.stop()


def test_a_learned_gyro_bias_survives_kill_9_and_starts_the_next_run(tmp_path: Path) -> None:
    """A device that learned its gyro bias keeps it across an abrupt restart of the aligner (saved
    every ``--gyro-bias-save-s``): its first AttitudeBatch afterwards carries the bias, widened to
    the run-to-run repeatability; a device the store does not know starts from zero; a remembered
    bias alone does not make a device known."""
    svc = ServiceProcess(tmp_path, extra=["--gyro-bias-save-s", "0.3"]).start()
    session = zenoh.open(client_config(svc.endpoint))
    phone = simulated_phone(3, 100.0)
    assert np.degrees(np.abs(phone.gyro_bias_rad_s)).max() > 0.5  # a bias a cold start cannot have learned in 0.1 s
    svc2: ServiceProcess | None = None  # the restarted aligner, stopped in finally (an assertion after its start left it running)
    try:
        _ready(session)
        _stream(session, "steady", simulate(phone, 6.0, "static", seed=31))
        state = wait_for(lambda: (st := get_replies(session, "imu/steady/state")[0][2]).get("samples") == 600 and st, 10, what="600 samples")
        assert np.degrees(np.abs(np.array(state["gyro_bias"]) - phone.gyro_bias_rad_s)).max() < 0.05 and np.degrees(max(state["gyro_bias_sigma"])) < 0.25
        time.sleep(1.0)  # past at least one save
        svc.kill9()
        session.close()
        svc2 = ServiceProcess(tmp_path, store=svc.store).start()
        session = zenoh.open(client_config(svc2.endpoint))
        _ready(session)
        assert {k for k, ok, _ in get_replies(session, "imu/*/state") if ok} == set()
        att = Collector(session, "imu/*/attitude")
        later = simulate(phone, 0.1, "static", seed=32, t0_s=50.0)
        for name in ("steady", "stranger"):
            _stream(session, name, later)
        wait_for(lambda: att.rows("imu/steady/attitude") == 10 and att.rows("imu/stranger/attitude") == 10, 10, what="both first batches")
        first = att.messages["imu/steady/attitude"][0]
        assert np.degrees(np.abs(np.array(first["gyro_bias"]) - phone.gyro_bias_rad_s)).max() < 0.05, first["gyro_bias"]
        assert 0.45 < np.degrees(min(first["gyro_bias_sigma"])) and np.degrees(max(first["gyro_bias_sigma"])) < 0.6
        stranger = att.messages["imu/stranger/attitude"][0]
        assert np.degrees(np.abs(stranger["gyro_bias"])).max() < 0.05 and np.degrees(min(stranger["gyro_bias_sigma"])) > 0.6
        att.close()
    finally:
        session.close()
        if svc2 is not None:
            svc2.stop()
        svc.stop()


def test_overload_drops_oldest_whole_batches_counts_them_and_recovers(tmp_path: Path) -> None:
    """A queue of 4 batches flooded with 4096-sample batches: the oldest queued batches are dropped
    whole (every published AttitudeBatch has all 4096 rows), counted in the status, reported as
    one aggregated ``overloaded`` diagnostic per second; then the backlog drains to zero and a
    later batch is processed normally."""
    svc = ServiceProcess(tmp_path, extra=["--queue-batches", "4"]).start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        att = Collector(session, "imu/flood/attitude")
        diags = Collector(session, "imu/flood/diagnostics")
        rec = simulate(simulated_phone(3, 200.0), 4096 * 60 / 200.0, "static", seed=4)
        # encoded first, so that the puts come back to back, far faster than 4096-sample batches
        # are processed
        payloads = [encode(msg) for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 4096)]
        for payload in payloads:
            session.put("imu/flood/raw", payload, encoding=ENC, congestion_control=BLOCK)
        n = len(payloads)

        def settled() -> dict[str, Any] | None:
            st = get_replies(session, "aligner/test/status")[0][2]
            return st if st["batches_in"] + st["batches_dropped"] == n and st["queue_batches"] == 0 else None

        status = wait_for(settled, 120, what="every batch either processed or dropped, backlog zero")
        assert status["batches_dropped"] > 0
        wait_for(lambda: att.rows("imu/flood/attitude") == 4096 * status["batches_in"], 30, what="every accepted batch published")
        assert all(len(m["t"]) == 4096 for m in att.messages["imu/flood/attitude"])
        # the drop diagnostics are aggregated: far fewer messages than drops, with the counts adding up
        session.put("imu/flood/raw", encode(next(raw_batches(rec.t_s[-1:] + 1.0, rec.acc_m_s2[-1:], rec.gyr_rad_s[-1:], None, 1, n))), encoding=ENC)
        wait_for(lambda: att.rows("imu/flood/attitude") == 4096 * status["batches_in"] + 1, 30, what="a normal batch after the flood")
        wait_for(lambda: sum(d.get("dropped", 0) for d in diags.messages.get("imu/flood/diagnostics", [])) == status["batches_dropped"], 10, what="drop counts reported")
        overloaded = [d for d in diags.messages["imu/flood/diagnostics"] if d["error"] == "overloaded"]
        assert 1 <= len(overloaded) <= status["batches_dropped"]
        if status["batches_dropped"] >= 10:
            assert len(overloaded) < status["batches_dropped"]
        att.close()
        diags.close()
    finally:
        session.close()
        svc.stop()


@contextlib.contextmanager
def _with_flooder(tmp_path: Path, extra: list[str]) -> Iterator[tuple[ServiceProcess, zenoh.Session, zenoh.Session, Collector, Collector]]:
    """An aligner (``extra`` options); a client session collecting every attitude and
    diagnostics message; and a second session, the flooder's."""
    svc = ServiceProcess(tmp_path, extra=extra).start()
    session = zenoh.open(client_config(svc.endpoint))
    flooder = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        att = Collector(session, "imu/*/attitude")
        diags = Collector(session, "imu/*/diagnostics")
        yield svc, session, flooder, att, diags
        att.close()
        diags.close()
    finally:
        flooder.close()
        session.close()
        svc.stop()


@contextlib.contextmanager
def _flooded(tmp_path: Path, key: str, payload: Callable[[int], bytes]) -> Iterator[tuple[zenoh.Session, Collector, Collector, Callable[[], None]]]:
    """``_with_flooder`` with a 200-batch queue, the flooder putting ``payload(i)`` on ``key``
    in a loop from the start until the ``stop`` it yields is called."""
    done = threading.Event()
    with _with_flooder(tmp_path, ["--queue-batches", "200"]) as (_, session, flooder, att, diags):

        def flood() -> None:
            pub = flooder.declare_publisher(key, congestion_control=BLOCK)
            i = 0
            while not done.is_set():
                pub.put(payload(i))
                i += 1

        th = threading.Thread(target=flood)

        def stop() -> None:
            done.set()
            th.join()

        th.start()
        try:
            yield session, att, diags, stop
        finally:
            stop()


def test_a_flooding_device_loses_its_own_batches_not_a_calm_ones(tmp_path: Path) -> None:
    """One device floods a 200-batch queue from its own session for as long as another sends
    100 batches at 100 Hz: every batch of the calm device is answered; the flooder's oldest
    batches are the ones dropped, reported to it as ``overloaded``. (With one FIFO shared by
    every device, the calm device lost 61 of its 100 batches here.)"""
    with _flooded(tmp_path, "imu/flood/raw", lambda i: _one_sample(i, i * 1e-4)) as (session, att, diags, stop):
        time.sleep(0.3)
        calm = session.declare_publisher("imu/calm/raw", congestion_control=BLOCK)
        for i in range(100):
            calm.put(_one_sample(i, i * 0.01))
            time.sleep(0.01)
        stop()
        wait_for(lambda: att.rows("imu/calm/attitude") == 100, 20, what="every calm batch answered")
        wait_for(lambda: get_replies(session, "aligner/test/status")[0][2]["queue_batches"] == 0, 30, what="the backlog gone")
        ((_, _, status),) = get_replies(session, "aligner/test/status")
        assert status["batches_dropped"] > 100  # it really was overloaded
        wait_for(lambda: any(d["error"] == "overloaded" for d in diags.messages.get("imu/flood/diagnostics", [])), 10, what="the flooder told")
        assert "imu/calm/diagnostics" not in diags.messages


def test_a_device_flooding_refused_batches_from_its_first_on_does_not_crowd_out_a_new_device(tmp_path: Path) -> None:
    """A device whose every batch is refused (NaN) floods from its first batch on, so it never
    streams and its batches keep the newcomers' queue full; 20 devices that start after it
    still get every batch answered, in order, and none is told anything. (Before, the
    newcomers' queue full of the flooder's batches dropped a new device's first batch at once,
    as if a client were inventing a name per batch.)"""
    bad = bytes(msgpack.packb({"v": 1, "seq": 1, "t": [0.0], "acc": [[float("nan"), 0.0, 9.81]], "gyr": [[0.0, 0.0, 0.0]]}))
    with _flooded(tmp_path, "imu/refused/raw", lambda i: bad) as (session, att, diags, stop):
        wait_for(lambda: get_replies(session, "aligner/test/status")[0][2]["batches_dropped"] > 1000, 20, what="the newcomers' queue overflowing")
        # 20 devices start during the flood, one after the other, and send 10 batches each
        late = [session.declare_publisher(f"imu/late{d}/raw", congestion_control=BLOCK) for d in range(20)]
        for i in range(10):
            for pub in late:
                pub.put(_one_sample(i, i * 0.01))
                time.sleep(0.002)
        stop()
        keys = [f"imu/late{d}/attitude" for d in range(20)]
        wait_for(lambda: all(att.rows(k) == 10 for k in keys), 20, what="every batch of the devices that started later answered")
        assert all([m["seq"] for m in att.messages[k]] == list(range(10)) for k in keys)
        assert not [k for k in diags.messages if k.startswith("imu/late")]
        assert any(d["error"] == "non_finite" for d in diags.messages.get("imu/refused/diagnostics", []))


def test_a_client_inventing_a_device_name_per_batch_neither_stalls_a_calm_device_nor_grows_past_the_cap(tmp_path: Path) -> None:
    """``--max-devices 50``: a flooder puts one batch under a new name each, 3,000 names as fast
    as it can, while a calm device streams. Every calm batch is answered in order; the aligner
    holds at most 50 devices, and every name it took got its one AttitudeBatch (published before
    the name had a publisher of its own); the others were refused or dropped, counted, and a few
    were told ``overloaded``. Once the flooder's names have been silent for 10 s, a new device
    is taken in their place. (Before, every name became a device, 85,000 in 5 s and 150 MB, and
    the calm devices' batches waited behind them: 730 of 790 lost, ``benchmarks/floods.py``.)
    At the cap, 1,000 DeviceInfos under new names make no device and are all counted dropped."""
    done = threading.Event()
    names = 3000
    with _with_flooder(tmp_path, ["--max-devices", "50"]) as (svc, session, flooder, att, diags):

        def flood() -> None:
            for i in range(names):
                flooder.put(f"imu/new{i}/raw", _one_sample(1, 1.0), congestion_control=BLOCK)
            done.set()

        calm = session.declare_publisher("imu/calm/raw", congestion_control=BLOCK)
        calm.put(_one_sample(1, 0.0))
        wait_for(lambda: att.rows("imu/calm/attitude") == 1, 10, what="the calm device streaming")
        th = threading.Thread(target=flood)
        th.start()
        seq = 1
        while not done.is_set() or seq < 50:
            seq += 1
            calm.put(_one_sample(seq, seq * 0.01))
            time.sleep(0.01)
        th.join()
        wait_for(lambda: att.rows("imu/calm/attitude") == seq, 20, what="every calm batch answered")
        assert [m["seq"] for m in att.messages["imu/calm/attitude"]] == list(range(1, seq + 1))
        wait_for(lambda: get_replies(session, "aligner/test/status")[0][2]["queue_batches"] == 0, 30, what="the backlog gone")
        ((_, _, status),) = get_replies(session, "aligner/test/status")
        taken = status["batches_in"] - seq  # the flooder's names made devices of
        assert status["devices"] <= 50 and 1 <= taken <= 49 and status["devices"] == taken + 1
        assert status["devices_refused"] > 0 and taken + status["batches_dropped"] == names
        wait_for(lambda: sum(k.startswith("imu/new") for k in att.messages) == taken, 10, what="each name taken answered")
        assert all(len(msgs) == 1 for k, msgs in att.messages.items() if k.startswith("imu/new"))
        told = [d for k, ds in diags.messages.items() for d in ds if k.startswith("imu/new")]
        assert told and all(d["error"] == "overloaded" for d in told) and len(told) < names // 10
        assert any("max_devices" in d["message"] for d in told)
        assert "imu/calm/diagnostics" not in diags.messages
        # at the cap, a DeviceInfo under a new name makes no device either: each is dropped, counted
        info = encode(device_info(simulated_phone(0, 100.0)))
        for i in range(1000):
            flooder.put(f"imu/newinfo{i}/info", info, encoding=ENC, congestion_control=BLOCK)

        def infos_counted() -> dict[str, Any] | None:
            st = get_replies(session, "aligner/test/status")[0][2]
            return st if st["infos_dropped"] - status["infos_dropped"] == 1000 else None

        after = wait_for(infos_counted, 10, what="every new name's DeviceInfo dropped and counted")
        assert after["devices"] == status["devices"]

        # at the cap, a new device waits until the names have been silent for 10 s
        def late_told() -> bool:  # a few refusals a second are told, in all: it may take a retry
            session.put("imu/late/raw", _one_sample(1, 1.0), encoding=ENC, congestion_control=BLOCK)
            return any(d["error"] == "overloaded" for d in diags.messages.get("imu/late/diagnostics", []))

        wait_for(late_told, 5, interval_s=0.3, what="the late device refused")
        hard_iron = {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0}
        ok, body = _command(session, "operated", hard_iron)  # a command would make a device too
        assert not ok and body["error"] == "overloaded" and "max_devices" in body["message"]
        ok, body = _command(session, "calm", hard_iron)  # a device it holds is served as ever
        assert ok and body["revision"] == 1

        calm_seq = [seq]

        def late_taken() -> bool:
            calm_seq[0] += 1
            calm.put(_one_sample(calm_seq[0], calm_seq[0] * 0.01))  # streaming, the calm device keeps its place
            session.put("imu/late/raw", _one_sample(1, 1.0), encoding=ENC, congestion_control=BLOCK)
            return att.rows("imu/late/attitude") >= 1

        wait_for(late_taken, 20, interval_s=0.5, what="a new device taken once the names fell silent")
        wait_for(lambda: att.rows("imu/calm/attitude") == calm_seq[0], 10, what="the calm device's later batches")
        ((_, _, status),) = get_replies(session, "aligner/test/status")
        assert status["devices"] <= 50 and "forgot" in svc.output()
        assert "Traceback" not in svc.output()


def test_lines_about_single_devices_are_at_most_a_hundred_a_minute_and_the_rest_summed_up(caplog: pytest.LogCaptureFixture) -> None:
    """A fleet starting, a pool handing devices over, or a client inventing a name per batch
    once wrote an INFO line per device (thousands a second in the last case): at most
    ``per_min`` a minute are written, and the next minute's first line says how many were not."""
    budget = _LogBudget(3)
    with caplog.at_level(logging.INFO, logger="imu_aligner"):
        for i in range(10):
            budget.info("new device %s", f"d{i}")
        budget.since -= 61.0  # a minute on
        budget.info("new device %s", "d10")
    assert [r.getMessage() for r in caplog.records] == [
        "new device d0",
        "new device d1",
        "new device d2",
        "7 lines about single devices not written in the last 61 s (at most 3 a minute)",
        "new device d10",
    ]


def test_sigterm_landing_on_another_thread_still_stops_the_aligner(tmp_path: Path) -> None:
    """The kernel may hand SIGTERM to any of zenoh's threads, and Python runs the handler in the
    main thread only when it next runs Python code: ``AlignerService.wait`` must wake up by
    itself. Here the signal is sent to a non-main thread on purpose (``pthread_kill``); an
    untimed wait never returned."""
    port = free_port()
    script = f"""
import signal, sys, threading, time
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from service.bus import AlignerService
from service.settings import ServiceSettings
svc = AlignerService(ServiceSettings(listen=["tcp/127.0.0.1:{port}"], store={str(tmp_path / "c.sqlite3")!r}, instance="sig"))
signal.signal(signal.SIGTERM, lambda *_: svc.request_stop())
svc.start()
def poke():
    time.sleep(0.5)
    signal.pthread_kill(threading.get_ident(), signal.SIGTERM)  # delivered to this thread, not main
    time.sleep(30)
threading.Thread(target=poke, daemon=True).start()
svc.wait()
svc.stop()
print("stopped", flush=True)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert "stopped" in proc.stdout


def test_a_signal_during_the_handling_of_another_never_deadlocks(tmp_path: Path) -> None:
    """Python runs a signal handler between two bytecodes of the main thread, also while that
    thread holds a lock. Here a second signal is raised at every line that the stop request and
    the wait run (``sys.settrace``, up to 200), for the aligner's ``request_stop`` / ``wait`` and
    for the client commands' flag: both must return. A ``threading.Event`` deadlocked here (its
    ``set``, called by the nested handler, waits for the lock the outer ``set`` holds), as
    ``timeout 150 imu-aligner serve`` did on a forwarded SIGINT."""
    script = f"""
import signal, sys
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from service.bus import AlignerService
from service.cli import _stop_on_signals
from service.settings import ServiceSettings
raised = [0]
def tracer(frame, event, arg):
    if event == "line" and raised[0] < 200 and frame.f_code.co_filename.endswith(("threading.py", "stop.py", "bus.py")):
        raised[0] += 1
        signal.raise_signal(signal.SIGTERM)
    return tracer
svc = AlignerService(ServiceSettings(listen=["tcp/127.0.0.1:{free_port()}"], store={str(tmp_path / "c.sqlite3")!r}, instance="nest"))
signal.signal(signal.SIGTERM, lambda *_: svc.request_stop())
sys.settrace(tracer)
signal.raise_signal(signal.SIGTERM)
svc.wait()
sys.settrace(None)
print("aligner stopped after", raised[0], flush=True)
stop = _stop_on_signals()
raised[0] = 0
sys.settrace(tracer)
signal.raise_signal(signal.SIGTERM)
assert stop.wait(5.0)
sys.settrace(None)
print("client stopped after", raised[0], flush=True)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    counts = [int(line.rsplit(" ", 1)[1]) for line in proc.stdout.splitlines() if " stopped after " in line]
    assert len(counts) == 2 and min(counts) >= 2, proc.stdout  # signals did land inside the stop handling


def test_a_silent_device_is_forgotten_and_comes_back_with_its_settings(tmp_path: Path) -> None:
    """``--forget-after-s 1``: devices silent for a second leave the service (status ``devices``,
    state unknown_device), but the next batch of one finds its DeviceInfo (the ``paper``
    estimator it asked for) and its calibration (revision and offset) again, without sending
    either anew; its counters begin again."""
    svc = ServiceProcess(tmp_path, extra=["--forget-after-s", "1"]).start()
    session = zenoh.open(client_config(svc.endpoint))
    try:
        _ready(session)
        att = Collector(session, "imu/*/attitude")
        rec = simulate(simulated_phone(0, 100.0), 2.0, "wave", seed=4)
        session.put("imu/roamer/info", encode({**device_info(simulated_phone(0, 100.0)), "filter": "paper"}), encoding=ENC)
        ok, body = _command(session, "roamer", {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0})
        assert ok and body["revision"] == 1
        msgs = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10))
        for msg in msgs[:10]:
            session.put("imu/roamer/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
        session.put("imu/passerby/raw", encode(msgs[0]), encoding=ENC, congestion_control=BLOCK)
        wait_for(lambda: att.rows("imu/roamer/attitude") == 100 and att.rows("imu/passerby/attitude") == 10, 10, what="both devices' rows")
        assert att.messages["imu/roamer/attitude"][-1]["filter"] == "paper"
        wait_for(lambda: get_replies(session, "aligner/test/status")[0][2]["devices"] == 0, 10, what="both devices forgotten")
        assert "forgot" in svc.output()
        ((_, ok, err),) = get_replies(session, "imu/passerby/state")
        assert not ok and err["error"] == "unknown_device"
        ((_, ok, cal),) = get_replies(session, "imu/roamer/calibration")
        assert ok and cal["revision"] == 1 and cal["hard_iron_uT"] == [1.0, 2.0, 3.0]
        for msg in msgs[10:]:
            session.put("imu/roamer/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
        wait_for(lambda: att.rows("imu/roamer/attitude") == 200, 10, what="the returning device's rows")
        back = att.messages["imu/roamer/attitude"][10:]
        assert all(m["filter"] == "paper" and m["flags"]["mag_calibrated"] for m in back)
        ((_, ok, state),) = get_replies(session, "imu/roamer/state")
        assert ok and state["batches"] == 10 and state["filter"] == "paper"
        assert "Traceback" not in svc.output()
        att.close()
    finally:
        session.close()
        svc.stop()


@dataclass
class _Pair:
    a: ServiceProcess
    b: ServiceProcess  # a test that restarts the second puts the new one here
    session: zenoh.Session  # a client of the first
    store: Path  # the file both use


@contextlib.contextmanager
def _two_aligners(tmp_path: Path, a_extra: list[str], b_extra: list[str], behind: str | None = None) -> Iterator[_Pair]:
    """Two aligners on one bus sharing one store file, and a client session; closed and
    stopped at the end. Without ``behind`` the second is a router connected to the first, and
    the client's session is on the first; with it (a router's endpoint, zenohd) both are
    clients of that router (deploy/zenoh-client.json5), and so is the client."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shared = tmp_path / "shared.sqlite3"
    a = ServiceProcess(tmp_path / "a", store=shared, extra=a_extra, behind=behind).start()
    pair = None
    try:
        b_connect = [] if behind is not None else ["--connect", a.endpoint]
        b = ServiceProcess(tmp_path / "b", store=shared, extra=[*b_extra, *b_connect], behind=behind).start()
        pair = _Pair(a, b, zenoh.open(client_config(a.endpoint)), shared)
        yield pair
    finally:
        if pair is not None:
            pair.session.close()
            pair.b.stop()
        a.stop()


# how two pool members meet: the second a router connected to the first, or both clients of a
# real zenohd (deploy/zenoh-client.json5; skipped, saying why, without zenohd)
TOPOLOGIES = ["second routes through the first", "both behind zenohd"]


def _behind(topology: str, request: pytest.FixtureRequest) -> str | None:
    """The router endpoint ``_two_aligners`` puts both behind for ``topology`` (a zenohd the
    test owns), or None."""
    return str(request.getfixturevalue("zenohd").endpoint) if topology == TOPOLOGIES[1] else None


POOL_OF_TWO = ["test", "test-b"]


def _pool_of_two(session: zenoh.Session) -> Callable[[str], list[str] | None]:
    """Wait until both ``--shard auto`` members of ``_two_aligners`` list each other; returns
    ``pool_of``: an instance's pool as its status says (None: no reply)."""

    def pool_of(instance: str) -> list[str] | None:
        replies = get_replies(session, f"aligner/{instance}/status", timeout_s=1.0)
        return replies[0][2].get("pool") if replies else None

    _ready(session)
    wait_for(lambda: pool_of("test") == POOL_OF_TWO and pool_of("test-b") == POOL_OF_TWO, 10, what="a pool of two")
    return pool_of


def test_two_shards_serve_each_device_exactly_once(tmp_path: Path) -> None:
    """Two instances on one bus, ``--shard 0/2`` and ``--shard 1/2`` (the second a router
    connected to the first) sharing one store file: every device's batches are answered by one
    of them, once; state and calibration queries get one reply per device; each instance
    reports its share; the calibrations each stored are both in the file."""
    from service.bus import shard_of
    from service.store import CalibrationStore

    with _two_aligners(tmp_path, ["--shard", "0/2"], ["--shard", "1/2", "--instance", "test-b"]) as pair:
        a, b, session, shared = pair.a, pair.b, pair.session, pair.store
        _ready(session)
        wait_for(lambda: get_replies(session, "aligner/test-b/status", timeout_s=1.0), 10, what="the second shard's status")
        names = [f"phone{i}" for i in range(8)]
        owners = {n: shard_of(n, 2) for n in names}
        assert set(owners.values()) == {0, 1}  # both shards have devices
        att = Collector(session, "imu/*/attitude")
        rec = simulate(simulated_phone(1, 100.0), 1.0, "wave", seed=6)
        for name in names:
            _stream(session, name, rec)
        for name in names:
            wait_for(lambda k=f"imu/{name}/attitude": att.rows(k) >= 100, 15, what=f"{name}'s rows")  # type: ignore[misc]
        time.sleep(0.5)  # a second answer would have come by now
        assert all(att.rows(f"imu/{n}/attitude") == 100 for n in names)
        states = get_replies(session, "imu/*/state")
        assert sorted(k for k, ok, _ in states if ok) == sorted(f"imu/{n}/state" for n in names)
        for instance, index in (("test", 0), ("test-b", 1)):
            ((_, _, status),) = get_replies(session, f"aligner/{instance}/status")
            assert status["shard"] == [index, 2] and status["devices"] == sum(v == index for v in owners.values())
        targets = [next(n for n in names if owners[n] == k) for k in (0, 1)]
        for target in targets:
            ok, body = _command(session, target, {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0})
            assert ok and body["revision"] == 1
            ((_, ok, cal),) = get_replies(session, f"imu/{target}/calibration")
            assert ok and cal["revision"] == 1
        stranger = next(f"nobody{i}" for i in range(100) if shard_of(f"nobody{i}", 2) == 0)
        ((_, ok, err),) = get_replies(session, f"imu/{stranger}/state")
        assert not ok and err["error"] == "unknown_device"
        assert "Traceback" not in a.output() + b.output()
        att.close()
    store = CalibrationStore(shared)
    assert sorted(store.load_latest()) == sorted(targets)
    store.close()


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_an_auto_pool_takes_over_a_failed_members_devices_and_gives_them_back(topology: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """Two ``--shard auto`` instances (the second a router connected to the first, or both
    clients of a real zenohd, as deploy/zenoh-client.json5 has it) and one store file: every device is answered once, by its rendezvous owner. The second is killed
    (SIGKILL): the first takes its devices over, with the calibration stored through the second
    and the DeviceInfo sent before the kill (estimator ``paper``), and answers their queries.
    The second comes back: it gets its devices back, and still every batch is answered once;
    stopped cleanly in the middle of a stream, it hands them over without losing a batch."""
    from service.bus import pool_owner

    with _two_aligners(tmp_path, ["--shard", "auto"], ["--shard", "auto", "--instance", "test-b"], _behind(topology, request)) as pair:
        a, b, session = pair.a, pair.b, pair.session

        pool_of = _pool_of_two(session)
        names = [f"phone{i}" for i in range(8)]
        owners = {n: pool_owner(n, tuple(POOL_OF_TWO)) for n in names}
        assert set(owners.values()) == set(POOL_OF_TWO)  # both members have devices
        target = next(n for n in names if owners[n] == "test-b")
        session.put(f"imu/{target}/info", encode({**device_info(simulated_phone(0, 100.0)), "filter": "paper"}), encoding=ENC)
        ok, body = _command(session, target, {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0})
        assert ok and body["revision"] == 1
        rec = simulate(simulated_phone(1, 100.0), 3.0, "wave", seed=7)
        batches = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10, 0))
        att = Collector(session, "imu/*/attitude")

        def send(part: int) -> None:  # one second of every device: batches part*10 .. part*10+9
            for name in names:
                for msg in batches[10 * part : 10 * part + 10]:
                    session.put(f"imu/{name}/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)

        def settled(rows: int) -> None:
            for name in names:
                wait_for(lambda k=f"imu/{name}/attitude": att.rows(k) >= rows, 15, what=f"{name}'s {rows} rows")  # type: ignore[misc]
            time.sleep(0.5)  # a second answer would have come by now
            assert {n: att.rows(f"imu/{n}/attitude") for n in names} == dict.fromkeys(names, rows)

        send(0)
        settled(100)
        assert all(m["filter"] == "paper" and m["flags"]["mag_calibrated"] for m in att.messages[f"imu/{target}/attitude"])
        b.kill9()
        b.stop()  # (closes its log)
        wait_for(lambda: pool_of("test") == ["test"], 20, what="the pool without the killed member")
        send(1)
        settled(200)
        taken = att.messages[f"imu/{target}/attitude"][10:]
        assert all(m["filter"] == "paper" and m["flags"]["mag_calibrated"] for m in taken)  # its DeviceInfo and calibration
        states = get_replies(session, "imu/*/state")
        assert sorted(k for k, ok, _ in states if ok) == sorted(f"imu/{n}/state" for n in names)
        ((_, ok, cal),) = get_replies(session, f"imu/{target}/calibration")
        assert ok and cal["revision"] == 1 and cal["hard_iron_uT"] == [1.0, 2.0, 3.0]
        b = pair.b = b.again().start()
        wait_for(lambda: pool_of("test") == POOL_OF_TWO and pool_of("test-b") == POOL_OF_TWO, 10, what="the pool of two again")
        # the returning member loaded its devices' calibrations at start; the other let them go
        cals = [body for key, ok, body in get_replies(session, "imu/*/calibration") if ok and key == f"imu/{target}/calibration"]
        assert [c["revision"] for c in cals] == [1]
        send(2)
        settled(300)
        ((_, _, status),) = get_replies(session, "aligner/test-b/status")
        assert status["shard"] == [1, 2] and status["devices"] == sum(v == "test-b" for v in owners.values())
        # a clean stop (SIGTERM) in the middle of a paced stream hands over without a gap
        stopper = threading.Timer(0.3, b.stop)
        stopper.start()
        t_end = float(batches[29]["t"][-1])
        for seq in range(30, 1030):  # a round of one-sample batches every millisecond or so
            msg = encode({"v": 1, "seq": seq, "t": [t_end + (seq - 29) * 0.001], "acc": [[0.0, 0.0, 9.81]], "gyr": [[0.0, 0.0, 0.0]], "mag": [None]})
            for name in names:
                session.put(f"imu/{name}/raw", msg, encoding=ENC, congestion_control=BLOCK)
            time.sleep(0.001)
        stopper.join()
        wait_for(lambda: all({m["seq"] for m in att.messages[f"imu/{n}/attitude"]} == set(range(1030)) for n in names), 15, what="every batch of the handover answered")
        assert "Traceback" not in a.output() + b.output()
        att.close()


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_a_device_moved_between_pool_members_goes_on_where_it_was(topology: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """A rolling restart of a two-member ``--shard auto`` pool (either topology) in the middle of a paced
    stream: the member that owns ``mover`` stops cleanly (SIGTERM), then comes back, so the
    device moves there and back. It is never re-aligned: it stays ``aligned`` through the stop
    and never says ``initializing`` again, every batch is answered exactly once, and each one's
    attitude, covariance and bias equal those of ``twin`` (the same batches and calibration on
    the member that stays), bit for bit, and the calibration being collected for it has every
    magnetometer sample of the stream. Before handovers the moved filter started afresh
    (``initializing`` again, ``benchmarks/failover.py``: aligned again after 0.7 s)."""
    from service.bus import pool_owner

    with _two_aligners(tmp_path, ["--shard", "auto"], ["--shard", "auto", "--instance", "test-b"], _behind(topology, request)) as pair:
        a, session = pair.a, pair.session

        pool_of = _pool_of_two(session)
        names = [f"dev{i}" for i in range(40)]
        movers = [n for n in names if pool_owner(n, tuple(POOL_OF_TWO)) == "test-b"][:12]  # more than one pass resumes (bus._HELD_PER_PASS)
        mover = movers[0]
        twin = next(n for n in names if pool_owner(n, tuple(POOL_OF_TWO)) == "test")
        phone = simulated_phone(3, 100.0)
        for name in (*movers, twin):
            session.put(f"imu/{name}/info", encode({**device_info(phone), "filter": "mekf"}), encoding=ENC)
            ok, body = _command(session, name, {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": phone.hard_iron_uT.tolist(), "field_uT": 50.0})
            assert ok and body["revision"] == 1
        ok, body = _command(session, mover, {"v": 1, "action": "start"})  # a calibration collected through both moves
        assert ok and body["status"] == "collecting"
        rec = simulate(phone, 14.0, "yaw_step", seed=11)  # still, aligned after ≈1.3 s; a turn from 7.5 s
        batches = [encode(m) for m in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 5, 0)]
        att = Collector(session, "imu/*/attitude")
        moves: list[float] = []

        def restart_b() -> None:
            pair.b.stop()
            moves.append(time.monotonic())
            pair.b = pair.b.again().start()
            moves.append(time.monotonic())

        mover_at = {"start": time.monotonic()}
        roller = threading.Timer(4.0, restart_b)  # stop at 4 s (the mover is aligned by then), back a few s later
        roller.start()
        answers: list[list[tuple[str, bool, dict[str, Any]]]] = []
        streaming = threading.Event()
        streaming.set()

        def ask_state() -> None:  # the mover's state, as INS software polls it, from 3.5 s to the end
            time.sleep(3.5)
            while streaming.is_set():
                answers.append(get_replies(session, f"imu/{mover}/state", timeout_s=5.0))
                time.sleep(0.02)

        asker = threading.Thread(target=ask_state)
        asker.start()
        for i, msg in enumerate(batches):  # 20 batches of 5 samples per second, in real time
            for name in (*movers, twin):
                session.put(f"imu/{name}/raw", msg, encoding=ENC, congestion_control=BLOCK)
            time.sleep(max(0.0, mover_at["start"] + (i + 1) * 0.05 - time.monotonic()))
        streaming.clear()
        asker.join()
        roller.join()
        # every state query through both moves answered by the owner of the moment, as the
        # attitude stream says (once: unknown_device, or a fresh initializing state beside the
        # other member's aligned one)
        assert len(answers) > 100
        odd = [a for a in answers if not a or any(not ok or body["status"] == "initializing" for _, ok, body in a)]
        assert odd == [], f"{len(odd)} of {len(answers)} state queries: {[[(ok, b.get('error'), b.get('status'), b.get('t')) for _, ok, b in a] for a in odd[:5]]}"
        assert len(moves) == 2 and moves[1] < time.monotonic() - 2.0, "the member came back well before the stream ended"
        wait_for(lambda: pool_of("test-b") == POOL_OF_TWO, 10, what="the member back in the pool")
        key_m, key_t = f"imu/{mover}/attitude", f"imu/{twin}/attitude"
        try:
            wait_for(lambda: all(att.rows(f"imu/{n}/attitude") >= 5 * len(batches) for n in (*movers, twin)), 15, what="every batch answered")
        except AssertionError:
            pass  # which are missing is said below
        time.sleep(0.5)  # a second answer would have come by now
        got_m, got_t = att.messages[key_m], att.messages[key_t]
        published = {m["t"][-1]: m["status"] for m in got_m}
        assert all(body["status"] == published[body["t"]] for a in answers for _, _, body in a)
        seqs = sorted(m["seq"] for m in got_m)
        missing = sorted(set(range(len(batches))) - set(seqs))
        assert seqs == list(range(len(batches))), f"missing {missing}, twice {sorted({q for q in seqs if seqs.count(q) > 1})}\n{a.output()[-3000:]}\n{pair.b.output()[-3000:]}"  # each once
        by_seq = {m["seq"]: m for m in got_t}
        first_aligned = next(m["seq"] for m in sorted(got_m, key=lambda m: m["seq"]) if m["status"] == "aligned")
        assert first_aligned < 60  # within 3 s, before the first move (at 4 s, seq 80)
        assert all(m["status"] == "aligned" for m in got_m if first_aligned <= m["seq"] < 140)  # through the stop
        assert all(m["status"] != "initializing" for m in got_m if m["seq"] >= first_aligned)  # never restarted
        for other in movers[1:]:  # every device moved goes on: each batch answered once, never restarted
            got_o = att.messages[f"imu/{other}/attitude"]
            assert sorted(m["seq"] for m in got_o) == list(range(len(batches))), other
            assert [m["status"] for m in sorted(got_o, key=lambda m: m["seq"])] == [m["status"] for m in sorted(got_m, key=lambda m: m["seq"])], other
        for m in got_m:
            twin_m = by_seq[m["seq"]]
            assert (m["q"], m["cov"], m["gyro_bias"], m["status"], m["flags"]) == (twin_m["q"], twin_m["cov"], twin_m["gyro_bias"], twin_m["status"], twin_m["flags"]), m["seq"]
        mag_samples = int(np.isfinite(rec.mag_uT[: 5 * len(batches), 0]).sum())
        collected = wait_for(
            lambda: (r := get_replies(session, f"imu/{mover}/calibration")[0][2]).get("collecting", {}).get("samples") == mag_samples and r, 5, what="every magnetometer sample collected"
        )
        assert collected["status"] == "collecting"
        ((_, _, status_a),) = get_replies(session, "aligner/test/status")
        ((_, _, status_b),) = get_replies(session, "aligner/test-b/status")
        assert status_a["handovers"] == {"given": 12, "resumed": 12, "afresh": 0}  # took them at the stop, gave them back
        assert status_b["handovers"] == {"given": 0, "resumed": 12, "afresh": 0}  # the member that came back
        assert f"device {mover}: goes on from test-b's state" in a.output()  # the stop
        assert f"device {mover}: goes on from test's state" in pair.b.output()  # the return
        assert "Traceback" not in a.output() + pair.b.output()
        att.close()


def test_a_device_name_outside_the_protocol_is_refused_also_while_a_member_joins(tmp_path: Path) -> None:
    """Batches on ``imu/{name}/raw`` with a name outside ``[A-Za-z0-9_.-]{1,64}`` (65 characters,
    a character outside the set) are rejected (logged: there is no valid diagnostics key to
    report on) and answered by no attitude, also by a ``--shard auto`` member during its first
    1.5 s in the pool, when it holds the devices it gains for their handed-over states (a held
    invalid name was once made a device after the wait)."""
    from service.bus import pool_owner

    bad_names = ["a" * 65, "ph\u00f6ne", "ph@ne"]
    batch = msgpack.packb({"v": 1, "seq": 0, "t": [1.0], "acc": [[0.0, 0.0, 9.8]], "gyr": [[0.0, 0.0, 0.0]]})
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shared = tmp_path / "shared.sqlite3"
    a = ServiceProcess(tmp_path / "a", store=shared, extra=["--shard", "auto"]).start()
    session = zenoh.open(client_config(a.endpoint))
    b = None
    try:
        _ready(session)
        att = Collector(session, "imu/*/attitude")
        b = ServiceProcess(tmp_path / "b", store=shared, extra=["--shard", "auto", "--instance", "test-b", "--connect", a.endpoint])
        b.start()  # returns once it has joined: its join window is open for 1.5 s
        for name in [*bad_names, "good"]:
            session.put(f"imu/{name}/raw", batch, encoding=ENC)
        assert "test-b" in {pool_owner(n, tuple(POOL_OF_TWO)) for n in bad_names}  # one at least goes to the member that just joined
        joined = b
        wait_for(lambda: all(f"device name {n!r} must match" in a.output() + joined.output() for n in bad_names), 10, what="each bad name rejected")
        wait_for(lambda: att.rows("imu/good/attitude") == 1, 10, what="the good device answered")
        time.sleep(2.0)  # past the join window: nothing held comes out as a device
        assert sorted(att.messages) == ["imu/good/attitude"]
        assert "Traceback" not in a.output() + b.output()
        att.close()
    finally:
        session.close()
        if b is not None:
            b.stop()
        a.stop()


def test_a_second_auto_pool_member_of_the_same_name_is_refused(tmp_path: Path) -> None:
    """Two members of one name would both serve the same devices: the second waits for the
    first to leave (a killed predecessor whose links have not closed yet) and, when it stays,
    exits with a one-line error and status 2."""
    (tmp_path / "a").mkdir()
    a = ServiceProcess(tmp_path / "a", extra=["--shard", "auto"]).start()
    try:
        listen = f"tcp/127.0.0.1:{free_port()}"
        cmd = [sys.executable, "-m", "service.cli", "serve", "--listen", listen, "--connect", a.endpoint, "--store", str(tmp_path / "b.sqlite3"), "--instance", "test", "--shard", "auto"]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert done.returncode == 2
        assert "another aligner named 'test' is in the auto pool" in done.stderr and "Traceback" not in done.stderr
    finally:
        a.stop()


def test_an_auto_pool_member_warns_of_an_aligner_outside_the_pool(tmp_path: Path) -> None:
    """An unsharded aligner on the bus answers the pool's devices too: a member joining says so
    in its log, naming it and not the pool's other member."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "c").mkdir()
    a = ServiceProcess(tmp_path / "a").start()  # unsharded, instance "test"
    b = ServiceProcess(tmp_path / "b", extra=["--shard", "auto", "--instance", "pool-b", "--connect", a.endpoint]).start()
    c = ServiceProcess(tmp_path / "c", extra=["--shard", "auto", "--instance", "pool-c", "--connect", a.endpoint]).start()
    try:
        wait_for(lambda: "auto pool: 1 members" in b.output() and "auto pool: 2 members" in c.output(), 10, what="the members' start")
        assert "aligners on the bus outside the auto pool: test;" in b.output()
        assert "aligners on the bus outside the auto pool: test;" in c.output()  # not pool-b
    finally:
        c.stop()
        b.stop()
        a.stop()


def test_a_store_that_cannot_be_written_gets_an_error_reply_and_changes_nothing(tmp_path: Path) -> None:
    """Another process holds the store's write lock past the busy timeout: the calibration
    command is answered store_error (not left to time out), the device keeps no calibration,
    its stream goes on; once the lock is gone the same command stores revision 1."""
    import sqlite3

    svc = ServiceProcess(tmp_path).start()
    session = zenoh.open(client_config(svc.endpoint))
    other = sqlite3.connect(str(svc.store), isolation_level=None)
    try:
        _ready(session)
        att = Collector(session, "imu/*/attitude")
        cmd = {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0}
        other.execute("BEGIN EXCLUSIVE")
        ok, body = _command(session, "locked", cmd)
        assert not ok and body["error"] == "store_error" and "locked" in body["message"]
        other.execute("ROLLBACK")
        ((_, ok, cal),) = get_replies(session, "imu/locked/calibration")
        assert ok and cal["revision"] == 0 and cal["status"] == "none"
        rec = simulate(simulated_phone(0, 100.0), 1.0, "static", seed=8)
        _stream(session, "locked", rec)
        wait_for(lambda: att.rows("imu/locked/attitude") == 100, 10, what="the device's rows")
        ok, body = _command(session, "locked", cmd)
        assert ok and body["revision"] == 1
        assert "store could not be written" in svc.output() and "Traceback" not in svc.output()
        att.close()
    finally:
        other.close()
        session.close()
        svc.stop()


def test_aligners_that_answer_the_same_devices_say_so_and_shards_that_split_them_do_not(tmp_path: Path) -> None:
    """An unsharded aligner, then ``--shard 0/2`` and ``--shard 1/2`` on the same bus, then a
    second ``--shard 1/2``: every pair that answers some device twice is named in a warning by
    both of its instances (the later one at its start, the earlier one when the later comes);
    the two shards that split the devices between them say nothing of each other."""
    dirs = [tmp_path / n for n in ("a", "b", "c", "d")]
    for d in dirs:
        d.mkdir()
    a = ServiceProcess(dirs[0]).start()  # unsharded, instance "test"
    started = [a]
    try:
        for d, instance, shard in ((dirs[1], "shard-0", "0/2"), (dirs[2], "shard-1", "1/2"), (dirs[3], "shard-1b", "1/2")):
            started.append(ServiceProcess(d, extra=["--shard", shard, "--instance", instance, "--connect", a.endpoint]).start())
        a_, b, c, d_ = started

        def warned(svc: ServiceProcess, other: str) -> bool:
            return f"aligner {other!r} (" in svc.output()

        pairs = [(a_, "shard-0"), (a_, "shard-1"), (a_, "shard-1b"), (b, "test"), (c, "test"), (d_, "test"), (c, "shard-1b"), (d_, "shard-1")]
        wait_for(lambda: all(warned(svc, other) for svc, other in pairs), 10, what="every overlap named")
        time.sleep(1.0)  # a warning that should not come would have come by now
        assert not warned(b, "shard-1") and not warned(c, "shard-0") and not warned(b, "shard-1b") and not warned(d_, "shard-0")
        assert "aligner 'shard-1b' (--shard 1/2) is on this bus and answers devices this one (--shard 1/2) answers: each of them gets two" in c.output()
        assert "aligner 'test' (unsharded) is on this bus and answers devices this one (--shard 0/2) answers: each of them gets two" in b.output()
        assert "another aligner named" not in a_.output() + b.output()
    finally:
        for svc in reversed(started):
            svc.stop()


def test_a_second_aligner_of_the_same_name_is_warned_of(tmp_path: Path) -> None:
    """Two unsharded aligners named alike on one bus (the default name is the host's, so two on
    one host): the second says so at its start."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = ServiceProcess(tmp_path / "a").start()
    b = ServiceProcess(tmp_path / "b", extra=["--connect", a.endpoint]).start()
    try:
        assert "another aligner named 'test' is on this bus" in b.output()
    finally:
        b.stop()
        a.stop()


def test_a_sample_and_hold_magnetometer_over_the_bus_is_answered_as_its_nil_rows(service: ServiceProcess, client: zenoh.Session) -> None:
    """Through the aligner's compiled path: a device that repeats its last field in every row
    (held at 10 Hz in 100 Hz rows) gets, AttitudeBatch by AttitudeBatch, the same rows to the
    bit as its twin that sends nil rows; its state counts the same samples."""
    from dataclasses import replace

    from benchmarks.accuracy import held_mag

    _ready(client)
    phone = replace(simulated_phone(0, 100.0), mag_rate_hz=10.0)
    rec = simulate(phone, 10.0, "tumble", seed=4)
    held = held_mag(rec.mag_uT)
    att = Collector(client, "imu/*/attitude")
    for name, mag in (("nil-rows", rec.mag_uT), ("held-rows", held)):
        ok, _ = _command(client, name, {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": phone.hard_iron_uT.tolist(), "field_uT": 50.0})
        assert ok
        for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, mag, 10):
            client.put(f"imu/{name}/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/held-rows/attitude") == att.rows("imu/nil-rows/attitude") == len(rec.t_s), 20, what="both streams answered")
    msgs = att.messages
    for a, b in zip(msgs["imu/nil-rows/attitude"], msgs["imu/held-rows/attitude"], strict=True):
        assert a["seq"] == b["seq"] and a["q"] == b["q"] and a["cov"] == b["cov"] and a["flags"] == b["flags"]
    assert any(m["flags"]["mag_used"] for m in msgs["imu/held-rows/attitude"])
    att.close()


def test_a_calibration_set_while_a_device_streams_is_used_from_its_next_batch(service: ServiceProcess, client: zenoh.Session) -> None:
    """Over the bus: a phone streams its raw field for 10 s, a ``set`` command gives it its
    calibration, and it streams 20 s more. Every AttitudeBatch after the command uses the field
    and says the device is calibrated, and the heading is right within 1.5° RMS from 2 s after
    it. (Before, the disturbance detector judged the calibrated field against the raw one's
    strength and dip: the field went unused for 20 s, the heading 170° off meanwhile.)"""
    _ready(client)
    phone = simulated_phone(3, 100.0)
    rec = simulate(phone, 30.0, "wave", seed=6)
    att = Collector(client, "imu/calibrated-late/attitude")
    client.put("imu/calibrated-late/info", encode(device_info(phone)), encoding=ENC)
    msgs = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10))
    for msg in msgs[:100]:
        client.put("imu/calibrated-late/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/calibrated-late/attitude") == 1000, 20, what="the first 10 s answered")
    ok, body = _command(client, "calibrated-late", {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": phone.hard_iron_uT.tolist(), "field_uT": 50.0})
    assert ok, body
    for msg in msgs[100:]:
        client.put("imu/calibrated-late/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/calibrated-late/attitude") == len(rec.t_s), 20, what="the rest answered")
    after = sorted(att.messages["imu/calibrated-late/attitude"], key=lambda m: m["seq"])[100:]
    att.close()
    assert all(m["flags"]["mag_used"] and m["flags"]["mag_calibrated"] for m in after), [m["seq"] for m in after if not m["flags"]["mag_used"]]
    q = np.concatenate([np.asarray(m["q"]) for m in after])
    from service.core.rotations import heading_and_tilt, quat_conjugate, quat_multiply

    heading = np.degrees(heading_and_tilt(quat_multiply(q, quat_conjugate(rec.truth_q[1000:])))[0])[rec.t_s[1000:] >= 12.0]
    assert math.sqrt(np.mean(heading**2)) < 1.5, math.sqrt(np.mean(heading**2))


def test_an_automatic_calibration_is_stored_answered_and_used(service: ServiceProcess, client: zenoh.Session) -> None:
    """A phone with DeviceInfo ``auto_calibration`` streams its raw field while it tumbles: the
    aligner fits and stores a calibration on its own (source ``auto``), a calibration query
    answers it (before, it answered the snapshot from before the fit, status ``none``, until
    some command refreshed it), its history lists it, and the AttitudeBatches after it say the
    device is calibrated and use the field."""
    _ready(client)
    phone = simulated_phone(5, 100.0)
    rec = simulate(phone, 60.0, "tumble", seed=8)
    att = Collector(client, "imu/self-calibrating/attitude")
    client.put("imu/self-calibrating/info", encode({**device_info(phone), "auto_calibration": True}), encoding=ENC)
    for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10):
        client.put("imu/self-calibrating/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/self-calibrating/attitude") == len(rec.t_s), 20, what="the tumble answered")
    msgs = sorted(att.messages["imu/self-calibrating/attitude"], key=lambda m: m["seq"])
    att.close()
    ((_, ok, record),) = get_replies(client, "imu/self-calibrating/calibration?history=true")
    assert ok and record["status"] == "calibrated" and record["source"] == "auto", record
    CalibrationRecord.model_validate(record)
    assert np.max(np.abs(np.asarray(record["hard_iron_uT"]) - phone.hard_iron_uT)) < 1.0, (record["hard_iron_uT"], phone.hard_iron_uT)
    assert [h["source"] for h in record["history"]] == ["auto"] * len(record["history"]) and record["history"], record["history"]
    first = next(i for i, m in enumerate(msgs) if m["flags"]["mag_calibrated"])
    assert all(m["flags"]["mag_calibrated"] and m["flags"]["mag_used"] for m in msgs[first + 1 :]), [m["seq"] for m in msgs[first + 1 :] if not m["flags"]["mag_used"]]


def test_data_in_the_wrong_units_is_named_once_in_the_log(service: ServiceProcess, client: zenoh.Session) -> None:
    """A device that sends its calibrated field in gauss (0.5 for 50 µT) and its accelerometer
    in g (as iOS Core Motion reports it): no Earth field is that weak, so the field is flagged
    disturbed and never used, and the aligner says so in one log line (not one per batch), with
    the strength it read; and one line for the accelerometer, whose median magnitude is 1.0
    where gravity alone is 9.81 m/s²."""
    _ready(client)
    phone = simulated_phone(6, 100.0)
    rec = simulate(phone, 3.0, "wave", seed=9)
    gauss = (rec.mag_uT - phone.hard_iron_uT) / 100.0
    att = Collector(client, "imu/in-gauss/attitude")
    client.put("imu/in-gauss/info", encode(device_info(phone)), encoding=ENC)
    for msg in raw_batches(rec.t_s, rec.acc_m_s2 / 9.80665, rec.gyr_rad_s, gauss, 10):
        client.put("imu/in-gauss/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows("imu/in-gauss/attitude") == len(rec.t_s), 20, what="the stream answered")
    msgs = att.messages["imu/in-gauss/attitude"]
    att.close()
    assert all(m["flags"]["mag_disturbed"] and not m["flags"]["mag_used"] for m in msgs[1:])
    wait_for(lambda: "device in-gauss: its magnetic field reads" in service.output(), 5, what="the log line")
    lines = [line for line in service.output().splitlines() if "device in-gauss: its magnetic field reads" in line]
    assert len(lines) == 1 and "which no Earth field has (15-100 µT)" in lines[0] and "is it in µT?" in lines[0], lines
    strength = float(lines[0].split("reads ")[1].split(" µT")[0])
    assert 0.3 < strength < 0.8, lines[0]
    acc_lines = [line for line in service.output().splitlines() if "device in-gauss: its accelerometer reads" in line]
    assert len(acc_lines) == 1 and "reads 1.00 m/s² (median over its first batch), where gravity alone is 9.81 m/s²" in acc_lines[0], acc_lines


def test_an_accelerometer_bias_declared_in_device_info_is_in_the_published_tilt(tmp_path: Path) -> None:
    """``serve --acc-bias-m-s2 0.03`` and three static phones streaming the same samples: one
    without a hint of its own, one declaring 0.05 m/s² (DeviceInfo ``acc_bias_m_s2``, a project
    addition), one declaring 0. The published roll and pitch σ carry each one's bias' tilt
    (0.03 / g = 0.175°, 0.05 / g = 0.292°), and the first two never read ``aligned`` at the
    default 0.1°, which the log says once for the service's default and once for the device
    that declared it; ``imu-aligner wait`` for the first times out naming the 1-σ that keeps it
    waiting. The third's covariance is the noise averaged away, and it aligns."""
    svc = ServiceProcess(tmp_path, extra=["--acc-bias-m-s2", "0.03"]).start()
    session = zenoh.open(client_config(svc.endpoint))
    waiter = None
    try:
        _ready(session)
        waiter = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "wait", "by-default", "--timeout", "4", "--connect", svc.endpoint], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        wait_listening(waiter)  # its subscriber is declared before the phones stream
        att = Collector(session, "imu/*/attitude")
        rec = simulate(simulated_phone(0, 100.0), 4.0, "static", seed=4)
        msgs = list(raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10))
        devices = {"by-default": ({}, 0.03), "declares": ({"acc_bias_m_s2": 0.05}, 0.05), "exempt": ({"acc_bias_m_s2": 0.0}, 0.0)}
        for name, (extra, _) in devices.items():
            session.put(f"imu/{name}/info", encode({**device_info(simulated_phone(0, 100.0)), "filter": "mekf", **extra}), encoding=ENC, congestion_control=BLOCK)
            for msg in msgs:
                session.put(f"imu/{name}/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
        wait_for(lambda: all(att.rows(f"imu/{name}/attitude") == len(rec.t_s) for name in devices), 15, what="every batch of the three")
        seen = {}
        for name in devices:
            batches = att.messages[f"imu/{name}/attitude"]
            AttitudeBatch.model_validate(batches[-1])
            cov = np.array(batches[-1]["cov"][-1]).reshape(3, 3)
            seen[name] = (np.degrees(np.sqrt(np.diag(cov)[:2])), {b["status"] for b in batches})
        att.close()
        for name, (_, bias) in devices.items():
            sigma, statuses = seen[name]
            if bias > 0.0:
                assert np.allclose(sigma, np.degrees(bias / 9.80665), rtol=0.05) and "aligned" not in statuses, (name, seen[name])
            else:
                assert np.all(sigma < 0.05) and "aligned" in statuses, (name, seen[name])
        wait_for(lambda: "device declares: its DeviceInfo declares" in svc.output(), 5, what="the device's log line")
        lines = [line for line in svc.output().splitlines() if "never aligned" in line]
        assert len(lines) == 2, lines
        assert "every device without a DeviceInfo acc_bias_m_s2 of its own: an accelerometer bias of 0.03 m/s² (1-σ), whose tilt of 0.18° is above the 0.1°" in lines[0], lines
        assert "device declares: its DeviceInfo declares an accelerometer bias of 0.05 m/s² (1-σ), whose tilt of 0.29° is above" in lines[1], lines
        _, err = waiter.communicate(timeout=30)
        assert waiter.returncode == 1, err
        assert "by-default not aligned after 4 s: last status aligning, 1-σ roll " in err and "(no calibrated magnetometer), gyro bias" in err, err
        roll_sigma = float(err.split("1-σ roll ")[1].split("°")[0])
        assert abs(roll_sigma - np.degrees(0.03 / 9.80665)) < 0.01, err  # the bias' tilt is what keeps it waiting
    finally:
        if waiter is not None:
            waiter.kill()
        session.close()
        svc.stop()


def _stream_calibrated(client: zenoh.Session, device: str, phone: SimulatedPhone, rec: Recording) -> list[dict[str, Any]]:
    """``phone`` provisioned with its own calibration (``set``), then ``rec`` streamed as
    ``device`` (``mekf``) in batches of 10: every AttitudeBatch the aligner published for it."""
    _ready(client)
    ok, body = _command(client, device, {"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": phone.hard_iron_uT.tolist(), "field_uT": float(np.linalg.norm(phone.field_ned_uT))})
    assert ok and body["status"] == "calibrated", body
    att = Collector(client, f"imu/{device}/attitude")
    client.put(f"imu/{device}/info", encode({**device_info(phone), "filter": "mekf"}), encoding=ENC, congestion_control=BLOCK)
    for msg in raw_batches(rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, 10):
        client.put(f"imu/{device}/raw", encode(msg), encoding=ENC, congestion_control=BLOCK)
    wait_for(lambda: att.rows(f"imu/{device}/attitude") == len(rec.t_s), 20, what=f"every batch of {device}")
    att.close()
    return att.messages[f"imu/{device}/attitude"]


def test_a_phone_turning_slowly_on_a_table_is_told_from_rest_and_the_log_says_so(service: ServiceProcess, client: zenoh.Session) -> None:
    """A calibrated phone (``set``) from a cold start turning at 0.5 °/s about the vertical, which
    the specific force does not see: through the running aligner, the field's heading over the
    rest refutes it (``mekf``'s test of the same phone), the batch in which the bias and the
    heading are corrected says ``attitude_reset``, DeviceState counts one ``rest_turns``, the log
    names the device and the rate, and the published yaw is within 2.5° of the truth from 3 s on
    (8.4° off before session 23)."""
    from benchmarks.slow_turns import attitude

    phone = simulated_phone(0, 100.0)
    rec = simulate(phone, 12.0, seed=1, attitude=attitude("turning yaw 0.5"))
    batches = _stream_calibrated(client, "turner", phone, rec)
    t = np.concatenate([b["t"] for b in batches]) - rec.t_s[0]
    yaw = np.concatenate([b["rpy"] for b in batches])[:, 2]
    yaw_err = np.degrees(np.abs(np.angle(np.exp(1j * (yaw - rec.truth_rpy_rad[:, 2])))))
    assert yaw_err[t > 3.0].max() < 2.5, yaw_err[t > 3.0].max()
    assert len([b for b in batches if b["flags"]["attitude_reset"]]) == 1
    ((_, ok, state),) = get_replies(client, "imu/turner/state")
    assert ok and state["rest_turns"] == 1 and state["heading_resets"] == 0, state
    DeviceState.model_validate(state)
    wait_for(lambda: "device turner: its field showed it turning about the vertical at 0." in service.output(), 5, what="the log line")


def test_a_knocked_phone_is_leveled_and_headed_again_and_the_log_says_so(service: ServiceProcess, client: zenoh.Session) -> None:
    """A phone provisioned with its own calibration (``set``) streams still, but its gyro reads
    30 rad/s too much on every axis for 20 ms at 15 s (``benchmarks/faults.py``'s glitch).
    Through the running aligner, the published yaw is back within 2° of the truth by 20 s,
    which without the heading check would still be 29° off (``mekf``'s test of the same
    glitch), and the service's log names the device and the heading taken from the field."""
    phone = simulated_phone(0, 100.0)
    rec = glitched(simulate(phone, 25.0, "static", seed=8), 15.0)
    batches = _stream_calibrated(client, "knocked", phone, rec)
    t = np.concatenate([b["t"] for b in batches]) - rec.t_s[0]
    rpy = np.concatenate([b["rpy"] for b in batches])
    true_yaw = rec.truth_rpy_rad[:, 2]
    yaw_err = np.degrees(np.abs(np.angle(np.exp(1j * (rpy[:, 2] - true_yaw)))))
    assert yaw_err[(t > 15.1) & (t < 16.0)].min() > 20.0  # the glitch turned the published heading
    assert yaw_err[t > 20.0].max() < 2.0, yaw_err[t > 20.0].max()
    assert batches[-1]["status"] == "aligned"
    # the one batch in which the published heading jumps says so, and the state counts it
    jumped = [b for b in batches if b["flags"]["attitude_reset"]]
    assert len(jumped) == 1 and all("attitude_reset" in b["flags"] for b in batches), [b["seq"] for b in jumped]
    i = batches.index(jumped[0])
    before = np.degrees(abs(np.angle(np.exp(1j * (batches[i - 1]["rpy"][-1][2] - true_yaw[10 * i - 1])))))
    assert before > 20.0 and yaw_err[10 * i + 9] < 5.0, (before, yaw_err[10 * i + 9])
    ((_, ok, state),) = get_replies(client, "imu/knocked/state")
    assert ok and state["heading_resets"] == 1 and state["level_resets"] == 0 and not state["flags"]["attitude_reset"], state
    wait_for(lambda: "device knocked: its heading was taken from the magnetometer again" in service.output(), 5, what="the log line")
