"""The service's per-batch pipeline without the bus: µs per batch for each stage.

    python benchmarks/pipeline.py [--batches 5000]

The stages are what the aligner's worker runs for every RawBatch: ``decode`` (bytes → checked
arrays, ``device.decode_batch``), ``process+encode`` (frame, calibration, estimator, thresholds
and the AttitudeBatch bytes, ``Device.process_to_wire``); ``state`` (the DeviceState map) is
what one state query costs, not a per-batch stage: the worker builds it only when asked. Static phone data at 200 Hz with a magnetometer on every sample; the first 10 % of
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
            dev = Device("bench", DeviceDefaults(filter=name))
            raw = payloads(batch, args.batches)
            warm = len(raw) // 10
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
            per = spent / (len(raw) - warm) * 1e6
            total = per[0] + per[1]
            print(f"  {name:6s} batch {batch:3d}: decode {per[0]:6.1f}  process+encode {per[1]:7.1f}  total {total:7.1f} µs  ({total / batch:5.2f} µs per sample)  | a state query {per[2]:4.1f} µs")


if __name__ == "__main__":
    main()
