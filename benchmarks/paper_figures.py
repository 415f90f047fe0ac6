"""The paper's tests on synthetic truth: prints the figures quoted in the closing note.

    python benchmarks/paper_figures.py

Static S5-like phone (Table 2), 30° pitch step, 17° yaw step, hard-iron fits, time to aligned.
"""

from __future__ import annotations

import numpy as np

from clients.simulation import SimulatedPhone, simulate
from schemas.messages import RawBatch
from service.core.calibration import MagCalibration, fit_hard_iron
from service.core.device import Device, DeviceDefaults, StoredCalibration
from service.core.measurements import tilt_from_accel
from service.core.paper_filter import PaperFilter, PaperFilterParams
from service.core.rotations import to_frd, wrap_angle


def run_filter(rec, phone):  # type: ignore[no-untyped-def]
    f = PaperFilter(PaperFilterParams(acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT))
    return f.process(rec.t_s, to_frd(rec.acc_m_s2, rec.frame), to_frd(rec.gyr_rad_s, rec.frame), to_frd(rec.mag_uT - phone.hard_iron_uT, rec.frame))


def main() -> None:
    phone = SimulatedPhone()
    r = phone.rate_hz
    print("paper estimator, synthetic Galaxy-S5-like phone (acc σ 0.0108 m/s², gyro σ 0.0025 rad/s, mag σ 0.3 µT, 100 Hz)")
    rec = simulate(phone, 60.0, "static", seed=11)
    out = run_filter(rec, phone)
    s = slice(int(5 * r), None)
    raw = np.degrees(tilt_from_accel(to_frd(rec.acc_m_s2, rec.frame))[1][s])
    filt = np.degrees(out.rpy_rad[s, 1])
    truth = np.degrees(rec.truth_rpy_rad[s, 1])
    ratio = filt.std() / raw.std()
    print(f"  static pitch: raw σ {raw.std():.4f}°, filtered σ {filt.std():.4f}°, ratio {ratio:.3f}")
    print(f"  static pitch mean error: filtered {filt.mean() - truth.mean():+.5f}°, raw {raw.mean() - truth.mean():+.5f}°")
    for script, axis, size, seed in (("pitch_step", 1, 30.0, 12), ("yaw_step", 2, 17.0, 13)):
        rec = simulate(phone, 60.0, script, seed=seed)
        out = run_filter(rec, phone)
        est = out.rpy_rad[:, axis]
        before, after = slice(int(10 * r), int(29 * r)), slice(int(35 * r), None)
        change = np.degrees(float(wrap_angle(est[after].mean() - est[before].mean())))
        print(f"  {size:.0f}° {script.split('_')[0]} step: recovered change {change:.4f}°, error {change - size:+.4f}°")
    rng = np.random.default_rng(7)
    for offset in (np.array([57.8, -73.7, 411.1]), np.array([-20.0, 35.0, 5.0])):
        d = rng.normal(size=(200, 3))
        raw_mag = offset + 47.0 * d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 0.4, (200, 3))
        cal = fit_hard_iron(raw_mag)
        err = cal.hard_iron_uT - offset
        print(f"  hard-iron fit, 200 samples, 0.4 µT noise, offset {offset.tolist()} µT:")
        print(f"    offset error {np.abs(err).max():.3f} µT (max axis), field error {cal.field_uT - 47.0:+.3f} µT, residual {cal.residual_uT:.3f} µT")
    from schemas.messages import DeviceInfo

    for name in ("paper", "mekf"):
        times = []
        for seed in range(10):
            rec = simulate(phone, 4.0, "static", seed=100 + seed)
            dev = Device("d", DeviceDefaults())
            hints = DeviceInfo(v=1, frame="RFU", acc_noise_m_s2=phone.acc_noise_m_s2, gyr_noise_rad_s=phone.gyr_noise_rad_s, mag_noise_uT=phone.mag_noise_uT, filter=name)
            dev.apply_info(hints)
            dev.set_calibration(StoredCalibration(MagCalibration("hard_iron", phone.hard_iron_uT.copy(), np.eye(3), 50.0), 1, 0.0), 1)
            for start in range(0, len(rec.t_s), 10):
                sl = slice(start, start + 10)
                dev.process(RawBatch(v=1, seq=start // 10, t=rec.t_s[sl], acc=rec.acc_m_s2[sl], gyr=rec.gyr_rad_s[sl], mag=rec.mag_uT[sl], frame=rec.frame))
            times.append(dev.state()["time_to_align_s"])
        print(f"  time to aligned, {name} (static, calibrated, 10 runs): {min(times):.2f}-{max(times):.2f} s")
    # the classic method: average N stationary samples until the same 1-σ thresholds hold
    sig_tilt_deg = float(np.degrees(phone.acc_noise_m_s2 / 9.80665))
    sig_bias_deg_s = float(np.degrees(phone.gyr_noise_rad_s))
    sig_yaw_deg = float(np.degrees(phone.mag_noise_uT / np.hypot(phone.field_ned_uT[0], phone.field_ned_uT[1])))
    n = max((sig_tilt_deg / 0.1) ** 2, (sig_bias_deg_s / 0.05) ** 2, (sig_yaw_deg / 2.0) ** 2)
    print(f"  time to the same thresholds by classic averaging (white noise only): {np.ceil(n) / phone.rate_hz:.2f} s ({int(np.ceil(n))} samples)")


if __name__ == "__main__":
    main()
