"""The deploy files are what the README says: loadable by zenoh and by our settings."""

from __future__ import annotations

import json

import zenoh

from service.settings import ServiceSettings
from tests.conftest import ROOT


def test_zenoh_configs_load_with_their_modes() -> None:
    """Both json5 files parse in zenoh itself, with scouting off and the documented mode."""
    for name, mode in (("zenoh-embedded.json5", "router"), ("zenoh-client.json5", "client")):
        cfg = zenoh.Config.from_file(str(ROOT / "deploy" / name))
        assert json.loads(cfg.get_json("mode")) == mode
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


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
