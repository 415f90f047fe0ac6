"""What one zenoh ``put`` costs the caller, back to back and after some work.

    python benchmarks/put_spacing.py

Why the aligner's worker publishes a run's AttitudeBatches together (``service/bus.py``): a
put right after another finds zenoh's sender awake; a put after tens of µs of other work pays
for waking it. One publishing process (router mode, as the aligner) with 100 declared
publishers, one subscribing process (client), 480-byte payloads, tcp/127.0.0.1; rounds of 100
puts every 4 ms, as 100 devices at 250 Hz. Reported: wall time inside ``put`` per call, with
0, 10 and 30 µs of busy work before each put, and for groups of 10 puts after 300 µs of work.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.load import _config, _free_port  # noqa: E402

PUTS = 20000


def _subscriber(endpoint: str) -> None:
    import zenoh

    with zenoh.open(_config("client", endpoint, listen=False)) as session:
        session.declare_subscriber("bench/**", lambda _sample: None)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        sys.stdin.read()  # until the parent closes our stdin


def _busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def main() -> None:
    import zenoh

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(_config("router", endpoint, listen=True)) as session:
        sub = subprocess.Popen([sys.executable, __file__, "--subscriber", endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            assert sub.stdout is not None and sub.stdout.readline().strip() == b"ready"
            pubs = [session.declare_publisher(f"bench/d{i}/attitude", encoding=zenoh.Encoding("application/msgpack")) for i in range(100)]
            time.sleep(0.5)
            payload = b"x" * 480
            print(f"µs inside put per call, {PUTS} puts, 100 publishers")
            for gap_us in (0.0, 10.0, 30.0):
                inside = 0.0
                for k in range(PUTS):
                    _busy(gap_us)
                    a = time.perf_counter()
                    pubs[k % 100].put(payload)
                    inside += time.perf_counter() - a
                    if k % 100 == 99:
                        time.sleep(0.004)
                print(f"  one put after {gap_us:4.0f} µs of work: {inside / PUTS * 1e6:5.2f} µs")
            inside = 0.0
            for k in range(0, PUTS, 10):
                _busy(300.0)
                a = time.perf_counter()
                for j in range(10):
                    pubs[(k + j) % 100].put(payload)
                inside += time.perf_counter() - a
            print(f"  10 puts together after 300 µs of work: {inside / PUTS * 1e6:5.2f} µs per put")
        finally:
            if sub.stdin is not None:
                sub.stdin.close()
            sub.wait(timeout=10)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--subscriber":
        _subscriber(sys.argv[2])
    else:
        main()
