"""The service's per-batch pipeline without the bus: µs per batch for each stage.

    python benchmarks/pipeline.py [--batches 5000]

The hot path is what the aligner's worker runs for a plain, in-order RawBatch:
``Device.wire_from_payload``, RawBatch bytes to AttitudeBatch bytes through one compiled call.
The full path is what any other batch takes (a restart, another encoding, a calibration being
collected): ``decode`` (bytes → checked arrays, ``device.decode_batch``), then ``process+encode``
(``Device.process_to_wire``). ``state`` (the DeviceState map) is what one state query costs, not
a per-batch stage: the worker builds it only when asked. Static phone data at 200 Hz with a magnetometer on every sample; the first 10 % of
the batches warm up and are not counted. One device, one core; the bus's own cost is what
``load.py`` measures beside its pass-through.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.core.device import FILTERS, Device, DeviceDefaults, decode_batch  # noqa: E402


def payloads(batch: int, count: int, seed: int = 0) -> list[bytes]:
    """``count`` RawBatch payloads of ``batch`` samples: a phone lying still, noisy sensors."""
    rng = np.random.default_rng(seed)
    out = []
    t0 = 0.0
    for seq in range(count):
        t = t0 + np.arange(batch) * 0.005
        t0 = float(t[-1]) + 0.005
        acc = np.tile([0.1, 0.2, 9.8], (batch, 1)) + rng.normal(0.0, 0.01, (batch, 3))
        gyr = rng.normal(0.0, 0.002, (batch, 3))
        mag = np.tile([20.0, 3.0, -40.0], (batch, 1)) + rng.normal(0.0, 0.3, (batch, 3))
        out.append(msgpack.packb({"v": 1, "seq": seq, "t": t.tolist(), "acc": acc.tolist(), "gyr": gyr.tolist(), "mag": mag.tolist(), "frame": "RFU"}))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, default=5000)
    args = parser.parse_args()
    print("µs per batch (one device, this machine)")
    for name in FILTERS:
        for batch in (1, 10, 50):
            raw = payloads(batch, args.batches)
            warm = len(raw) // 10
            # the worker's path: one compiled call per plain, in-order batch
            dev = Device("bench", DeviceDefaults(filter=name))
            hot = 0.0
            for i, payload in enumerate(raw):
                a = time.perf_counter()
                done = dev.wire_from_payload(payload)
                b = time.perf_counter()
                if done is None:
                    raise SystemExit("the hot path declined a plain batch")
                if i >= warm:
                    hot += b - a
            # the full path (any other batch): decode, then process and encode
            dev = Device("bench", DeviceDefaults(filter=name))
            spent = np.zeros(3)
            for i, payload in enumerate(raw):
                a = time.perf_counter()
                arrays = decode_batch(payload)
                b = time.perf_counter()
                dev.process_to_wire(*arrays)
                c = time.perf_counter()
                dev.state()
                d = time.perf_counter()
                if i >= warm:
                    spent += (b - a, c - b, d - c)
            counted = len(raw) - warm
            hot_us = hot / counted * 1e6
            per = spent / counted * 1e6
            print(
                f"  {name:6s} batch {batch:3d}: hot path {hot_us:7.1f} µs ({hot_us / batch:5.2f} µs per sample)"
                f"  | full path: decode {per[0]:5.1f} + process+encode {per[1]:6.1f} µs  | a state query {per[2]:4.1f} µs"
            )


if __name__ == "__main__":
    main()
