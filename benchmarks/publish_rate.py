"""What decimation (``publish_rate_hz``) saves on the wire: AttitudeBatch bytes per device.

    python benchmarks/publish_rate.py [--rate 200] [--batch 10]

A simulated phone streams R Hz in batches of B samples through ``Device.process_to_wire``
(the bytes the aligner publishes) for 5 s, with every row published and decimated to 50 and
20 rows/s. Prints the mean AttitudeBatch size and the bytes per second one device costs every
subscriber of ``imu/*/attitude`` (a dashboard of 1,000 devices: a thousand times that).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.publish import simulated_phone  # noqa: E402
from clients.simulation import simulate  # noqa: E402
from service.core.device import Device, DeviceDefaults  # noqa: E402

DURATION_S = 5.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=200.0, help="sample rate, Hz (default 200)")
    parser.add_argument("--batch", type=int, default=10, help="samples per RawBatch (default 10)")
    args = parser.parse_args()
    rec = simulate(simulated_phone(0, args.rate), DURATION_S, "wave", seed=1)
    print(f"one phone, {args.rate:.0f} Hz in batches of {args.batch}, estimator mekf, {DURATION_S:.0f} s")
    print(f"{'publish_rate_hz':>15s} {'rows per batch':>14s} {'bytes per batch':>15s} {'kB/s per device':>15s}")
    for publish_hz in (0.0, 50.0, 20.0):
        dev = Device("phone-42", DeviceDefaults(filter="mekf", publish_rate_hz=publish_hz))
        size = batches = rows = 0
        for seq, i in enumerate(range(0, len(rec.t_s), args.batch)):
            sl = slice(i, i + args.batch)
            wire = dev.process_to_wire(seq, rec.frame, rec.t_s[sl], rec.acc_m_s2[sl], rec.gyr_rad_s[sl], rec.mag_uT[sl])
            size += len(wire)
            rows += len(msgpack.unpackb(wire)["t"])
            batches += 1
        label = "0 (every row)" if publish_hz == 0 else f"{publish_hz:.0f}"
        print(f"{label:>15s} {rows / batches:14.1f} {size / batches:15.0f} {size / DURATION_S / 1000:15.1f}")


if __name__ == "__main__":
    main()
