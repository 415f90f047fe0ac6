"""Load benchmark: D devices × R Hz × B samples per batch through the aligner, against the bus.

    python benchmarks/load.py                       # the sweep: devices 1, 10, 100, 1000 × batch 1, 10, 50
    python benchmarks/load.py --devices 100 --batch 1 --rate 200 --duration 5
    python benchmarks/load.py --overload            # overload and recovery

Processes: the aligner (``imu-aligner serve``, or the pass-through), the load generator and
the receiver (one process, two zenoh sessions, so that send and receive times share a clock),
and a bystander (below), all on tcp/127.0.0.1. The generator publishes pre-encoded RawBatches
paced in real time with congestion control BLOCK; the receiver subscribes to
``imu/*/attitude``.

Reported per run: offered and sustained samples/s in, attitude rows/s out, loss (by ``seq``:
share and count of batches never answered), latency put → AttitudeBatch receipt (p50, p99,
max) over the run after its first ``--warmup`` seconds, the server's CPU seconds per 1,000
samples (from /proc), its resident memory and the growth per device, and two columns that say
what the percentiles leave out:
- ``warm max``: the worst latency of the warm-up. Every device starts in the same 5 ms and is
  new to both sessions: a transient of tens (100 devices) to hundreds (1,000) of milliseconds
  that a building's phones, coming and going at random, never produce together.
- ``pause ms``: the longest pause a bystander saw (a process that only sleeps 5 ms at a time).
  This VM pauses whole for tens of milliseconds now and then, idle or not; a run such a pause
  falls in is not a figure of the software.
The same load is run against a pass-through (a process that only decodes each RawBatch and
re-puts it) so that each figure has the bus's own ceiling beside it, measured in the same run.
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.zenohd import DEPLOYED, ZENOHD_VERSION, Zenohd, zenohd_binary, zenohd_version  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(mode: str, endpoint: str, listen: bool) -> Any:
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    return cfg


def serve_cmd(endpoint: str, store: str | Path, instance: str, *extra: str, behind: bool = False) -> list[str]:
    """The command line of an aligner for a benchmark: ``imu-aligner serve`` listening on
    ``endpoint`` (``behind``: a client of the router there, deploy/zenoh-client.json5) with its
    own store and instance name, warnings only, ``extra`` appended."""
    bus = ["--zenoh-config", str(ROOT / "deploy" / "zenoh-client.json5"), "--connect", endpoint] if behind else ["--listen", endpoint]
    return [sys.executable, "-m", "service.cli", "--log-level", "WARNING", "serve", *bus, "--store", str(store), "--instance", instance, *extra]


def open_client(endpoint: str, within_s: float) -> Any:
    """A client session to a server subprocess that may still be starting (retried for
    ``within_s``)."""
    import zenoh

    deadline = time.monotonic() + within_s
    while True:
        try:
            return zenoh.open(_config("client", endpoint, listen=False))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def wait_status(session: Any, instance: str, within_s: float | None = None) -> None:
    """Until the aligner ``instance`` answers its status query (its queryables are up);
    ``RuntimeError`` if it has not within ``within_s`` (None: wait as long as it takes)."""
    deadline = None if within_s is None else time.monotonic() + within_s
    while not list(session.get(f"aligner/{instance}/status", timeout=1.0)):
        if deadline is not None and time.monotonic() > deadline:
            raise RuntimeError(f"the aligner {instance!r} did not answer its status query within {within_s:.0f} s")
        time.sleep(0.1)


def compile_kernels() -> None:
    """Compile (the first run on a machine, or after a kernel changed) or load the aligner's
    numba kernels in this process, before any aligner starts: they land in numba's on-disk
    cache, which every aligner the benchmark starts then loads in under a second. Without it
    the first run measures a compilation (about 35 s on 2 cores, the batches waiting in the
    aligner's queue) instead of the aligner."""
    from service.bus import _warm_up_kernels

    t0 = time.monotonic()
    _warm_up_kernels()
    took = time.monotonic() - t0
    if took > 2.0:
        print(f"(compiled the aligner's kernels first: {took:.0f} s; later runs load them from numba's cache)", file=sys.stderr, flush=True)


def passthrough_main(endpoint: str, behind: bool) -> None:
    """The bus's ceiling: decode every RawBatch (msgpack) and re-put it as the device's attitude
    (a router listening on ``endpoint``, or with ``behind`` a client of the router there)."""
    import zenoh

    from service.zenoh_config import apply_embedded_defaults

    cfg = _config("client", endpoint, listen=False) if behind else _config("router", endpoint, listen=True)
    apply_embedded_defaults(cfg)  # the aligner's own zenoh settings, so that the ceiling is its bus's
    session = zenoh.open(cfg)
    pubs: dict[str, Any] = {}

    def on_raw(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        msg = msgpack.unpackb(sample.payload.to_bytes())
        out_key = key[: -len("raw")] + "attitude"
        pub = pubs.get(out_key)
        if pub is None:
            pub = pubs[out_key] = session.declare_publisher(out_key)
        pub.put(msgpack.packb({"v": 1, "seq": msg["seq"], "t": msg["t"]}))

    sub = session.declare_subscriber("imu/*/raw", on_raw)
    gc.freeze()  # the same care as the aligner's (``AlignerService._warm_up``): no full passes over startup objects
    sys.stdout.write("started\n")
    sys.stdout.flush()
    sys.stdin.read()  # until the parent closes our stdin
    sub.undeclare()
    session.close()


# the bystander: sleeps 5 ms at a time until its stdin closes, then prints its longest extra
# wake-up delay in ms (at 1 ms it added about 0.3 ms to the aligner's p99 here). Under this
# benchmark's own load the scheduler delays it by up to ~8 ms (2 cores, more runnable threads);
# an idle C loop here saw single pauses of 29 and 88 ms in 120 s with nothing else running:
# the host's, counted only coarsely in /proc/stat's steal
_BYSTANDER = """
import sys, threading, time
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
worst, last = 0.0, time.perf_counter()
while not done.is_set():
    time.sleep(0.005)
    now = time.perf_counter()
    worst, last = max(worst, now - last - 0.005), now
print(worst * 1e3)
"""


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _settled_rss_kb(pid: int) -> int:
    """Resident memory once it stops growing (the aligner loads its compiled kernels in the
    background after start: measured earlier, that would count as per-device memory)."""
    last = _proc_rss_kb(pid)
    for _ in range(60):
        time.sleep(0.5)
        now = _proc_rss_kb(pid)
        if abs(now - last) < 256:
            return now
        last = now
    return last


def _proc_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@dataclass
class Result:
    server: str
    devices: int
    batch: int
    rate_hz: float
    offered_sps: float
    sent_sps: float
    rows_sps: float
    loss: float
    lost: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    cpu_us_per_sample: float
    rss_mb: float
    kb_per_device: float
    dropped: int
    pause_ms: float = float("nan")  # the bystander's longest extra wake-up delay during the run
    recovery_s: float = float("nan")  # from the overload's end to the tick after the last late batch
    caught_up_s: float = float("nan")  # from the overload's end to the first tick answered on time
    late_after: int = 0  # late or lost batches after catching up
    warmup_max_ms: float = float("nan")  # the worst latency of the warm-up (not in p50/p99/max)


def _payloads(devices: int, batch: int, rate_hz: float, duration_s: float) -> tuple[list[list[bytes]], int]:
    """Pre-encoded RawBatches per device: realistic static phone data, increasing t and seq."""
    from clients.publish import raw_batches, simulated_phone
    from clients.simulation import simulate

    n = int(duration_s * rate_hz)
    base = simulate(simulated_phone(0, rate_hz), duration_s, "wave", seed=1)
    out = []
    for d in range(devices):
        rows = [msgpack.packb(m) for m in raw_batches(base.t_s[:n], base.acc_m_s2[:n], base.gyr_rad_s[:n], base.mag_uT[:n], batch)]
        out.append(rows)
        if d == 0:
            per_device = len(rows)
    return out, per_device


def _paced_puts(pubs: list[Any], payloads: list[list[bytes]], first: int, count: int, period_s: float, sent_at: np.ndarray) -> None:
    """Put batches ``first .. first + count - 1`` of every device, one round per period, in real
    time; ``sent_at[d, k]`` gets the time of device d's k-th put of this call."""
    t0 = time.perf_counter()
    for k in range(count):
        wait = t0 + k * period_s - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        for d, pub in enumerate(pubs):
            sent_at[d, k] = time.perf_counter()
            pub.put(payloads[d][first + k])


def run_load(
    server: str,
    devices: int,
    batch: int,
    rate_hz: float,
    duration_s: float,
    extra: list[str] | None = None,
    calm: tuple[int, float] | None = None,
    warmup_s: float = 0.5,
    zenohd: Path | None = None,
    zenohd_config: Path = DEPLOYED,
) -> Result:
    """One run against ``server`` ("aligner" or "passthrough"). With ``calm`` = (devices, s),
    the load then falls to that many devices for that long, and ``recovery_s`` says how soon
    after the fall every batch was answered within 10 ms again (the backlog gone). Latency
    percentiles leave out the batches put in the first ``warmup_s`` (loss counts them).
    ``zenohd``: a zenohd binary; the run's router is then a zenohd of its own, and the server
    and the benchmark's sessions are its clients (the server's CPU and memory are its own, not
    the router's)."""

    tmp = tempfile.mkdtemp()
    hub = Zenohd(zenohd, Path(tmp), config=zenohd_config).start() if zenohd is not None else None
    endpoint = hub.endpoint if hub is not None else f"tcp/127.0.0.1:{_free_port()}"
    behind = hub is not None
    if server == "aligner":
        proc = subprocess.Popen(serve_cmd(endpoint, f"{tmp}/c.sqlite3", "load", *(extra or []), behind=behind), cwd=ROOT, stdin=subprocess.PIPE)
    else:
        cmd = [sys.executable, __file__, "--passthrough", endpoint, *(["--passthrough-behind"] if behind else [])]
        proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert proc.stdout is not None
        proc.stdout.readline()  # "started": its subscriber is declared (behind a router, open_client would not wait for it)
    try:
        return _measure(proc, server, endpoint, devices, batch, rate_hz, duration_s, calm, warmup_s)
    finally:
        if proc.poll() is None:  # a run that failed leaves no server behind
            proc.kill()
            proc.wait(10)
        if hub is not None:
            hub.stop()


def _measure(proc: subprocess.Popen[bytes], server: str, endpoint: str, devices: int, batch: int, rate_hz: float, duration_s: float, calm: tuple[int, float] | None, warmup_s: float) -> Result:
    import zenoh

    payloads, per_device = _payloads(devices, batch, rate_hz, duration_s)
    calm_devices, calm_s = calm if calm is not None else (0, 0.0)
    calm_payloads, calm_n = _payloads(calm_devices, batch, rate_hz, duration_s + calm_s) if calm_devices else ([], per_device)
    calm_n -= per_device
    pub_s = open_client(endpoint, 30.0)
    sub_s = zenoh.open(_config("client", endpoint, listen=False))
    if server == "aligner":
        wait_status(sub_s, "load")
    rss_empty = _settled_rss_kb(proc.pid)
    sent_at = np.zeros((devices, per_device))
    recv_at = np.zeros((devices, per_device))
    calm_sent = np.zeros((calm_devices, max(calm_n, 0)))
    calm_recv = np.zeros((calm_devices, max(calm_n, 0)))
    # the callback only notes the time and keeps the bytes: zenoh runs the callbacks one after
    # another, so decoding here would delay the receipt of every message behind it (by up to
    # 100 decodes for the last device of a tick); they are decoded after the run
    received: list[tuple[float, str, bytes]] = []

    def on_att(sample: zenoh.Sample) -> None:
        received.append((time.perf_counter(), str(sample.key_expr), sample.payload.to_bytes()))

    sub = sub_s.declare_subscriber("imu/*/attitude", on_att)
    # the receipts are 100,000s of tuples: the cyclic collector's full passes over them took up
    # to 19 ms here, during which this process neither puts nor notes receipts (seen as server
    # latency); nothing here makes cycles, so it stays off until the run's figures are taken
    gc.collect()
    gc.disable()
    pubs = [pub_s.declare_publisher(f"imu/dev{d}/raw", congestion_control=zenoh.CongestionControl.BLOCK) for d in range(devices)]
    bystander = subprocess.Popen([sys.executable, "-c", _BYSTANDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    cpu0 = _proc_cpu_s(proc.pid)
    period = batch / rate_hz
    t0 = time.perf_counter()
    _paced_puts(pubs, payloads, 0, per_device, period, sent_at)
    send_s = time.perf_counter() - t0
    flood_end = time.perf_counter()
    if calm_devices:
        _paced_puts(pubs[:calm_devices], calm_payloads, per_device, calm_n, period, calm_sent)
    # wait for the tail, at most 10 s after the last put
    last = time.perf_counter()
    expected = devices * per_device + calm_devices * max(calm_n, 0)
    while time.perf_counter() - last < 10.0:
        if len(received) >= expected:
            break
        time.sleep(0.05)
    cpu1 = _proc_cpu_s(proc.pid)
    pause_ms = float(bystander.communicate(timeout=10)[0])
    gc.enable()
    rss = _proc_rss_kb(proc.pid)
    dropped = 0
    if server == "aligner":
        for r in sub_s.get("aligner/load/status", timeout=2.0):
            if r.ok is not None:
                dropped = int(msgpack.unpackb(r.ok.payload.to_bytes())["batches_dropped"])
    sub.undeclare()
    rows = 0
    for now, key, payload in list(received):
        d = int(key.split("/")[1][3:])
        msg = msgpack.unpackb(payload)
        if msg["seq"] < per_device:
            recv_at[d, msg["seq"]] = now
        else:
            calm_recv[d, msg["seq"] - per_device] = now
        rows += len(msg["t"])
    elapsed = max(float(np.max(recv_at)) - t0, send_s)
    for p in pubs:
        p.undeclare()
    pub_s.close()
    sub_s.close()
    proc.stdin.close()  # type: ignore[union-attr]
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:  # reported, not hidden: the figures above stand
        print(f"warning: the {server} did not exit within 20 s of SIGTERM; killed", file=sys.stderr, flush=True)
        proc.kill()
        proc.wait(10)
    recovery_s = caught_up_s = float("nan")
    late_after = 0
    if calm_devices:
        late = (calm_recv <= 0) | (calm_recv - calm_sent > 0.010)  # lost, or answered after 10 ms
        late_tick = late.any(axis=0)
        # the queue is FIFO: the first tick whose batches all came back within 10 ms had no
        # backlog ahead of it (caught up); a later late batch is a pause, not backlog
        on_time = np.flatnonzero(~late_tick)
        if on_time.size:
            caught_up_s = float(np.min(calm_sent[:, on_time[0]]) - flood_end)
            late_after = int(np.count_nonzero(late[:, on_time[0] :]))
        late_k = np.flatnonzero(late_tick)
        first_ok = int(late_k[-1]) + 1 if late_k.size else 0
        if first_ok < calm_n:
            recovery_s = float(np.min(calm_sent[:, first_ok]) - flood_end)
    ok = recv_at > 0
    warm = min(int(np.ceil(warmup_s * rate_hz / batch)), per_device - 1)  # the warm-up's rounds
    lat = (recv_at - sent_at)[:, warm:][ok[:, warm:]] * 1e3
    warm_lat = (recv_at - sent_at)[:, :warm][ok[:, :warm]] * 1e3
    samples = devices * per_device * batch
    return Result(
        server=server,
        devices=devices,
        batch=batch,
        rate_hz=rate_hz,
        offered_sps=devices * rate_hz,
        sent_sps=samples / send_s,
        rows_sps=rows / elapsed,
        loss=1.0 - float(ok.mean()),
        lost=int(ok.size - np.count_nonzero(ok)),
        p50_ms=float(np.percentile(lat, 50)) if lat.size else float("nan"),
        p99_ms=float(np.percentile(lat, 99)) if lat.size else float("nan"),
        max_ms=float(np.max(lat)) if lat.size else float("nan"),
        cpu_us_per_sample=(cpu1 - cpu0) / max(samples, 1) * 1e6,
        rss_mb=rss / 1024.0,
        kb_per_device=(rss - rss_empty) / devices,
        dropped=dropped,
        pause_ms=pause_ms,
        recovery_s=recovery_s,
        caught_up_s=caught_up_s,
        late_after=late_after,
        warmup_max_ms=float(np.max(warm_lat)) if warm_lat.size else float("nan"),
    )


def _row(r: Result) -> str:
    return (
        f"{r.server:11s} {r.devices:5d} {r.batch:5d} {r.offered_sps:10.0f} {r.sent_sps:10.0f} {r.rows_sps:10.0f} {100 * r.loss:7.3f} {r.lost:6d} "
        f"{r.p50_ms:8.2f} {r.p99_ms:8.2f} {r.max_ms:8.1f} {r.cpu_us_per_sample:9.2f} {r.rss_mb:7.1f} {r.kb_per_device:8.1f} {r.dropped:7d} {r.warmup_max_ms:9.1f} {r.pause_ms:8.1f}"
    )


HEADER = (
    f"{'server':11s} {'dev':>5s} {'batch':>5s} {'offered/s':>10s} {'sent/s':>10s} {'rows/s':>10s} {'loss%':>7s} {'lost':>6s} "
    f"{'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'cpu µs/s':>9s} {'RSS MB':>7s} {'KB/dev':>8s} {'dropped':>7s} {'warm max':>9s} {'pause ms':>8s}"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--passthrough", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--passthrough-behind", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--zenohd-config", type=Path, default=DEPLOYED, help="with --behind-zenohd: zenohd's config file (default deploy/zenohd.json5; its listen endpoint is replaced)")
    parser.add_argument("--behind-zenohd", action="store_true", help="route every run through a zenohd of its own ($ZENOHD, PATH, ~/.cargo/bin), the aligner and the pass-through its clients")
    parser.add_argument("--devices", type=int, nargs="*", default=[1, 10, 100, 1000])
    parser.add_argument("--batch", type=int, nargs="*", default=[1, 10, 50])
    parser.add_argument("--rate", type=float, default=200.0, help="per-device sample rate, Hz (default 200)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds of load per run (default 5)")
    parser.add_argument("--filter", default="mekf", choices=["paper", "mekf"], help="the aligner's default estimator (default mekf, the service's default)")
    parser.add_argument("--warmup", type=float, default=0.5, help="seconds at the start of each run left out of the latency percentiles; their worst latency is the warm max column (default 0.5)")
    parser.add_argument("--overload", action="store_true", help="run the overload/recovery scenario instead of the sweep")
    args = parser.parse_args()
    if args.passthrough:
        passthrough_main(args.passthrough, args.passthrough_behind)
        return
    zenohd = zenohd_binary() if args.behind_zenohd else None
    if args.behind_zenohd and zenohd is None:
        parser.error(f"--behind-zenohd: zenohd not found ($ZENOHD, PATH, ~/.cargo/bin); cargo install zenohd --version {ZENOHD_VERSION} --locked")
    mp.set_start_method("spawn")
    compile_kernels()
    extra = ["--default-filter", args.filter]
    if args.overload:
        overload(args, extra, zenohd)
        return
    via = f"through {zenohd_version(zenohd).split(' built')[0]} serving {args.zenohd_config.name} (the server and this benchmark its clients)" if zenohd is not None else "the server the router"
    print(f"rate {args.rate:.0f} Hz per device, {args.duration:.0f} s per run, filter {args.filter}, {via}; cpu µs/s = server CPU µs per sample;")
    print(f"latency p50/p99/max after the first {args.warmup:.2f} s of each run; warm max = the worst latency in those first {args.warmup:.2f} s;")
    print("pause ms = the longest extra wake-up delay of a bystander process sleeping 5 ms at a time (this load delays it by up to ~8 ms; tens of ms is the host)")
    print(HEADER)
    for devices in args.devices:
        for batch in args.batch:
            for server in ("passthrough", "aligner"):
                print(_row(run_load(server, devices, batch, args.rate, args.duration, extra, warmup_s=args.warmup, zenohd=zenohd, zenohd_config=args.zenohd_config)), flush=True)


def overload(args: argparse.Namespace, extra: list[str], zenohd: Path | None) -> None:
    """Offer more than the aligner can take with a small queue; then report drops and recovery."""
    print("overload: 1000 devices × 200 Hz × batch 1 for 3 s with --queue-batches 2000 (whole batches dropped, the oldest first; a device below its share of the queue spared)")
    print(HEADER)
    r = run_load("aligner", 1000, 1, 200.0, 3.0, [*extra, "--queue-batches", "2000"], calm=(10, 3.0), warmup_s=args.warmup, zenohd=zenohd, zenohd_config=args.zenohd_config)
    print(_row(r), flush=True)
    print("then 10 devices × 200 Hz × batch 1 (under capacity) for 3 s:")
    print(f"  backlog gone (the first tick whose batches all came back within 10 ms) {r.caught_up_s:.2f} s after the overload ended")
    print(f"  every later batch within 10 ms from {r.recovery_s:.2f} s after it ({r.late_after} of {10 * round(3.0 * 200)} batches after catching up later than 10 ms or lost)")


if __name__ == "__main__":
    main()
