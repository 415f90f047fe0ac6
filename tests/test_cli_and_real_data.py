"""The CLI as a user runs it (real subprocesses), and real recordings through the stream."""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from clients.recordings import android_mag_bias_uT, load_recording
from tests.conftest import DATA, ROOT, ServiceProcess, free_port, get_replies, readme_blocks, wait_for, wait_listening

CLI = [sys.executable, "-m", "service.cli"]
TYREX_CALIB = DATA / "tyrex" / "calib_mag_Nexus5_d1"
needs_data = pytest.mark.skipif(not TYREX_CALIB.exists(), reason="../shared/data is not beside the project")


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False)


@pytest.mark.parametrize("sub", ["serve", "simulate", "replay", "watch", "wait", "query", "calibrate"])
def test_every_subcommand_has_help(sub: str) -> None:
    """``imu-aligner SUB --help`` exits 0 and documents its options."""
    res = run_cli(sub, "--help")
    assert res.returncode == 0 and "usage: imu-aligner " + sub in res.stdout
    assert "--connect" in res.stdout


def test_version_is_one_line_naming_the_package_and_what_it_runs_on() -> None:
    """``imu-aligner --version`` (what a bug report needs): one line, the version pyproject.toml
    gives (the one the status reply carries), the protocol and eclipse-zenoh's version."""
    import tomllib
    from importlib import metadata

    from service import __version__

    res = run_cli("--version")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]
    assert project == __version__
    assert res.stdout.splitlines() == [res.stdout.strip()] and res.stdout.startswith(f"imu-aligner {project} (protocol v1; eclipse-zenoh {metadata.version('eclipse-zenoh')}, "), res.stdout


def test_ctrl_c_while_the_kernels_compile_says_why_the_stop_waits(tmp_path: Path) -> None:
    """A first run (an empty kernel cache) stopped with SIGINT while numba compiles: the worker
    is inside its first batch and cannot be interrupted, so the stop waits for it, up to 10 s;
    the log says so at once (it said nothing for those seconds), then stops cleanly."""
    log = tmp_path / "serve.log"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache"), "PYTHONUNBUFFERED": "1"}
    cmd = [*CLI, "serve", "--listen", f"tcp/127.0.0.1:{free_port()}", "--store", str(tmp_path / "c.sqlite3"), "--simulate", "1"]
    with log.open("wb") as out, subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env) as proc:
        try:
            assert wait_for(lambda: "new device sim0" in log.read_text(), 30, what="the first batch")
            time.sleep(1.0)  # admitted: the worker takes it within milliseconds, then compiles for far longer
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 0
        finally:
            proc.kill()
    text = log.read_text()
    assert "compiling the numerical kernels" in text, text
    assert "stopping: waiting up to 10 s for the batch in hand (the numerical kernels are compiling" in text, text
    assert "imu-aligner stopped" in text and "Traceback" not in text, text


def test_serve_on_a_port_in_use_says_so_in_one_line(tmp_path: Path) -> None:
    """A second aligner told to listen where another process already does ends at once with
    exit status 2 and zenoh's reason, without a traceback or the Rust source locations."""
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    port = blocker.getsockname()[1]
    try:
        res = run_cli("serve", "--listen", f"tcp/127.0.0.1:{port}", "--store", str(tmp_path / "c.sqlite3"), timeout=30)
    finally:
        blocker.close()
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "cannot open the zenoh session" in res.stderr and "Address already in use" in res.stderr and ".rs:" not in res.stderr


def test_serve_on_an_endpoint_that_does_not_parse_says_so_in_one_line(tmp_path: Path) -> None:
    """zenoh's own json5 wrapping of a malformed endpoint is left out of the one line."""
    res = run_cli("serve", "--listen", "not-an-endpoint", "--store", str(tmp_path / "c.sqlite3"), timeout=30)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "cannot open the zenoh session (mode router, listen ['not-an-endpoint']): Endpoints must be of the form" in res.stderr
    assert "Json5Err" not in res.stderr and ".rs:" not in res.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["query", "state", "--timeout", "1"],
        ["watch"],
        ["wait", "dev1", "--timeout", "1"],
        ["calibrate", "dev1", "start"],
        ["simulate", "--devices", "1", "--duration", "1"],
        ["replay", str(ROOT / "tests" / "data" / "missing.npz")],
    ],
)
def test_a_client_command_without_a_router_says_so_in_one_line(args: list[str]) -> None:
    """A client command pointed at a port nobody listens on (or at a recording that is not
    there) ends with exit status 2 and one line naming the endpoint (or the file) and the
    reason: it was a traceback from ``zenoh.open``."""
    port = free_port()  # nobody listens there
    res = run_cli(*args, "--connect", f"tcp/127.0.0.1:{port}", timeout=30)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"imu-aligner {args[0]}: "), res.stderr
    if args[0] == "replay":
        assert "cannot read" in lines[0] and "missing.npz" in lines[0] and "No such file" in lines[0]
    else:
        assert f"cannot open the zenoh session (mode client, connect ['tcp/127.0.0.1:{port}']): Unable to connect" in lines[0]


