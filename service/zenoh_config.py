"""Building zenoh session configs: a json5 file (zenoh's own format) with explicit overrides."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh


def make_config(
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh config: the file first (if any), then each explicit option on top.

    Without a file, multicast scouting is switched off: every endpoint is explicit, and the
    aligner never announces itself on a network nobody asked it to join (ZENOH_NOTES.md).
    """
    if config_file is not None:
        cfg = zenoh.Config.from_file(str(config_file))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if mode is not None:
        cfg.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg
