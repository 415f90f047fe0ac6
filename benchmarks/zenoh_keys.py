"""What zenoh 1.10 charges for a key it has not seen, the more publishers a session has declared.

    python benchmarks/zenoh_keys.py [--counts 0 1000 4000 8000]

Why the aligner declares a device's attitude publisher at its second batch, not its first
(``service/bus.py``, ``_Put``), and why ``max_devices`` bounds the devices one aligner holds.
One router session (as the aligner) on tcp/127.0.0.1 with a client session subscribed to
``imu/*/attitude``. At each count of publishers declared (``imu/p{i}/attitude``), reported:
wall time per ``declare_publisher`` of the last 1,000 declared before it (the cost of the
device that makes the count), per ``session.put`` to a key never used before (a device's
first AttitudeBatch without a publisher, or a diagnostic), and per ``put`` of a declared
publisher (a streaming device's batch). 100-byte payloads, 500 of each.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.load import _config, _free_port  # noqa: E402


def main() -> None:
    import zenoh

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[0, 1000, 4000, 8000], help="publishers declared before each measurement")
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    payload = b"x" * 100
    with zenoh.open(_config("router", endpoint, listen=True)) as router, zenoh.open(_config("client", endpoint, listen=False)) as client:
        client.declare_subscriber("imu/*/attitude", lambda _sample: None)
        time.sleep(0.5)
        pubs: list[zenoh.Publisher] = []
        fresh = 0
        print("publishers declared   declare_publisher µs   session.put, new key µs   publisher.put µs")
        for count in sorted(args.counts):
            declare_us = float("nan")
            while len(pubs) < count:
                batch = min(1000, count - len(pubs))
                t0 = time.perf_counter()
                pubs.extend(router.declare_publisher(f"imu/p{len(pubs) + i}/attitude") for i in range(batch))
                declare_us = (time.perf_counter() - t0) / batch * 1e6
            t0 = time.perf_counter()
            for _ in range(500):
                router.put(f"imu/n{fresh}/attitude", payload)
                fresh += 1
            put_new_us = (time.perf_counter() - t0) / 500 * 1e6
            put_pub_us = float("nan")
            if pubs:
                t0 = time.perf_counter()
                for pub in pubs[:500]:
                    pub.put(payload)
                put_pub_us = (time.perf_counter() - t0) / min(500, len(pubs)) * 1e6
            print(f"{count:>19d}   {declare_us:>20.1f}   {put_new_us:>23.1f}   {put_pub_us:>16.1f}", flush=True)


if __name__ == "__main__":
    main()