def test_replay_of_a_malformed_csv_says_so_in_one_line(tmp_path: Path) -> None:
    """A csv that is not x-io's layout is refused before any session opens."""
    bad = tmp_path / "bad.csv"
    bad.write_text("time,gx\n1,2\n", encoding="utf-8")
    res = run_cli("replay", str(bad), "--connect", "tcp/127.0.0.1:9", timeout=30)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "expected x-io rows of 10 columns" in res.stderr and res.stderr.count(str(bad)) == 1


@pytest.mark.parametrize(("args", "words"), [(["--shard", "2/2"], "shard 2/2"), (["--shard", "1"], "expected K/N"), (["--settings", "/nonexistent/settings.toml"], "No such file")])
def test_serve_refuses_bad_settings_in_one_line(args: list[str], words: str, tmp_path: Path) -> None:
    """A bad option value or settings file ends ``serve`` at once with exit status 2 and a
    message naming it, never a traceback."""
    res = run_cli("serve", "--store", str(tmp_path / "c.sqlite3"), *args, timeout=30)
    assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr


def test_simulate_watch_query_calibrate_through_the_cli(service: ServiceProcess) -> None:
    """simulate streams, watch prints degrees with 1-σ, query prints JSON replies, calibrate sends commands."""
    ep = service.endpoint
    sim = run_cli("simulate", "--connect", ep, "--devices", "2", "--rate", "100", "--duration", "2", "--script", "static")
    assert sim.returncode == 0, sim.stderr

    def both_states() -> list[dict[str, object]] | None:
        res = run_cli("query", "state", "--connect", ep)
        lines = [json.loads(x) for x in res.stdout.splitlines()] if res.returncode == 0 else []
        return lines if sorted(str(x["device"]) for x in lines) == ["sim0", "sim1"] and all(x["samples"] == 200 for x in lines) else None

    assert wait_for(both_states, 60, interval_s=0.5, what="both simulated devices in the state replies")
    status = json.loads(run_cli("query", "status", "test", "--devices", "--connect", ep).stdout)
    assert status["instance"] == "test" and set(status["per_device"]) == {"sim0", "sim1"}
    res = run_cli("calibrate", "sim0", "start", "--connect", ep)
    assert res.returncode == 0 and json.loads(res.stdout)["status"] == "collecting"
    res = run_cli("calibrate", "sim0", "finish", "--connect", ep)
    assert res.returncode == 2 and json.loads(res.stderr)["error_reply"]["error"] == "insufficient_data"
    res = run_cli("query", "state", "nobody", "--connect", ep)
    assert res.returncode == 2 and "unknown_device" in res.stderr
    # watch: start it, then stream, and read its lines
    with subprocess.Popen([*CLI, "watch", "sim1", "--count", "3", "--timeout", "30", "--connect", ep], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as watch:
        try:
            wait_for(lambda: run_cli("simulate", "--connect", ep, "--devices", "2", "--duration", "1", "--script", "static", "--name-prefix", "sim").returncode == 0, 10, what="second stream")
            out, _ = watch.communicate(timeout=30)
        finally:
            watch.kill()
    rows = [x for x in out.splitlines() if x.startswith("sim1")]
    assert len(rows) == 3 and "roll" in rows[0] and "°" in rows[0] and "±" in rows[0]


def _xio_csv(path: Path, offset_uT: tuple[float, float, float], seed: int) -> Path:
    """An x-io style CSV (time, gyroscope °/s, accelerometer g, magnetometer µT) whose field
    covers the sphere around ``offset_uT``: 48 µT, 0.3 µT noise, a new sample every row."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mag = 48.0 * d + np.asarray(offset_uT) + rng.normal(0.0, 0.3, (600, 3))
    rows = ["Time (s)," + ",".join(f"{sensor} {axis} ({unit})" for sensor, unit in (("Gyroscope", "deg/s"), ("Accelerometer", "g"), ("Magnetometer", "uT")) for axis in "XYZ")]
    rows += [f"{0.01 * i:.2f},0,0,0,0,0,1,{m[0]:.4f},{m[1]:.4f},{m[2]:.4f}" for i, m in enumerate(mag)]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_calibrate_fit_from_a_recording_and_rollback_through_the_cli(service: ServiceProcess, tmp_path: Path) -> None:
    """``calibrate DEVICE fit --samples PATH`` sends a recording's magnetometer samples as a
    ``fit`` command and prints the stored record; ``--no-store`` stores nothing;
    ``rollback --revision N`` applies an earlier revision again; a fit without samples, a file
    that cannot be read and a rollback without a revision end in one line, exit 2."""
    ep = service.endpoint
    first, second = (20.0, -35.0, 12.0), (-5.0, 8.0, 30.0)

    def command(*args: str) -> dict[str, object]:
        res = run_cli("calibrate", "phone-7", *args, "--connect", ep)
        assert res.returncode == 0, res.stderr
        record: dict[str, object] = json.loads(res.stdout)
        return record

    def offset_error(record: dict[str, object], offset: tuple[float, float, float]) -> float:
        return float(np.abs(np.asarray(record["hard_iron_uT"]) - np.asarray(offset)).max())

    # a sphere: the evidence picks the hard-iron model (below), so the forced ellipsoid shows --model
    rec = command("fit", "--samples", str(_xio_csv(tmp_path / "a.csv", first, 1)), "--model", "ellipsoid")
    assert rec["status"] == "calibrated" and rec["model"] == "ellipsoid" and rec["revision"] == 1 and rec["samples"] == 600
    assert offset_error(rec, first) < 0.2
    candidate = command("fit", "--samples", str(_xio_csv(tmp_path / "b.csv", second, 2)), "--no-store")
    assert offset_error(candidate, second) < 0.2
    assert json.loads(run_cli("query", "calibration", "phone-7", "--connect", ep).stdout)["revision"] == 1  # --no-store stored nothing
    rec = command("fit", "--samples", str(tmp_path / "b.csv"))
    assert rec["revision"] == 2 and rec["model"] == "hard_iron" and offset_error(rec, second) < 0.2
    rec = command("rollback", "--revision", "1")
    assert rec["revision"] == 3 and rec["model"] == "ellipsoid" and offset_error(rec, first) < 0.2
    stored = json.loads(run_cli("query", "calibration", "phone-7", "--connect", ep).stdout)
    assert stored["revision"] == 3 and offset_error(stored, first) < 0.2
    for args, words in (
        (["fit"], "fit needs --samples"),
        (["fit", "--samples", str(tmp_path / "missing.csv")], "cannot read"),
        (["rollback"], "rollback needs --revision"),
    ):
        res = run_cli("calibrate", "phone-7", *args, "--connect", ep)
        assert res.returncode == 2 and words in res.stderr and len(res.stderr.strip().splitlines()) == 1 and res.stdout == "", (args, res.stderr)


def test_wait_returns_once_every_device_streams_aligned(service: ServiceProcess) -> None:
    """``imu-aligner wait`` (what INS software runs before navigating): exit 0 with one line per
    device once both stream ``aligned`` (a still phone: within a second of its data); exit 1
    at its timeout naming a device never heard; exit 2 for a wildcard."""
    ep = service.endpoint
    with subprocess.Popen([*CLI, "wait", "sim0", "sim1", "--timeout", "90", "--connect", ep], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as waiter:
        try:
            line = wait_listening(waiter)  # its subscribers are declared before the phones stream
            assert "sim0, sim1 on imu/<device>/attitude, up to 90 s" in line, line
            assert waiter.poll() is None  # nothing streams yet: still waiting
            sim = run_cli("simulate", "--connect", ep, "--devices", "2", "--rate", "100", "--duration", "3", "--script", "static")
            assert sim.returncode == 0, sim.stderr
            out, err = waiter.communicate(timeout=90)
        finally:
            waiter.kill()
    assert waiter.returncode == 0, err
    lines = sorted(out.splitlines())
    assert [x.split()[0] for x in lines] == ["sim0", "sim1"], out
    for line in lines:
        took = float(line.split(" aligned in ")[1].split(" s ")[0])
        assert 0.0 < took < 1.0, line
        assert "roll" in line and "±" in line and "°" in line and "(mekf; magnetometer not calibrated" in line
    res = run_cli("wait", "sim0", "nobody", "--timeout", "2", "--connect", ep)
    assert res.returncode == 1 and "nobody not aligned after 2 s: no attitude heard" in res.stderr and "sim0 not aligned" in res.stderr
    res = run_cli("wait", "sim*", "--connect", ep)
    assert res.returncode == 2 and "no wildcards" in res.stderr and "Traceback" not in res.stderr


@needs_data
def test_tyrex_calibration_through_the_stream_matches_android(service: ServiceProcess) -> None:
    """Real Nexus 5 data: start, ``imu-aligner replay`` the calibration recording, finish; the stored
    hard-iron offset is within 1.5 µT of Android's own bias estimate (its last row in magnetometer.txt),
    with accuracy level 2 or better (the foundation asked for 3 µT, the calibration issue for 1.5 µT)."""
    import zenoh

    from tests.conftest import client_config

    session = zenoh.open(client_config(service.endpoint))
    try:
        wait_for(lambda: get_replies(session, "aligner/test/status", timeout_s=1.0), 10, what="service")
        ((_, ok, _),) = get_replies(session, "imu/nexus5/calibration", payload=msgpack.packb({"v": 1, "action": "start"}))
        assert ok
        res = run_cli("replay", str(TYREX_CALIB), "--device", "nexus5", "--as-fast-as-possible", "--batch", "50", "--connect", service.endpoint, timeout=120)
        assert res.returncode == 0, res.stderr
        rec = load_recording(TYREX_CALIB)
        wait_for(lambda: get_replies(session, "imu/nexus5/state")[0][2].get("samples") == len(rec.t_s), 30, what="whole recording processed")
        ((_, ok, cal),) = get_replies(session, "imu/nexus5/calibration", payload=msgpack.packb({"v": 1, "action": "finish"}))
        assert ok, cal
        android = android_mag_bias_uT(TYREX_CALIB)[-1]
        err = np.abs(np.array(cal["hard_iron_uT"]) - android)
        assert err.max() < 1.5, (cal["hard_iron_uT"], android)
        assert cal["accuracy"] >= 2 and cal["fit_error"] < 0.05
        assert cal["samples"] == int(np.isfinite(rec.mag_uT[:, 0]).sum())
        assert 30.0 < cal["field_uT"] < 60.0
    finally:
        session.close()


@needs_data
def test_tyrex_phone_calibrated_by_the_aligner_on_its_own_beats_android() -> None:
    """Real Nexus 5 data, no command at all, through a running aligner: DeviceInfo
    ``auto_calibration`` on, the phone's calibration recording streamed raw (its field reads
    about 400 µT: a hard-iron offset no Earth field has), then the texting trial, raw too. The
    aligner fits and stores a calibration on its own, and the texting trial, scored against
    motion capture as ``benchmarks/accuracy.py`` does, stays below 1.1 × the 4.46° reached and
    below Android's own fusion (6.77°). Before this was possible the same flow scored 116°: the
    disturbance reference learned from the raw field outlived the calibration and the restart,
    and the texting trial never used its field."""
    from dataclasses import replace

    from benchmarks.accuracy import TYREX, load_trials, score, to_enu_sensor
    from benchmarks.service_replay import Replay, replay_through_service
    from clients.recordings import load_tyrex

    (trial,) = [t for t in load_trials(DATA, quick=True) if t.name == "tyrex_texting"]
    raw = replace(trial.log, mag_uT=trial.log.mag_uT + android_mag_bias_uT(DATA / TYREX)[0])
    replay = Replay("tyrex auto", trial, raw, None, before=load_tyrex(TYREX_CALIB), auto_calibration=True)
    q = replay_through_service([replay])["tyrex auto"]
    total = score(trial, to_enu_sensor(q, raw.frame))["total"]
    assert total < 1.1 * 4.46 and total < 6.77, total


@needs_data
@pytest.mark.parametrize(
    ("path", "frame", "rate_hz"),
    [
        ("broad/01_undisturbed_slow_rotation_A.npz", "FLU", 285.714),
        ("tyrex/Thibaud_Nexus5_NoDist_Texting", "RFU", 200.0),
        ("xio/sensor_data.csv", "FLU", 100.0),
    ],
)
def test_recording_readers_give_si_units_on_one_time_line(path: str, frame: str, rate_hz: float) -> None:
    """Readers: strictly increasing time, |acc| ≈ g at rest-ish on average, gyro in rad/s, mag rows nil between samples."""
    rec = load_recording(DATA / path)
    assert rec.frame == frame
    assert np.all(np.diff(rec.t_s) > 0)
    assert abs(1.0 / np.median(np.diff(rec.t_s)) - rate_hz) < 0.05 * rate_hz
    assert 9.0 < np.median(np.linalg.norm(rec.acc_m_s2, axis=1)) < 10.6
    assert np.percentile(np.abs(rec.gyr_rad_s), 99) < 20.0  # rad/s, not °/s
    has_mag = np.isfinite(rec.mag_uT[:, 0])
    assert has_mag.sum() > 100
    if path.startswith(("tyrex", "xio")):
        assert has_mag.mean() < 0.5  # the magnetometer runs slower: nil rows in between


def test_the_readmes_calibration_example_runs_beside_the_first_commands_aligner(tmp_path: Path) -> None:
    """The README's shell calibration, line by line, against the aligner its first command
    starts (``serve --simulate 3``): the tumbling phone's calibration is stored, and the
    aligner's own simulated phones lose no batch to it. (The example once calibrated ``sim0``
    with a second ``sim0`` streaming: the two streams rejected each other's batches
    ``out_of_order`` and the fit failed for coverage.) As written, but for ``--speed 6`` on the
    tumble: a tumble of 20 s instead of its 60 covers 0.42 of the sphere, short of the 0.60
    the quality gate asks."""
    bash = readme_blocks("bash")
    block = next(b for b in bash if "calibrate" in b and "simulate" in b)
    lines = [shlex.split(x, comments=True) for x in block.strip().splitlines()]
    assert [x[:2] for x in lines] == [[".venv/bin/imu-aligner", "calibrate"], [".venv/bin/imu-aligner", "simulate"], [".venv/bin/imu-aligner", "calibrate"], [".venv/bin/imu-aligner", "query"]], block
    simulated = int(bash[0].split("--simulate", 1)[1].split()[0])
    svc = ServiceProcess(tmp_path, extra=["--simulate", str(simulated)]).start()
    try:
        replies = []
        for words in lines:
            args = words[1:]
            # the tumble's 60 s of data at 6 times real time: the same samples, 10 s of the test's time
            res = run_cli(*args, *(["--speed", "6"] if args[0] == "simulate" else []), "--connect", svc.endpoint, timeout=120)
            assert res.returncode == 0, (args, res.stdout, res.stderr)
            replies.append([json.loads(x) for x in res.stdout.splitlines()] if args[0] != "simulate" else [])
        device = lines[0][2]
        assert replies[2][0]["device"] == device and replies[2][0]["status"] == "calibrated", replies[2]
        stored = {r["device"]: r for r in replies[3]}
        assert stored[device]["status"] == "calibrated" and stored[device]["revision"] == 1, stored
        assert {f"sim{i}" for i in range(simulated)} <= set(stored), stored
        states = {d: get_state(svc.endpoint, d) for d in [f"sim{i}" for i in range(simulated)]}
        assert all(s["rejected"] == 0 and s["gaps"] == 0 and s["samples"] > 0 for s in states.values()), states
    finally:
        svc.stop()


def get_state(endpoint: str, device: str) -> dict[str, Any]:
    res = run_cli("query", "state", device, "--connect", endpoint)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.splitlines()[0])  # type: ignore[no-any-return]


@pytest.mark.parametrize("bench", ["accuracy", "consistency", "sample_rates"])
def test_a_benchmark_without_the_recordings_says_where_it_looked_in_one_line(bench: str, tmp_path: Path) -> None:
    """Run from a clone without ../shared/data (or given a wrong --data), a benchmark that
    scores against the recordings ends with one line naming the directory and what to do,
    not numpy's FileNotFoundError traceback."""
    res = subprocess.run([sys.executable, f"benchmarks/{bench}.py", "--data", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 1 and res.stdout == "", (res.stdout, res.stderr)
    missing = f"the recordings are not in {tmp_path} (broad/01_undisturbed_slow_rotation_A.npz is missing)"
    assert res.stderr.strip().splitlines() == [f"{bench}.py: {missing}: put ../shared/data beside the project, as CI has it, or pass --data DIR"], res.stderr


def test_readme_starts_with_the_two_commands() -> None:
    """The README's first commands are the serve-with-simulation line and the test line that .ci/run calls."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    blocks = [b.strip() for b in readme_blocks("bash")[:2]]
    assert "imu-aligner serve --simulate" in blocks[0]
    assert len(blocks[1].splitlines()) == 1 and ci.strip().splitlines()[-1] == blocks[1]  # .ci/run ends with it, byte for byte
