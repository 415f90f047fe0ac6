"""Building zenoh session configs: a json5 file (zenoh's own format) with explicit overrides."""

from __future__ import annotations

import json
import re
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


class SessionOpenError(RuntimeError):
    """A zenoh session could not be opened as asked (the message names the endpoints and
    zenoh's reason): a port in use, an endpoint that does not parse, no router to connect to."""


def zenoh_reason(err: Exception) -> str:
    """A zenoh error for people: the message alone, without the Rust source locations and the
    json5 parser's wrapping that zenoh adds to it."""
    text = str(err)
    inner = re.search(r'msg: "(.*?)", location', text)
    if inner:
        text = inner.group(1)
    return re.sub(r" at \S+\.rs:\d+\.?", "", text).strip()


def open_session(
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
    embedded_defaults: bool = False,
) -> zenoh.Session:
    """``zenoh.open`` of ``make_config(...)`` (with ``apply_embedded_defaults`` when asked).

    Raises:
        SessionOpenError: the config or the session failed; one line, no zenoh internals.
    """
    try:
        cfg = make_config(mode=mode, listen=listen, connect=connect, config_file=config_file)
        if embedded_defaults:
            apply_embedded_defaults(cfg)
        return zenoh.open(cfg)
    except zenoh.ZError as err:
        where = ", ".join(
            part
            for part in (
                f"config file {config_file}" if config_file is not None else "",
                f"mode {mode}" if mode is not None else "",
                f"listen {listen}" if listen else "",
                f"connect {connect}" if connect else "",
            )
            if part
        )
        raise SessionOpenError(f"cannot open the zenoh session ({where or 'zenoh defaults'}): {zenoh_reason(err)}") from None


# zenoh's transmit queue for data, in 64 KB batches: room for a burst of AttitudeBatches (1,000
# devices' batches of 10 are 1.6 MB) before congestion control DROP drops any; zenoh's maximum
# (its default is 2 per priority)
TX_DATA_BATCHES = 16


def apply_embedded_defaults(cfg: zenoh.Config) -> None:
    """What the aligner's embedded default sets beyond zenoh's defaults (also written out in
    ``deploy/zenoh-embedded.json5``):

    - the transmit queue for data: ``TX_DATA_BATCHES`` batches of 64 KB;
    - shared memory off. zenoh 1.x puts every message above 3 KB into a 16 MB shared-memory pool
      when both ends are on one host. The first such message cost an aligner 20-45 MB of
      resident memory, as much as 2,000 devices (``benchmarks/load.py``: at 1,000 devices ×
      batches of 50, 56 KB per device with it, 14-17 KB without it; latency and CPU the same
      within the runs' spread). Phones are never on the aligner's host, and an 8 KB
      AttitudeBatch copied over loopback costs microseconds.
    """
    cfg.insert_json5("transport/link/tx/queue/size/data", json.dumps(TX_DATA_BATCHES))
    cfg.insert_json5("transport/shared_memory/enabled", "false")
