"""The deploy files are what the README says: loadable by zenoh and by our settings."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from service.settings import ServiceSettings
from service.zenoh_config import TX_DATA_BATCHES, apply_embedded_defaults, make_config
from tests.conftest import ROOT


def test_zenoh_configs_load_with_their_modes() -> None:
    """Both json5 files parse in zenoh itself, with scouting off, the documented mode and the
    embedded default's transport settings."""
    for name, mode in (("zenoh-embedded.json5", "router"), ("zenoh-client.json5", "client")):
        cfg = zenoh.Config.from_file(str(ROOT / "deploy" / name))
        assert json.loads(cfg.get_json("mode")) == mode
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        # as the embedded default (service.zenoh_config.apply_embedded_defaults)
        assert json.loads(cfg.get_json("transport/link/tx/queue/size/data")) == TX_DATA_BATCHES
        assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False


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


def test_systemd_unit_runs_serve_with_a_config_file() -> None:
    """The unit starts ``imu-aligner serve`` with a zenoh config, a store in its state directory and restart on failure."""
    unit = (ROOT / "deploy" / "imu-aligner.service").read_text(encoding="utf-8")
    assert "imu-aligner serve --zenoh-config" in unit and "StateDirectory=imu-aligner" in unit and "Restart=on-failure" in unit


def test_aligner_behind_a_router_in_client_mode(tmp_path: Path) -> None:
    """deploy/zenoh-client.json5: the aligner as a client of a router (here a Python session in
    router mode standing in for zenohd); a sensor, also a client of that router, gets attitude."""
    import msgpack

    from tests.conftest import ServiceProcess, client_config, free_port, get_replies, wait_for

    port = free_port()
    router_cfg = zenoh.Config()
    router_cfg.insert_json5("mode", '"router"')
    router_cfg.insert_json5("scouting/multicast/enabled", "false")
    router_cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(router_cfg)
    svc = ServiceProcess(tmp_path, extra=["--zenoh-config", str(ROOT / "deploy" / "zenoh-client.json5"), "--connect", f"tcp/127.0.0.1:{port}"])
    svc.endpoint = f"tcp/127.0.0.1:{port}"  # everyone talks to the router, not to the aligner
    svc.extra_listen = False
    sensor = None
    try:
        svc.start()
        sensor = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        wait_for(lambda: get_replies(sensor, "aligner/test/status", timeout_s=1.0), 20, what="the aligner reachable through the router")
        got: list[bytes] = []
        sub = sensor.declare_subscriber("imu/behind/attitude", lambda s: got.append(s.payload.to_bytes()))
        batch = {"v": 1, "seq": 0, "t": [0.0, 0.01], "acc": [[0.0, 0.0, 9.81]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2}
        wait_for(lambda: sensor.put("imu/behind/raw", msgpack.packb(batch)) or got, 20, interval_s=0.5, what="attitude through the router")
        assert msgpack.unpackb(got[0])["device"] == "behind"
        assert "mode=client" in svc.output()
        sub.undeclare()
    finally:
        if sensor is not None:
            sensor.close()
        svc.stop()
        router.close()


def test_aligner_behind_a_router_carries_on_after_the_router_restarts(tmp_path: Path) -> None:
    """The router goes away for 2 s and comes back on the same port: the aligner (a client, as
    in deploy/zenoh-client.json5) reconnects by itself and answers the same device's next
    batches, its status query too; nothing is restarted by hand."""
    import time

    import msgpack

    from tests.conftest import ServiceProcess, client_config, free_port, get_replies, wait_for

    port = free_port()

    def router() -> zenoh.Session:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        return zenoh.open(cfg)

    hub = router()
    svc = ServiceProcess(tmp_path, extra=["--zenoh-config", str(ROOT / "deploy" / "zenoh-client.json5"), "--connect", f"tcp/127.0.0.1:{port}"])
    svc.endpoint = f"tcp/127.0.0.1:{port}"
    svc.extra_listen = False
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
        sensors.append(zenoh.open(client_config(f"tcp/127.0.0.1:{port}")))
        sensor = sensors[0]
        wait_for(lambda: get_replies(sensor, "aligner/test/status", timeout_s=1.0), 20, what="the aligner reachable through the router")
        sensor.declare_subscriber("imu/roaming/attitude", lambda s: got.append(s.payload.to_bytes()))
        wait_for(lambda: put() or got, 20, interval_s=0.5, what="attitude through the router")
        hub.close()
        time.sleep(2.0)
        hub = router()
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
        hub.close()
