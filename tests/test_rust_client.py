"""The aligner seen from a client none of its code is in: ``clients/rust-device``, a Rust program
written from PROTOCOL.md alone, with zenoh's Rust crate and rmp-serde. It provisions a device,
streams a static phone, sends one malformed batch, fits a calibration from samples it sends, asks
the wildcard queries and the aligner's liveliness, and reads every reply into typed structs; a
field the aligner sent with the wrong type, or left out, fails its decoding (the program exits 1
and says which). This test builds it with cargo (``.ci/run`` builds it first; a rebuild of an
unchanged tree takes a second) and checks what it printed against the phone it simulated."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT, ServiceProcess
from tests.zenohd import Zenohd

CRATE = ROOT / "clients" / "rust-device"
BINARY = CRATE / "target" / "release" / "imu-device-rs"
FLAG_NAMES = {"mag_calibrated", "mag_used", "at_rest", "accel_disturbed", "mag_disturbed"}


def cargo() -> str | None:
    return shutil.which("cargo") or next((str(p) for p in [Path.home() / ".cargo" / "bin" / "cargo"] if p.exists()), None)


@pytest.fixture(scope="module")
def rust_client() -> Path:
    """The built client; skipped, saying why, on a machine without cargo. A build that fails is
    a failure (the program is ours)."""
    binary = cargo()
    if binary is None:
        pytest.skip("no cargo: the Rust client (clients/rust-device) cannot be built")
    build = subprocess.run([binary, "build", "--release", "--locked", "--quiet", "--manifest-path", str(CRATE / "Cargo.toml")], capture_output=True, text=True, timeout=1800)
    assert build.returncode == 0, f"cargo build of clients/rust-device failed:\n{build.stderr[-4000:]}"
    return BINARY


def ned_from_frd(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body FRD → NED of ZYX Euler angles (rad), from the protocol's definition of ``rpy``."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def matrix_of_quaternion(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def run_client(binary: Path, service: ServiceProcess, *args: str) -> dict[str, Any]:
    """The client's JSON line, with ``ran_unix_s``: the wall clock before and after the run
    (what a record's ``updated_unix_s`` must lie between)."""
    before = time.time()
    done = subprocess.run([str(binary), "--connect", service.endpoint, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"the Rust client failed: {done.stderr}\naligner log:\n{service.output()[-3000:]}"
    assert done.stderr == ""
    summary: dict[str, Any] = json.loads(done.stdout)
    summary["ran_unix_s"] = (before, time.time())
    return summary


@pytest.mark.bus
@pytest.mark.parametrize(
    ("device", "filter_", "rpy_deg", "aligned_within_s"),
    [
        ("rs-default", None, (10.0, -5.0, 30.0), 1.5),  # the service default, mekf
        ("rs-paper", "paper", (-20.0, 35.0, -150.0), 1.0),
        ("rs-mekf", "mekf", (170.0, 60.0, 95.0), 1.5),  # upside down, steep
    ],
)
def test_a_typed_rust_client_provisions_streams_and_is_answered_as_the_protocol_says(
    rust_client: Path, tmp_path: Path, device: str, filter_: str | None, rpy_deg: tuple[float, float, float], aligned_within_s: float
) -> None:
    svc = ServiceProcess(tmp_path).start()
    try:
        roll, pitch, yaw = rpy_deg
        args = ["--device", device, "--roll", str(roll), "--pitch", str(pitch), "--yaw", str(yaw)] + (["--filter", filter_] if filter_ else [])
        out = run_client(rust_client, svc, *args)
    finally:
        svc.stop()
    check_run(out, device, filter_, rpy_deg, aligned_within_s)


@pytest.mark.bus
def test_the_rust_client_reaches_the_aligner_through_a_real_zenohd_router(rust_client: Path, zenohd: Zenohd, tmp_path: Path) -> None:
    """As deployed in a pool (deploy/zenohd.json5, deploy/zenoh-client.json5): the client and the
    aligner are both clients of the router; queries with payloads, the Diagnostic and the
    liveliness token cross it."""
    svc = ServiceProcess(tmp_path, behind=zenohd.endpoint).start()
    try:
        out = run_client(rust_client, svc, "--device", "rs-routed", "--yaw", "-60")
    finally:
        svc.stop()
    check_run(out, "rs-routed", None, (0.0, 0.0, -60.0), 1.5)


def check_run(out: dict[str, Any], device: str, filter_: str | None, rpy_deg: tuple[float, float, float], aligned_within_s: float) -> None:
    """What the client printed, against the phone it simulated and the protocol."""
    sent = out["sent"]

    # before it streams: unknown, uncalibrated; provisioned by `set`, known, with no rows
    assert out["unknown_state"]["error"] == "unknown_device" and out["unknown_state"]["v"] == 1
    assert out["calibration_before"] == {"v": 1, "device": device, "status": "none", "revision": 0}
    cal = out["calibration_set"]
    assert cal["status"] == "calibrated" and cal["model"] == "hard_iron" and cal["revision"] == 1 and cal["device"] == device
    assert cal["hard_iron_uT"] == sent["hard_iron_uT"] and cal["soft_iron"] == np.eye(3).tolist()
    assert cal["field_uT"] == pytest.approx(math.hypot(20.0, 45.0))
    assert out["ran_unix_s"][0] <= cal["updated_unix_s"] <= out["ran_unix_s"][1]  # stored during the run, stamped by the wall clock
    prov = out["provisioned_state"]
    assert prov["samples"] == prov["batches"] == prov["rejected"] == prov["gaps"] == 0 and prov["status"] == "initializing"
    assert all(prov[k] is None for k in ("t", "q", "rpy", "cov", "gyro_bias", "gyro_bias_sigma", "aligned_at", "time_to_align_s")), prov
    # the protocol's flags (and the additions, flags.attitude_reset): all false but that a provisioned device's state holds a calibration
    assert FLAG_NAMES <= set(prov["flags"]) and prov["flags"] == {name: name == "mag_calibrated" for name in prov["flags"]}, prov["flags"]

    # streaming: initializing/aligning, then aligned, never degraded; within the time to align
    assert out["statuses"][-1] == "aligned" and "degraded" not in out["statuses"], out["statuses"]
    assert out["diagnostics_before"] == []
    last, state = out["last_attitude"], out["state"]
    assert last["filter"] == state["filter"] == (filter_ or "mekf")
    assert FLAG_NAMES <= set(last["flag_names"])
    assert state["flags"]["mag_calibrated"] and state["flags"]["mag_used"] and state["flags"]["at_rest"] and not state["flags"]["mag_disturbed"]
    assert state["time_to_align_s"] is not None and state["time_to_align_s"] <= aligned_within_s, state["time_to_align_s"]
    assert state["aligned_at"] == pytest.approx(state["time_to_align_s"])  # the first sample is at device time 0

    # the attitude against the simulated phone's, within its published σ
    err = (np.array(state["rpy_deg"]) - np.array(rpy_deg) + 180.0) % 360.0 - 180.0
    sigma = np.array(state["sigma_deg"])
    assert np.all(np.abs(err) <= 3 * sigma + 0.02), (err, sigma)
    assert np.all(np.abs(err[:2]) < 0.1) and abs(err[2]) < 2.0, err
    truth = ned_from_frd(*np.radians(rpy_deg))
    for q, rpy in ((state["q"], np.radians(state["rpy_deg"])), (last["q"], np.radians(last["rpy_deg"]))):
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-9)
        assert np.abs(matrix_of_quaternion(q) - ned_from_frd(*rpy)).max() < 1e-9, "q and rpy are one attitude"
    angle = math.degrees(math.acos(np.clip((np.trace(truth.T @ matrix_of_quaternion(state["q"])) - 1) / 2, -1, 1)))
    assert angle < 2.0, angle
    # the gyro bias, in the device's own (RFU) axes
    bias_err = np.array(state["gyro_bias_rad_s"]) - np.array(sent["gyro_bias_rad_s"])
    assert np.all(np.abs(bias_err) < 3 * np.array(state["gyro_bias_sigma_rad_s"]) + 1e-4), bias_err

    # the malformed batch: rejected whole, reported, counted; the good one with its seq goes on
    diag = out["diagnostic"]
    assert diag["error"] == "bad_shape" and diag["device"] == device and diag["seq"] == out["after_malformed"]["seq"] == sent["batches"] - 1, diag
    assert out["after_malformed"]["rows"] == 10 and out["after_malformed"]["status"] == "aligned"
    assert (state["samples"], state["batches"], state["rejected"], state["gaps"]) == (sent["samples"], sent["batches"], 1, 0)
    assert state["t"] == pytest.approx((sent["samples"] - 1) / 100.0)
    # a fit from samples in the command; a command refused; one reply per known device
    fitted = out["fitted"]
    assert fitted["revision"] == 1 and fitted["samples"] == 800 and fitted["model"] == "hard_iron" and fitted["coverage"] > 0.95
    assert np.abs(np.array(fitted["hard_iron_uT"]) - fitted["sent_offset_uT"]).max() < 0.1 and abs(fitted["field_uT"] - cal["field_uT"]) < 0.1
    assert 0.2 < fitted["residual_uT"] < 0.4  # the samples' 0.3 µT noise per axis
    assert out["finish_without_start"]["error"] == "bad_request"
    names = [device, f"{device}.fit"]
    assert out["wildcard"] == {kind: sorted(f"imu/{n}/{kind}" for n in names) for kind in ("calibration", "state")}
    service = out["service"]
    assert out["liveliness"] == [f"aligner/{service['instance']}"]
    assert service["devices"] >= 1 and service["samples_in"] == sent["samples"] and service["batches_rejected"] == 1 and service["batches_dropped"] == 0
    assert service["batches_in"] == sent["batches"] + 1 and service["version"] and service["uptime_s"] > 0


@pytest.mark.bus
def test_the_rust_client_hears_a_refused_filter_and_streams_with_the_default(rust_client: Path, tmp_path: Path) -> None:
    """A DeviceInfo naming an estimator the aligner does not offer gets a ``bad_request``
    Diagnostic the Rust client decodes (no ``seq``: a DeviceInfo has none), and the device
    streams with the service default."""
    svc = ServiceProcess(tmp_path).start()
    try:
        out = run_client(rust_client, svc, "--device", "rs-nosuch", "--filter", "nosuch")
    finally:
        svc.stop()
    (refused,) = out["diagnostics_before"]
    assert refused["error"] == "bad_request" and "nosuch" in refused["message"] and refused["seq"] is None
    assert out["state"]["filter"] == "mekf" and out["state"]["status"] == "aligned"
