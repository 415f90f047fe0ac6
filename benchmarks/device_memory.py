"""Memory one device costs the aligner in process, without the bus's share.

    python benchmarks/device_memory.py [--devices 2000]

Creates ``--devices`` ``Device`` objects with the service's shared defaults (as the aligner
does) for each estimator, then as many declared zenoh publishers, and prints the growth of the
process's resident memory per object (from /proc/self/status) and what tracemalloc counts per
``Device`` (Python allocations only). ``benchmarks/load.py`` reports the whole process under
load (queues, zenoh's routing state for every key) beside the pass-through's.
"""

from __future__ import annotations

import argparse
import gc
import socket
import subprocess
import sys
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from service.core.device import FILTERS, Device, DeviceDefaults  # noqa: E402
from service.zenoh_config import make_config  # noqa: E402


def _rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def devices(name: str, n: int) -> None:
    """One estimator's devices, in a process of their own (RSS growth is not shared)."""
    defaults = DeviceDefaults(filter=name)
    Device("warm", defaults)  # first-use allocations (numba, caches) are not a device's
    gc.collect()
    before = _rss_kb()
    keep = [Device(f"{name}{i}", defaults) for i in range(n)]
    gc.collect()
    rss = (_rss_kb() - before) / len(keep)
    tracemalloc.start()
    probe = [Device(f"probe{i}", defaults) for i in range(n // 4)]
    traced = tracemalloc.get_traced_memory()[0] / len(probe) / 1024
    tracemalloc.stop()
    print(f"  Device ({name:5s}): RSS {rss:5.1f} KB, Python allocations {traced:5.1f} KB", flush=True)


def publishers(n: int) -> None:
    """Declared publishers on a peer session of their own."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    session = zenoh.open(make_config(mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=None))
    gc.collect()
    before = _rss_kb()
    pubs = [session.declare_publisher(f"imu/dev{i}/attitude") for i in range(n)]
    gc.collect()
    print(f"  declared zenoh publisher: RSS {(_rss_kb() - before) / n:5.1f} KB")
    for pub in pubs:
        pub.undeclare()
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, default=2000)
    parser.add_argument("--only", default=None, help=argparse.SUPPRESS)  # one part, in a child process
    args = parser.parse_args()
    if args.only == "publishers":
        publishers(args.devices)
        return
    if args.only is not None:
        devices(args.only, args.devices)
        return
    print(f"per object, {args.devices} of each, each kind in a process of its own (KB = 1024 bytes)", flush=True)
    for part in (*FILTERS, "publishers"):
        subprocess.run([sys.executable, __file__, "--devices", str(args.devices), "--only", part], check=True)


if __name__ == "__main__":
    main()
