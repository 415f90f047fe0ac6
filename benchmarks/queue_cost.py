"""What the worker's batch queue costs per batch, against the plain deque it replaced.

    python benchmarks/queue_cost.py

Two patterns, µs per push (and its share of pops), best of three runs of 300,000 pushes:
``calm``: 100 devices, every batch popped right after it came (the queue never holds more than
one); ``overload``: 1,000 devices pushing round robin into a full 10,000-batch queue, one pop
per 7 pushes, so nearly every push drops a batch (``FairQueue`` then picks whose).
"""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.fair_queue import FairQueue  # noqa: E402

KEYS = [f"imu/dev{d}/raw" for d in range(1000)]
N = 300_000


class _Fifo:
    """The queue before ``FairQueue``: one deque, the oldest batch dropped when full."""

    def __init__(self, cap: int) -> None:
        self.cap, self.q = cap, collections.deque[tuple[str, Any]]()

    def __bool__(self) -> bool:
        return bool(self.q)

    def push(self, key: str, item: Any) -> str | None:
        dropped = self.q.popleft()[0] if len(self.q) >= self.cap else None
        self.q.append((key, item))
        return dropped

    def pop(self) -> tuple[str, Any]:
        return self.q.popleft()


def calm(queue: Any) -> float:
    t0 = time.perf_counter()
    for i in range(N):
        queue.push(KEYS[i % 100], i)
        queue.pop()
    return (time.perf_counter() - t0) / N * 1e6


def overload(queue: Any) -> float:
    dropped: dict[str, int] = {}
    t0 = time.perf_counter()
    for i in range(N):
        d = queue.push(KEYS[i % 1000], i)
        if d is not None:
            dropped[d] = dropped.get(d, 0) + 1
        if i % 7 == 0 and queue:
            queue.pop()
    return (time.perf_counter() - t0) / N * 1e6


def main() -> None:
    print(f"{'queue':10s} {'calm µs/batch':>14s} {'overload µs/batch':>18s}")
    for name, make in (("deque", _Fifo), ("FairQueue", FairQueue)):
        c = min(calm(make(10_000)) for _ in range(3))
        o = min(overload(make(10_000)) for _ in range(3))
        print(f"{name:10s} {c:14.2f} {o:18.2f}")


if __name__ == "__main__":
    main()
