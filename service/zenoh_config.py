"""Building zenoh session configs: a json5 file (zenoh's own format) with explicit overrides."""

from __future__ import annotations

import json
import logging
import re
import resource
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
    max_devices: int | None = None,
) -> zenoh.Session:
    """``zenoh.open`` of ``make_config(...)`` (with ``apply_embedded_defaults`` when asked).
    ``max_devices``: the aligner's device cap. A router or peer session, which phones connect
    to, then gets ``sessions_for(max_devices)`` for the zenoh session limits a config file
    leaves at zenoh's defaults (``raise_session_limits``), and this process's soft limit of open
    files is raised to match (``raise_open_files``; a warning when the hard limit is lower). A
    client has one session: nothing is raised.

    Raises:
        SessionOpenError: the config or the session failed; one line, no zenoh internals.
    """
    try:
        cfg = make_config(mode=mode, listen=listen, connect=connect, config_file=config_file)
        if embedded_defaults:
            apply_embedded_defaults(cfg, max_devices or DEFAULT_MAX_DEVICES)
        if max_devices is not None and json.loads(cfg.get_json("mode")) != "client":
            _prepare_for_phones(cfg, max_devices, Path(config_file).read_text(encoding="utf-8") if config_file is not None else "")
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


DEFAULT_MAX_DEVICES = 10000  # the service's default --max-devices (settings.ServiceSettings)
# sessions a router aligner accepts beyond one per device: dashboards, INS software, operators'
# tools, the other members of a pool
SESSIONS_BESIDE_DEVICES = 1000
FILES_BESIDE_SESSIONS = 256  # open files an aligner needs beside its sessions' sockets: the store, logs, pipes
# zenoh's defaults for the two limits a router aligner raises to sessions_for(max_devices):
# - max_sessions: sessions in all; the 1,001st phone of a building, each with a session of
#   its own, could not connect to an aligner that holds 10,000 devices;
# - accept_pending: handshakes in progress at once; a restarted aligner's phones all come back
#   at once, and those refused retry with a back-off: 1,100 phones were all answered again
#   11-21 s after a restart with 100, 3-4 s with 11,000 (``benchmarks/reconnect.py``).
ZENOH_SESSION_LIMITS = {"transport/unicast/max_sessions": 1000, "transport/unicast/accept_pending": 100}


def sessions_for(max_devices: int) -> int:
    """The zenoh session limits for an aligner holding up to ``max_devices`` devices, each
    streaming from a session of its own (a phone), beside ``SESSIONS_BESIDE_DEVICES`` others."""
    return max_devices + SESSIONS_BESIDE_DEVICES


def raise_session_limits(cfg: zenoh.Config, max_devices: int, config_text: str = "") -> list[str]:
    """Each of ``ZENOH_SESSION_LIMITS`` that ``cfg`` leaves at zenoh's default becomes
    ``sessions_for(max_devices)``, unless the config file's text (``config_text``; json5 or
    YAML, comments aside) names it: a value a file sets is kept, zenoh's default too. Returns
    the keys raised."""
    text = re.sub(r"/\*.*?\*/", "", config_text, flags=re.DOTALL)
    text = "\n".join(line.split("//", 1)[0].split("#", 1)[0] for line in text.splitlines())
    raised = []
    for key, default in ZENOH_SESSION_LIMITS.items():
        named = re.search(rf"\b{key.rsplit('/', 1)[1]}\b", text) is not None
        if not named and json.loads(cfg.get_json(key)) == default:
            cfg.insert_json5(key, json.dumps(sessions_for(max_devices)))
            raised.append(key)
    return raised


def _prepare_for_phones(cfg: zenoh.Config, max_devices: int, config_text: str) -> None:
    """What a session that phones connect to needs: the session limits, and as many open files
    as sessions and ``FILES_BESIDE_SESSIONS`` more; logged."""
    log = logging.getLogger("imu_aligner")
    limit = sessions_for(max_devices)
    raised = raise_session_limits(cfg, max_devices, config_text)
    if raised:
        log.info("zenoh's %s raised from zenoh's defaults to %d (max_devices + %d)", " and ".join(raised), limit, SESSIONS_BESIDE_DEVICES)
    files = raise_open_files(limit + FILES_BESIDE_SESSIONS)
    if files < limit + FILES_BESIDE_SESSIONS:
        why = "fewer than max_devices=%d phones can connect; raise it (ulimit -Hn, systemd LimitNOFILE)"
        log.warning("this process may open at most %d files (its hard limit): " + why, files, max_devices)


def raise_open_files(wanted: int) -> int:
    """Raise this process's soft limit of open files towards ``wanted`` (a socket per zenoh
    session; the soft limit is often 1,024), as far as the hard limit allows; returns the soft
    limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < wanted:
        target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):  # a system with its own ceiling below the hard limit: keep the soft one
            pass
    return soft if soft != resource.RLIM_INFINITY else wanted


# zenoh's transmit queue for data, in 64 KB batches: room for a burst of AttitudeBatches (1,000
# devices' batches of 10 are 1.6 MB) before congestion control DROP drops any; zenoh's maximum
# (its default is 2 per priority)
TX_DATA_BATCHES = 16


def apply_embedded_defaults(cfg: zenoh.Config, max_devices: int = DEFAULT_MAX_DEVICES) -> None:
    """What the aligner's embedded default sets beyond zenoh's defaults (also written out in
    ``deploy/zenoh-embedded.json5``, for the default ``max_devices``):

    - the session limits (``ZENOH_SESSION_LIMITS``): ``sessions_for(max_devices)``;
    - the transmit queue for data: ``TX_DATA_BATCHES`` batches of 64 KB;
    - shared memory off. zenoh 1.x puts every message above 3 KB into a 16 MB shared-memory pool
      when both ends are on one host. The first such message cost an aligner 20-45 MB of
      resident memory, as much as 2,000 devices (``benchmarks/load.py``: at 1,000 devices ×
      batches of 50, 56 KB per device with it, 14-17 KB without it; latency and CPU the same
      within the runs' spread). Phones are never on the aligner's host, and an 8 KB
      AttitudeBatch copied over loopback costs microseconds. A router with it on also accepted
      only 351 client sessions from its own host here (1,100 with it off; probably the 8 MB
      limit of locked memory).
    """
    for key in ZENOH_SESSION_LIMITS:
        cfg.insert_json5(key, json.dumps(sessions_for(max_devices)))
    cfg.insert_json5("transport/link/tx/queue/size/data", json.dumps(TX_DATA_BATCHES))
    cfg.insert_json5("transport/shared_memory/enabled", "false")
