"""The deploy files are what the README says: loadable by zenoh and by our settings."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from service.settings import MEKF_SETTINGS, ServiceSettings
from service.zenoh_config import DEFAULT_MAX_DEVICES, TX_DATA_BATCHES, ZENOH_SESSION_LIMITS, apply_embedded_defaults, make_config, raise_session_limits, sessions_for
from tests.conftest import ROOT
from tests.zenohd import Zenohd


def test_zenoh_configs_load_with_their_modes() -> None:
    """The json5 files parse in zenoh itself, with scouting off, the documented mode and the
    embedded default's transport settings; a router takes a session per phone for the default
    max_devices and 1,000 others (zenoh's default is 1,000 sessions in all)."""
    for name, mode in (("zenoh-embedded.json5", "router"), ("zenoh-client.json5", "client"), ("zenoh-secure.json5", "router"), ("zenohd.json5", "router")):
        cfg = zenoh.Config.from_file(str(ROOT / "deploy" / name))
        assert json.loads(cfg.get_json("mode")) == mode
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        # as the embedded default (service.zenoh_config.apply_embedded_defaults)
        assert json.loads(cfg.get_json("transport/link/tx/queue/size/data")) == TX_DATA_BATCHES
        assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
        for key, default in ZENOH_SESSION_LIMITS.items():
            assert json.loads(zenoh.Config().get_json(key)) == default  # what they raise
            if mode == "router":
                assert json.loads(cfg.get_json(key)) == sessions_for(DEFAULT_MAX_DEVICES) == 11000, (name, key)


def test_a_config_file_that_leaves_zenohs_session_limits_gets_them_for_max_devices(tmp_path: Path) -> None:
    """``serve --zenoh-config FILE`` with a file that does not set ``max_sessions`` and
    ``accept_pending`` gets max_devices + 1,000 for each instead of zenoh's 1,000 and 100; a
    limit the file sets is kept, also when it is zenoh's default (a comment does not set it)."""
    texts = {
        "plain": '{ mode: "router" } // max_sessions: not here',
        "own": '{ mode: "router", transport: { unicast: { max_sessions: 300 } } }',
        "zenoh's own default, written out": '{ mode: "router", /* accept_pending */ transport: { unicast: { accept_pending: 100 } } }',
    }
    limits: dict[str, tuple[list[str], list[int]]] = {}
    for name, text in texts.items():
        path = tmp_path / f"{len(limits)}.json5"
        path.write_text(text, encoding="utf-8")
        cfg = make_config(config_file=path)
        raised = raise_session_limits(cfg, 2500, text)
        limits[name] = (raised, [json.loads(cfg.get_json(key)) for key in ZENOH_SESSION_LIMITS])
    max_sessions, accept_pending = ZENOH_SESSION_LIMITS
    assert limits == {"plain": ([max_sessions, accept_pending], [3500, 3500]), "own": ([accept_pending], [300, 3500]), "zenoh's own default, written out": ([max_sessions], [3500, 100])}


def test_the_embedded_default_is_its_file() -> None:
    """``imu-aligner serve`` without a config file sets what deploy/zenoh-embedded.json5 writes out:
    the same transport section (transmit queue, shared memory off)."""
    cfg = make_config(mode="router")
    apply_embedded_defaults(cfg)
    written = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-embedded.json5"))
    assert json.loads(cfg.get_json("transport")) == json.loads(written.get_json("transport"))
    assert json.loads(zenoh.Config().get_json("transport/shared_memory/enabled")) is True  # zenoh's own default differs


def test_example_settings_are_the_defaults() -> None:
    """deploy/settings.example.toml validates and equals the built-in defaults (apart from the machine's paths)."""
    loaded = ServiceSettings.from_file(ROOT / "deploy" / "settings.example.toml")
    default = ServiceSettings()
    assert loaded.filter == default.filter and loaded.calibration == default.calibration
    assert loaded.listen == default.listen and loaded.queue_batches == default.queue_batches
    # its [mekf] table names every setting mekf has, at its default
    assert set(loaded.mekf) == set(MEKF_SETTINGS) and loaded.device_defaults().mekf_params == default.device_defaults().mekf_params


def test_systemd_unit_runs_serve_with_a_config_file() -> None:
    """The unit starts ``imu-aligner serve`` with a zenoh config, a store in its state directory and restart on failure;
    its dynamic user, who cannot write the install, gets a cache directory for the compiled kernels
    (what the aligner does with it: ``test_an_install_the_aligner_cannot_write_caches_its_kernels_where_it_can``)."""
    unit = (ROOT / "deploy" / "imu-aligner.service").read_text(encoding="utf-8")
    assert "imu-aligner serve --zenoh-config" in unit and "StateDirectory=imu-aligner" in unit and "Restart=on-failure" in unit
    assert "DynamicUser=yes" in unit and "CacheDirectory=imu-aligner" in unit and "NUMBA_CACHE_DIR" not in unit  # the aligner's to choose and keep fresh


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    """systemd reads every line of the unit: no unknown key, no bad value (it ignores them, so a
    misspelt ``CacheDirectory=`` would leave the kernels nowhere to go). ExecStart points at
    this venv's ``imu-aligner`` instead of /opt's, which verify checks exists."""
    unit = (ROOT / "deploy" / "imu-aligner.service").read_text(encoding="utf-8")
    here = Path(sys.executable).parent / "imu-aligner"
    if not here.exists():
        pytest.skip(f"no imu-aligner script beside {sys.executable}")
    assert "/opt/imu-aligner/.venv/bin/imu-aligner" in unit
    (tmp_path / "imu-aligner.service").write_text(unit.replace("/opt/imu-aligner/.venv/bin/imu-aligner", str(here)), encoding="utf-8")
    res = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "imu-aligner.service")], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0 and res.stdout + res.stderr == "", res.stdout + res.stderr


