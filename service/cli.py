"""``imu-aligner``: serve, simulate, replay, watch, wait, query, calibrate."""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import zenoh
from pydantic import ValidationError

from schemas.codec import decode_map, encode
from service.core.calibration import FIT_MODELS
from service.settings import DEFAULT_LISTEN, ServiceSettings
from service.stop import StopFlag
from service.zenoh_config import SessionOpenError, open_session

T = TypeVar("T")

log = logging.getLogger("imu_aligner")


def _client_session(args: argparse.Namespace) -> zenoh.Session:
    """The client command's session (``SessionOpenError``, which ``main`` prints in one line,
    when there is no router to connect to or an endpoint does not parse)."""
    return open_session(mode=args.mode, connect=args.connect, config_file=args.zenoh_config)


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help=f"zenoh endpoint to connect to (default {DEFAULT_LISTEN}); repeatable")
    p.add_argument("--mode", default="client", choices=["client", "peer"], help="zenoh session mode (default client)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE", help="zenoh json5 config file (options given here override it)")
    p.add_argument("--prefix", default="imu", help="device key prefix (default imu)")


def _positive(text: str) -> float:
    """A speed factor: a finite number above 0 (argparse's one-line error otherwise)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (0.0 < value < math.inf):
        raise argparse.ArgumentTypeError(f"not a number above 0: {text!r}")
    return value


def _fix_client(args: argparse.Namespace) -> None:
    if args.connect is None and args.zenoh_config is None:
        args.connect = [DEFAULT_LISTEN]


def _stop_on_signals() -> StopFlag:
    """A flag that SIGTERM and SIGINT set (a client command's way to end cleanly); not a
    ``threading.Event``, whose ``set`` a handler must not call (``StopFlag``)."""
    stop = StopFlag()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    return stop


# ----- serve ---------------------------------------------------------------------------
def _shard(text: str) -> tuple[int, int] | str:
    """``K/N`` → (K, N); ``auto`` stays."""
    if text == "auto":
        return text
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (for example 0/2), got {text!r}") from None
    return k, n


def _settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    settings = ServiceSettings.from_file(args.settings) if args.settings else ServiceSettings()
    data = settings.model_dump()
    for name in ("mode", "listen", "connect", "zenoh_config", "store", "instance", "imu_prefix", "aligner_prefix", "queue_batches", "gyro_bias_save_s", "forget_after_s", "max_devices", "shard"):
        value = getattr(args, name)
        if value is not None:
            data[name] = value
    for name in ("acc_noise_m_s2", "gyr_noise_rad_s", "mag_noise_uT", "acc_bias_m_s2", "default_filter", "default_frame", "max_gap_s", "init_window_s", "publish_rate_hz"):
        value = getattr(args, name)
        if value is not None:
            data["filter"][name] = value
    if args.auto_calibration:
        data["calibration"]["auto"] = True
    if args.zenoh_config is not None and args.listen is None:
        data["listen"] = []  # the file decides
    return ServiceSettings.model_validate(data)


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the aligner until SIGINT/SIGTERM."""
    from service.bus import AlignerService, ServiceStartError

    try:
        settings = _settings_from_args(args)
    except (ValidationError, OSError, ValueError) as err:  # a bad file or value: say which, no traceback
        print(f"imu-aligner serve: invalid settings: {err}", file=sys.stderr)
        return 2
    service = AlignerService(settings)
    signal.signal(signal.SIGTERM, lambda *_: service.request_stop())
    signal.signal(signal.SIGINT, lambda *_: service.request_stop())
    try:
        service.start()
    except ServiceStartError as err:
        print(f"imu-aligner serve: {err}", file=sys.stderr)
        service.stop()
        return 2
    extra: list[threading.Thread] = []
    stop = threading.Event()
    watch_sub = None
    if args.simulate:
        from clients.publish import format_attitude_row, run_simulated_fleet

        session = service._session  # the simulated phones share the aligner's own session
        assert session is not None  # noqa: S101 - set by start()
        latest: dict[str, dict[str, Any]] = {}
        watch_sub = session.declare_subscriber(f"{settings.imu_prefix}/*/attitude", lambda s: latest.__setitem__(str(s.key_expr), decode_map(s.payload.to_bytes())))

        def printer() -> None:
            while not stop.wait(1.0):
                for key in sorted(latest):
                    print(format_attitude_row(latest[key]), flush=True)

        extra.append(threading.Thread(target=run_simulated_fleet, args=(session, settings.imu_prefix, args.simulate, args.simulate_rate, 10, args.simulate_script, None, stop), daemon=True))
        extra.append(threading.Thread(target=printer, daemon=True))
        for th in extra:
            th.start()
    try:
        service.wait()
    finally:
        stop.set()
        for th in extra:
            th.join(timeout=5)
        if watch_sub is not None:
            watch_sub.undeclare()
        service.stop()
    return 0


# ----- simulate / replay ---------------------------------------------------------------
def cmd_simulate(args: argparse.Namespace) -> int:
    """Stream N simulated phones."""
    from clients.publish import run_simulated_fleet

    _fix_client(args)
    stop = _stop_on_signals()
    with _client_session(args) as session:
        time.sleep(0.3)  # let the session learn its subscribers before the first put
        run_simulated_fleet(session, args.prefix, args.devices, args.rate, args.batch, args.script, args.duration, stop, args.name_prefix, args.step_at, args.speed)
    return 0


def _read_recording(command: str, path: Path, read: Callable[[Path], T]) -> T | None:
    """``read(path)``, or None after one line on stderr naming the file and what is wrong
    with it (missing, unknown or broken)."""
    try:
        return read(path)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
        reason = str(err) if str(path) in str(err) else f"{path}: {err}"
        print(f"imu-aligner {command}: cannot read {reason}", file=sys.stderr)
        return None


def cmd_replay(args: argparse.Namespace) -> int:
    """Publish a real recording as RawBatches."""
    from clients.publish import publish_log
    from clients.recordings import load_recording

    _fix_client(args)
    rec = _read_recording("replay", args.path, load_recording)
    if rec is None:
        return 2
    device = args.device or "".join(c if c.isalnum() or c in "_.-" else "_" for c in rec.name)[:64]
    speed = None if args.as_fast_as_possible else args.speed
    with _client_session(args) as session:
        time.sleep(0.3)
        session.put(f"{args.prefix}/{device}/info", encode({"v": 1, "model": rec.name, "frame": rec.frame}))
        n = publish_log(session, f"{args.prefix}/{device}/raw", rec.t_s, rec.acc_m_s2, rec.gyr_rad_s, rec.mag_uT, args.batch, speed, frame=rec.frame)
        time.sleep(0.2)
    print(f"replayed {rec.name} as {device}: {len(rec.t_s)} samples in {n} batches ({rec.t_s[-1] - rec.t_s[0]:.1f} s of data)")
    return 0


# ----- watch / query / calibrate -------------------------------------------------------
def cmd_watch(args: argparse.Namespace) -> int:
    """Print attitude as it arrives."""
    from clients.publish import format_attitude_row

    _fix_client(args)
    stop = _stop_on_signals()
    count = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        print(format_attitude_row(decode_map(sample.payload.to_bytes())), flush=True)
        count[0] += 1
        if args.count and count[0] >= args.count:
            stop.set()

    with _client_session(args) as session:
        sub = session.declare_subscriber(f"{args.prefix}/{args.device}/attitude", on_sample)
        # short waits, so a signal delivered to one of zenoh's threads is still handled
        deadline = time.monotonic() + args.timeout if args.timeout else math.inf
        while not stop.wait(min(0.2, max(deadline - time.monotonic(), 0.0))) and time.monotonic() < deadline:
            pass
        sub.undeclare()
    return 0 if count[0] > 0 or not args.count else 1


def _aligned_line(att: dict[str, Any], state: dict[str, Any] | None) -> str:
    """One line for people when a device is first seen ``aligned``: time to align and the
    attitude with its 1-σ, degrees."""
    from clients.publish import last_attitude_deg

    (r, p, y), (sr, sp, sy) = last_attitude_deg(att)
    took = state.get("time_to_align_s") if state else None
    took_text = f"in {took:.2f} s of its data" if isinstance(took, int | float) else "(time to align not known)"
    yaw_note = "" if att.get("flags", {}).get("mag_calibrated") else "; magnetometer not calibrated, so yaw is not part of aligned"
    return f"{att['device']} aligned {took_text} at t={att['t'][-1]:.3f} s: roll {r:.2f}° ±{sr:.3f}°, pitch {p:.2f}° ±{sp:.3f}°, yaw {y:.2f}° ±{sy:.3f}° ({att['filter']}{yaw_note})"


def cmd_wait(args: argparse.Namespace) -> int:
    """Wait until every named device streams ``aligned`` attitude (what INS software waits for).

    Exit 0 once each has published an AttitudeBatch with ``status == "aligned"`` after this
    command started (a device that is not streaming is not aligned, whatever its last state
    said); 1 at the timeout, naming each device still waiting, the status it last had and the
    1-σ its last row published (what the aligner's thresholds are compared with); 2 for a name
    that is not a device name. One line on stderr says when its subscriptions are declared,
    after which no attitude published is missed."""
    from schemas.errors import ProtocolError
    from schemas.messages import valid_device

    bad = [d for d in args.devices if not valid_device(d)]
    if bad:
        print(f"imu-aligner wait: not device names (literal [A-Za-z0-9_.-]{{1,64}}, no wildcards): {', '.join(bad)}", file=sys.stderr)
        return 2
    _fix_client(args)
    stop = _stop_on_signals()
    lock = threading.Lock()
    last_status: dict[str, str] = {}
    last_sigma: dict[str, str] = {}
    newly_aligned: list[dict[str, Any]] = []
    waiting = set(args.devices)

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: record, nothing more
        try:
            att = decode_map(sample.payload.to_bytes())
            name, status = str(att["device"]), str(att["status"])
        except (ProtocolError, KeyError, TypeError):  # a message we cannot read is not alignment
            return
        sigma = _sigma_words(att)
        with lock:
            last_status[name] = status
            if sigma:
                last_sigma[name] = sigma
            if status == "aligned" and name in waiting:
                waiting.discard(name)
                newly_aligned.append(att)

    deadline = time.monotonic() + args.timeout if args.timeout > 0 else math.inf
    with _client_session(args) as session:
        subs = [session.declare_subscriber(f"{args.prefix}/{d}/attitude", on_sample) for d in args.devices]
        # what a script (or a test) that starts the devices after this command can wait for
        limit = f"up to {args.timeout:g} s" if args.timeout > 0 else "without a timeout"
        print(f"imu-aligner wait: listening for {', '.join(args.devices)} on {args.prefix}/<device>/attitude, {limit}", file=sys.stderr, flush=True)
        try:
            while not stop.is_set():
                with lock:
                    fresh, newly_aligned[:] = list(newly_aligned), []
                    done = not waiting
                for att in fresh:
                    state = None
                    for reply in session.get(f"{args.prefix}/{att['device']}/state", timeout=2.0):
                        if reply.ok is not None:
                            state = decode_map(reply.ok.payload.to_bytes())
                    print(_aligned_line(att, state), flush=True)
                if done or time.monotonic() >= deadline:
                    break
                stop.wait(min(0.1, max(deadline - time.monotonic(), 0.0)))
        finally:
            for sub_ in subs:
                sub_.undeclare()
    with lock:
        still = sorted(waiting)
    for name in still:
        heard = f"last status {last_status[name]}" + (f", {last_sigma[name]}" if name in last_sigma else "") if name in last_status else "no attitude heard"
        print(f"{name} not aligned after {args.timeout:g} s: {heard}", file=sys.stderr)
    return 0 if not still else 1


def _sigma_words(att: dict[str, Any]) -> str:
    """The 1-σ of an AttitudeBatch's last row, for a person: roll, pitch, yaw (°; yaw without a
    calibrated magnetometer is not compared with a threshold) and the gyro bias (°/s); "" for a
    batch that does not carry them."""
    from clients.publish import last_attitude_deg

    try:
        _, (roll, pitch, yaw) = last_attitude_deg(att)
        bias = ", ".join(f"{math.degrees(float(b)):.3f}" for b in att["gyro_bias_sigma"])
        calibrated = bool(att["flags"]["mag_calibrated"])
    except (KeyError, IndexError, TypeError, ValueError):
        return ""
    return f"1-σ roll {roll:.3f}°, pitch {pitch:.3f}°, yaw {yaw:.2f}°{'' if calibrated else ' (no calibrated magnetometer)'}, gyro bias {bias} °/s"


def _print_replies(replies: Any) -> int:
    status = 0
    got = 0
    for reply in replies:
        got += 1
        if reply.ok is not None:
            print(json.dumps({"key": str(reply.ok.key_expr), **decode_map(reply.ok.payload.to_bytes())}, indent=None, default=str))
        else:
            print(json.dumps({"error_reply": decode_map(reply.err.payload.to_bytes())}), file=sys.stderr)
            status = 2
    if got == 0:
        print("no reply (is the aligner running and reachable?)", file=sys.stderr)
        return 3
    return status


def cmd_query(args: argparse.Namespace) -> int:
    """Query state, calibration or status; prints one JSON line per reply."""
    _fix_client(args)
    if args.what == "status":
        selector = f"{args.aligner_prefix}/{args.target or '*'}/status" + ("?devices=true" if args.devices else "")
    else:
        selector = f"{args.prefix}/{args.target or '*'}/{args.what}"
    with _client_session(args) as session:
        return _print_replies(session.get(selector, timeout=args.timeout))


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Send a calibration command."""
    _fix_client(args)
    command: dict[str, Any] = {"v": 1, "action": args.action}
    if args.action == "fit":
        from clients.recordings import magnetometer_samples

        if args.samples is None:
            print("imu-aligner calibrate: fit needs --samples PATH (a recording whose magnetometer samples to fit)", file=sys.stderr)
            return 2
        mag = _read_recording("calibrate", args.samples, magnetometer_samples)
        if mag is None:
            return 2
        command.update(mag=mag.tolist(), store=not args.no_store)
        if args.model is not None:
            command["fit"] = args.model
    elif args.action == "rollback":
        if args.revision is None:
            print("imu-aligner calibrate: rollback needs --revision N (see query calibration DEVICE?history=true)", file=sys.stderr)
            return 2
        command["revision"] = args.revision
    with _client_session(args) as session:
        return _print_replies(session.get(f"{args.prefix}/{args.device}/calibration", payload=encode(command), timeout=args.timeout))


def _version() -> str:
    """``imu-aligner 0.1.0 (protocol v1; eclipse-zenoh 1.10.2, numba …, numpy …, Python …)``:
    what a bug report needs."""
    from importlib import metadata

    from service import __version__

    def of(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "?"

    runs_on = ", ".join(f"{d} {of(d)}" for d in ("eclipse-zenoh", "numba", "numpy"))
    return f"imu-aligner {__version__} (protocol v1; {runs_on}, Python {sys.version.split()[0]})"


class _PrintVersion(argparse.Action):
    """``--version`` on one line (argparse's own version action wraps it at the terminal's width)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string: str | None = None) -> None:
        print(_version())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (subcommands each with --help)."""
    parser = argparse.ArgumentParser(prog="imu-aligner", description="Attitude alignment service for IMUs and phones over Eclipse Zenoh.")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    parser.add_argument("--version", action=_PrintVersion, nargs=0, help="print the versions of imu-aligner, its protocol and what it runs on, and exit")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "serve", help="run the aligner", description="Run the aligner. Default: embedded zenoh router on tcp/127.0.0.1:7447, multicast scouting off, SQLite store in the user's data directory."
    )
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help=f"endpoint to listen on (default {DEFAULT_LISTEN}); repeatable")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help="endpoint to connect to (e.g. a zenohd router); repeatable")
    p.add_argument("--mode", default=None, choices=["router", "peer", "client"], help="zenoh mode (default router)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE", help="zenoh json5 config (zenoh's own format); options given here override it")
    p.add_argument("--settings", type=Path, default=None, metavar="FILE", help="settings file (.json or .toml), see README")
    p.add_argument("--store", type=Path, default=None, metavar="PATH", help="SQLite calibration store path")
    p.add_argument("--instance", default=None, help="instance name in aligner/{instance} (default: host name)")
    p.add_argument("--imu-prefix", default=None, help="device key prefix (default imu)")
    p.add_argument("--aligner-prefix", default=None, help="service key prefix (default aligner)")
    p.add_argument("--queue-batches", type=int, default=None, help="bounded batch queue size (default 10000)")
    p.add_argument("--gyro-bias-save-s", type=float, default=None, help="how often each device's well-known gyro bias is saved to the store, s (default 60; also on stop)")
    p.add_argument(
        "--shard",
        type=_shard,
        default=None,
        metavar="K/N|auto",
        help=(
            "serve only shard K of N (devices by CRC-32 of their name; run one instance per K, all with the same N), or 'auto': share "
            "the devices with every instance started with 'auto' on the bus, taking over a stopped or failed one's (give them one shared --store)"
        ),
    )
    p.add_argument("--max-devices", type=int, default=None, help="the most devices in memory; beyond, those silent for 10 s are forgotten, else a new one is refused (default 10000)")
    p.add_argument("--forget-after-s", type=float, default=None, help="forget a device silent this long, keeping its calibration, DeviceInfo and gyro bias, s (default 3600; 0: never)")
    p.add_argument("--acc-noise-m-s2", dest="acc_noise_m_s2", type=float, default=None, help="default accelerometer noise, 1-σ per sample, m/s²")
    p.add_argument("--gyr-noise-rad-s", dest="gyr_noise_rad_s", type=float, default=None, help="default gyroscope noise, 1-σ per sample, rad/s")
    p.add_argument("--mag-noise-uT", dest="mag_noise_uT", type=float, default=None, help="default magnetometer noise, 1-σ per sample, µT")
    p.add_argument(
        "--acc-bias-m-s2",
        dest="acc_bias_m_s2",
        type=float,
        default=None,
        help="default accelerometer bias left after calibration, 1-σ per axis, m/s²: the tilt it leaves (σ/g) enters the published covariance; 0 (default) leaves it out",
    )
    p.add_argument(
        "--default-filter", default=None, choices=["paper", "mekf"], help="estimator for devices that do not choose (default mekf, the quaternion error-state filter; paper: the paper's filter)"
    )
    p.add_argument("--default-frame", default=None, choices=["FRD", "FLU", "RFU"], help="body frame when neither batch nor DeviceInfo says (default RFU)")
    p.add_argument("--max-gap-s", type=float, default=None, help="time gap that degrades and re-initialises, s (default 0.5)")
    p.add_argument("--init-window-s", type=float, default=None, help="initial stationary gyro-drift window, s (default 0.5)")
    p.add_argument("--publish-rate-hz", type=float, default=None, metavar="HZ", help="decimate: at most HZ rows per second per device (each batch keeps its last row); default 0, every row")
    p.add_argument("--auto-calibration", action="store_true", default=None, help="automatic magnetometer calibration for every device (default off; DeviceInfo auto_calibration per device)")
    p.add_argument("--simulate", type=int, default=0, metavar="N", help="also run N simulated phones in this process and print their attitude once a second")
    p.add_argument("--simulate-rate", type=float, default=100.0, metavar="HZ", help="rate of the simulated phones (default 100 Hz)")
    p.add_argument("--simulate-script", default="static", help="motion of the simulated phones: static (they align), pitch_step, yaw_step, tumble, wave (default static)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("simulate", help="stream simulated phones", description="Stream N simulated phone-like devices as RawBatches.")
    _add_client_options(p)
    p.add_argument("--devices", type=int, default=1, help="number of devices (default 1)")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz (default 100)")
    p.add_argument("--batch", type=int, default=10, help="samples per batch (default 10)")
    p.add_argument("--script", default="static", help="static, pitch_step (30°), yaw_step (17°), tumble, wave (default static)")
    p.add_argument("--step-at", type=float, default=10.0, help="time of the scripted step, s (default 10)")
    p.add_argument("--duration", type=float, default=None, help="seconds to stream (default: until interrupted)")
    p.add_argument("--name-prefix", default="sim", help="device names are PREFIX0, PREFIX1, ... (default sim)")
    p.add_argument("--speed", type=_positive, default=1.0, help="stream this many times faster than real time, the same samples (default 1)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("replay", help="publish a real recording", description="Publish a BROAD .npz, a tyrex folder or an x-io .csv as RawBatches.")
    _add_client_options(p)
    p.add_argument("path", type=Path, help="recording path")
    p.add_argument("--device", default=None, help="device name (default: from the file name)")
    p.add_argument("--speed", type=_positive, default=1.0, help="replay speed factor (default 1 = real time)")
    p.add_argument("--as-fast-as-possible", action="store_true", help="do not pace by sample time")
    p.add_argument("--batch", type=int, default=10, help="samples per batch (default 10)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("watch", help="print attitude as it arrives", description="Print roll, pitch, yaw (degrees, 1-σ) and status for DEVICE or * (all).")
    _add_client_options(p)
    p.add_argument("device", nargs="?", default="*", help="device name or * (default *)")
    p.add_argument("--count", type=int, default=0, help="exit after this many messages (default: never)")
    p.add_argument("--timeout", type=float, default=0, help="exit after this many seconds (default: never)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser(
        "wait",
        help="wait until devices are aligned",
        description="Wait until every DEVICE streams aligned attitude (exit 0, one line each with its time to align and attitude), or exit 1 at --timeout naming those still waiting.",
    )
    _add_client_options(p)
    p.add_argument("devices", nargs="+", metavar="DEVICE", help="device names (literal)")
    p.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds, exit 1 (default 60; 0: never)")
    p.set_defaults(func=cmd_wait)

    p = sub.add_parser("query", help="query state, calibration or status", description="Query and print the replies as JSON lines.")
    _add_client_options(p)
    p.add_argument("what", choices=["state", "calibration", "status"])
    p.add_argument("target", nargs="?", default=None, help="device (state, calibration) or instance (status); default *")
    p.add_argument("--devices", action="store_true", help="status: include per-device counters")
    p.add_argument("--aligner-prefix", default="aligner", help="service key prefix (default aligner)")
    p.add_argument("--timeout", type=float, default=5.0, help="query timeout, s (default 5)")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser(
        "calibrate",
        help="send a calibration command",
        description="Send start, finish, cancel, reset, fit or rollback for DEVICE and print the reply (the resulting CalibrationRecord).",
    )
    _add_client_options(p)
    p.add_argument("device")
    p.add_argument("action", choices=["start", "finish", "cancel", "reset", "fit", "rollback"])
    p.add_argument("--samples", type=Path, default=None, metavar="PATH", help="fit: the recording whose raw magnetometer samples to fit (a tyrex folder, a BROAD .npz, an x-io .csv)")
    p.add_argument("--model", default=None, choices=FIT_MODELS, help="fit: this model instead of the one the evidence picks")
    p.add_argument("--no-store", action="store_true", help="fit: reply with the fit without storing it")
    p.add_argument("--revision", type=int, default=None, help="rollback: the stored revision to apply again")
    p.add_argument("--timeout", type=float, default=10.0, help="query timeout, s (default 10)")
    p.set_defaults(func=cmd_calibrate)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``imu-aligner`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except SessionOpenError as err:  # no router, an endpoint that does not parse: one line, exit 2
        print(f"imu-aligner {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
