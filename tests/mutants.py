"""Damaged copies of a payload, for the tests that feed the compiled decoder what the wire can
carry: every truncation, then random byte replacements, insertions and deletions, biased
towards MessagePack's type bytes (containers, strings, nil, numbers of every width), so that a
damaged payload often still parses as something.

    python -m tests.mutants SEED   # decode every mutant of the test payloads; prints the count

(the form ``test_schemas`` runs under ``NUMBA_BOUNDSCHECK=1``: an index outside an array then
raises instead of reading memory that is not the payload's)."""

from __future__ import annotations

import sys
from collections.abc import Iterator

import msgpack
import numpy as np

TYPE_BYTES = (0x00, 0x01, 0x7F, 0x80, 0x8F, 0x90, 0x93, 0x9F, 0xA0, 0xBF, 0xC0, 0xC2, 0xC3, 0xCA, 0xCB, 0xCC, 0xCD, 0xCE, 0xCF, 0xD0, 0xD3, 0xD9, 0xDA, 0xDC, 0xDD, 0xDE, 0xDF, 0xE0, 0xFF)

# plain RawBatches in the encodings senders use: float64 with nil magnetometer rows and a frame,
# integers of several widths in another key order, float32 with a nil magnetometer
PAYLOADS = (
    msgpack.packb({"v": 1, "seq": 3, "t": [0.0, 0.01], "acc": [[0.0, 0.0, 9.81], [0.0, 0.1, 9.8]], "gyr": [[0.001, 0.0, 0.0], [0.0, 0.002, 0.0]], "mag": [None, [20.0, 5.0, -40.0]], "frame": "RFU"}),
    msgpack.packb({"seq": 70000, "gyr": [[0, -1, 200]] * 3, "v": 1, "t": [1, 2, 3], "acc": [[-40000, 40000, 9]] * 3}),
    msgpack.packb({"v": 1, "seq": 5, "t": [0.5, 1], "acc": [[0.0, 0.0, 9.8]] * 2, "gyr": [[0.0, 0.0, 0.0]] * 2, "mag": None}, use_single_float=True),
)


def mutants(payload: bytes, rng: np.random.Generator, n: int, truncations: bool = True) -> Iterator[bytes]:
    """Every proper prefix of ``payload`` (when ``truncations``), then ``n`` copies with one to
    three bytes replaced, inserted or deleted."""
    if truncations:
        for i in range(len(payload)):
            yield payload[:i]
    for _ in range(n):
        a = bytearray(payload)
        kind = int(rng.integers(3))
        for _ in range((1, 1, 2, 3)[int(rng.integers(4))]):
            i = int(rng.integers(len(a)))
            v = TYPE_BYTES[int(rng.integers(len(TYPE_BYTES)))] if rng.random() < 0.6 else int(rng.integers(256))
            if kind == 0:
                a[i] = v
            elif kind == 1:
                a.insert(i, v)
            elif len(a) > 1:
                del a[i]
        yield bytes(a)


def main() -> None:
    from service.core.wire_kernel import OK, decode_raw

    rng = np.random.default_rng(int(sys.argv[1]))
    accepted = total = 0
    for payload in PAYLOADS:
        for m in mutants(payload, rng, 3000):
            total += 1
            accepted += decode_raw(np.frombuffer(m, dtype=np.uint8))[0] == OK
    print(total, accepted)


if __name__ == "__main__":
    main()