class _PythonRouter:
    """A zenoh-python session in router mode on ``port`` (zenoh's router, in a Python process)."""

    def __init__(self, port: int) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session: zenoh.Session | None = None

    def start(self) -> _PythonRouter:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(cfg)
        return self

    def stop(self) -> None:
        if self.session is not None:
            self.session.close()


ROUTERS = ["zenoh-python", "zenohd"]


def _router(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> _PythonRouter | Zenohd:
    """A started router of ``kind``: zenohd itself (skipped when it is not installed) or a
    zenoh-python session in router mode."""
    from tests.conftest import free_port

    if kind == "zenohd":
        return Zenohd(request.getfixturevalue("zenohd_path"), tmp_path).start()
    return _PythonRouter(free_port()).start()


@pytest.mark.parametrize("kind", ROUTERS)
def test_aligner_behind_a_router_in_client_mode(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """deploy/zenoh-client.json5: the aligner as a client of a router (zenohd, or a Python session
    in router mode); a sensor, also a client of that router, gets attitude and the state query's
    answer, and an operator's calibration command is carried out, all through the router."""
    import msgpack

    from tests.conftest import ServiceProcess, client_config, get_replies, wait_for

    hub = _router(kind, request, tmp_path)
    svc = ServiceProcess(tmp_path, behind=hub.endpoint)
    sensor = None
    try:
        svc.start()
        sensor = zenoh.open(client_config(hub.endpoint))
        wait_for(lambda: get_replies(sensor, "aligner/test/status", timeout_s=1.0), 20, what="the aligner reachable through the router")
        got: list[bytes] = []
        sub = sensor.declare_subscriber("imu/behind/attitude", lambda s: got.append(s.payload.to_bytes()))
        batch = {"v": 1, "seq": 0, "t": [0.0, 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2}
        wait_for(lambda: sensor.put("imu/behind/raw", msgpack.packb(batch)) or got, 20, interval_s=0.5, what="attitude through the router")
        assert msgpack.unpackb(got[0])["device"] == "behind"
        ((_, ok, state),) = get_replies(sensor, "imu/behind/state")
        assert ok and state["samples"] >= 2 and state["device"] == "behind"
        command = msgpack.packb({"v": 1, "action": "set", "model": "hard_iron", "hard_iron_uT": [1.0, 2.0, 3.0], "field_uT": 48.0})
        ((_, ok, record),) = get_replies(sensor, "imu/behind/calibration", payload=command)
        assert ok and record["revision"] == 1 and record["hard_iron_uT"] == [1.0, 2.0, 3.0]
        assert "mode=client" in svc.output()
        assert "raised from zenoh's defaults" not in svc.output()  # a client has one session: no limit of sessions to raise
        sub.undeclare()
    finally:
        if sensor is not None:
            sensor.close()
        svc.stop()
        hub.stop()


@pytest.mark.parametrize("kind", ROUTERS)
def test_aligner_behind_a_router_carries_on_after_the_router_restarts(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """The router (zenohd, or a Python session in router mode) goes away for 2 s and comes back
    on the same port: the aligner (a client, as in deploy/zenoh-client.json5) reconnects by
    itself and answers the same device's next batches, its status query too; nothing is
    restarted by hand."""
    import time

    import msgpack

    from tests.conftest import ServiceProcess, client_config, get_replies, wait_for

    hub = _router(kind, request, tmp_path)
    svc = ServiceProcess(tmp_path, behind=hub.endpoint)
    sensors: list[zenoh.Session] = []
    seq = [0]
    got: list[bytes] = []

    def put() -> bool:
        """One more batch of the device (False: for ``wait_for``'s ``or``)."""
        t = float(seq[0])
        sensors[0].put("imu/roaming/raw", msgpack.packb({"v": 1, "seq": seq[0], "t": [t, t + 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2}))
        seq[0] += 1
        return False

    try:
        svc.start()
        sensors.append(zenoh.open(client_config(hub.endpoint)))
        sensor = sensors[0]
        wait_for(lambda: get_replies(sensor, "aligner/test/status", timeout_s=1.0), 20, what="the aligner reachable through the router")
        sensor.declare_subscriber("imu/roaming/attitude", lambda s: got.append(s.payload.to_bytes()))
        wait_for(lambda: put() or got, 20, interval_s=0.5, what="attitude through the router")
        hub.stop()
        time.sleep(2.0)
        hub.start()
        before = len(got)
        wait_for(lambda: put() or len(got) > before, 60, interval_s=0.5, what="attitude after the router came back")
        assert msgpack.unpackb(got[-1])["device"] == "roaming"
        ((_, ok, status),) = get_replies(sensor, "aligner/test/status")
        assert ok and status["batches_rejected"] == 0
        assert "Traceback" not in svc.output()
    finally:
        for sensor in sensors:
            sensor.close()
        svc.stop()
        hub.stop()


def _tls_files(folder: Path) -> Path:
    """A CA and a server certificate for localhost / 127.0.0.1 issued by it (openssl), in
    ``folder``; returns the CA certificate's path."""
    import subprocess

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)

    curve = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl("req", "-x509", *curve, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=imu-aligner test CA")
    openssl("req", *curve, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n", encoding="utf-8")
    openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "san.cnf")
    return folder / "ca.pem"


@pytest.mark.parametrize("router", ["the aligner", "zenohd"])
def test_the_secure_config_gives_each_identity_its_share_and_nothing_more(router: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """deploy/zenoh-secure.json5 as written (its /etc/imu-aligner paths moved to a temporary
    folder, its port to a free one), served by the aligner itself or by a real zenohd that the
    aligner is a TLS client of as the ``aligner`` identity (a pool's secure bus), and clients
    over TLS:
    - a sensor streams (the CLI's ``simulate``) and the aligner answers it;
    - the sensor cannot publish an AttitudeBatch for a device, nor query a calibration;
    - a viewer reads attitude, state and status (the CLI's ``query``) but its calibration
      command gets no answer and changes nothing;
    - an operator's calibration command is carried out;
    - a wrong password, an unknown user and a plain-TCP client do not connect (exit 2, one line)."""
    import shutil
    import subprocess
    import sys
    import time

    import msgpack

    from tests.conftest import ServiceProcess, free_port, get_replies, wait_for

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificates for the TLS test")
    etc = tmp_path / "etc"
    (etc / "tls").mkdir(parents=True)
    ca = _tls_files(etc / "tls")
    (etc / "users.txt").write_text("aligner:change-me\nsensor:s3nsor\nviewer:v1ewer\noperator:0perator\n", encoding="utf-8")
    port = free_port()
    text = (ROOT / "deploy" / "zenoh-secure.json5").read_text(encoding="utf-8")
    assert text.count("/etc/imu-aligner/") == 3 and text.count('"tls/0.0.0.0:7447"') == 1
    secure = tmp_path / "secure.json5"
    secure.write_text(text.replace("/etc/imu-aligner/", f"{etc}/").replace('"tls/0.0.0.0:7447"', f'"tls/127.0.0.1:{port}"'), encoding="utf-8")

    def client_file(user: str, password: str, endpoint: str = f"tls/127.0.0.1:{port}") -> Path:
        path = tmp_path / f"{user}-{password}.json5"
        cfg = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
        cfg["transport"] = {"link": {"tls": {"root_ca_certificate": str(ca)}}, "auth": {"usrpwd": {"user": user, "password": password}}}
        path.write_text(json.dumps(cfg), encoding="utf-8")
        return path

    def cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False)

    sensor_cfg, viewer_cfg, operator_cfg = client_file("sensor", "s3nsor"), client_file("viewer", "v1ewer"), client_file("operator", "0perator")
    hub = None
    if router == "zenohd":
        hub = Zenohd(request.getfixturevalue("zenohd_path"), tmp_path, config=secure, port=port, listen=False).start()
        svc = ServiceProcess(tmp_path, extra=["--zenoh-config", str(client_file("aligner", "change-me"))])
    else:
        svc = ServiceProcess(tmp_path, extra=["--zenoh-config", str(secure)])
    svc.extra_listen = False
    sessions: list[zenoh.Session] = []
    try:
        svc.start()
        viewer = zenoh.open(zenoh.Config.from_file(str(viewer_cfg)))
        sensor = zenoh.open(zenoh.Config.from_file(str(sensor_cfg)))
        sessions += [viewer, sensor]
        status = wait_for(lambda: get_replies(viewer, "aligner/test/status", timeout_s=1.0), 20, what="the viewer's status query")
        assert status[0][1] and status[0][2]["instance"] == "test"
        seen: list[dict[str, object]] = []
        sub = viewer.declare_subscriber("imu/*/attitude", lambda s: seen.append(msgpack.unpackb(s.payload.to_bytes())))
        time.sleep(0.5)  # the subscription reaches the aligner
        sim = cli("simulate", "--zenoh-config", str(sensor_cfg), "--devices", "1", "--rate", "100", "--duration", "1", "--script", "static")
        assert sim.returncode == 0, sim.stderr
        wait_for(lambda: len(seen) >= 10, 10, what="the sensor's attitude at the viewer")
        assert {m["device"] for m in seen} == {"sim0"}
        # the sensor's forged AttitudeBatch and calibration query go nowhere
        forged = {**seen[-1], "seq": 10_000}
        sensor.put("imu/sim0/attitude", msgpack.packb(forged))
        assert get_replies(sensor, "imu/sim0/calibration", timeout_s=1.0) == []
        state = cli("query", "state", "sim0", "--zenoh-config", str(viewer_cfg))
        assert state.returncode == 0 and json.loads(state.stdout)["samples"] == 100, state.stderr
        assert cli("query", "calibration", "sim0", "--zenoh-config", str(viewer_cfg), "--timeout", "2").stdout == ""
        refused = cli("calibrate", "sim0", "start", "--zenoh-config", str(viewer_cfg), "--timeout", "2")
        assert refused.returncode != 0 and refused.stdout == ""
        done = cli("calibrate", "sim0", "start", "--zenoh-config", str(operator_cfg))
        assert done.returncode == 0 and json.loads(done.stdout)["status"] == "collecting", done.stderr
        time.sleep(0.5)
        assert all(m["seq"] != 10_000 for m in seen)
        sub.undeclare()
        for bad in (client_file("viewer", "wrong"), client_file("intruder", "x"), client_file("viewer", "v1ewer", f"tcp/127.0.0.1:{port}")):
            res = cli("query", "status", "--zenoh-config", str(bad), "--timeout", "2")
            assert res.returncode == 2 and "cannot open the zenoh session" in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert "Traceback" not in svc.output()
        if hub is not None:
            assert "mode=client" in svc.output()
    finally:
        for session in sessions:
            session.close()
        svc.stop()
        if hub is not None:
            hub.stop()
