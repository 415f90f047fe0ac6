"""Settings every estimator shares: the device's sensor noise and the limits of its data."""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY_M_S2 = 9.80665  # standard gravity, m/s², every estimator's and check's


@dataclass
class SensorParams:
    """What belongs to the device, whichever estimator runs (DeviceInfo hints set the noise).

    Attributes:
        acc_noise_m_s2: accelerometer white noise per axis, 1-σ per sample, m/s².
        gyr_noise_rad_s: gyroscope white noise per axis, 1-σ per sample, rad/s.
        mag_noise_uT: magnetometer white noise per axis, 1-σ per sample, µT.
        max_gap_s: a gap between samples longer than this re-initialises the attitude, s.
        mag_norm_limit, mag_dip_limit_rad: magnetic disturbance limits: field strength (share
            of the reference: the calibrated strength, else learned) and dip angle (learned).
        earth_field_min_uT, earth_field_max_uT: the field strengths the Earth's can have (it is
            22-67 µT everywhere; the margin is the calibration gate's, settings
            ``[calibration]`` ``min_field_uT`` / ``max_field_uT``). A field outside is not the
            Earth's: an uncalibrated hard-iron offset (a phone's raw magnetometer can read
            hundreds of µT) or a magnet. It is then not used (``mag_disturbed``), nor learned
            as the reference, µT.
        acc_bias_m_s2: 1-σ per axis of the accelerometer's bias (the zero-g offset left after
            any calibration, and its drift), m/s². No estimator here estimates it: at rest a
            tilt δθ and a bias b look the same (the specific force reads g + b, so the vertical
            is off by b/g), so it bounds what leveling can reach. It enters only the published
            covariance (``mekf``: the tilt and, through the field's dip, the heading it pulls;
            ``paper``: roll and pitch). 0 (the default) leaves it out, so the covariance covers
            the sensors' noise alone; on the BROAD sensor at rest the specific force is
            0.06-0.27° off the true vertical, against a published 1-σ of 0.013-0.016°
            (``benchmarks/consistency.py --aligned``; docs/CONSISTENCY.md, "At rest").
    """

    acc_noise_m_s2: float = 0.02
    gyr_noise_rad_s: float = 0.005
    mag_noise_uT: float = 0.5
    max_gap_s: float = 0.5
    mag_norm_limit: float = 0.12
    mag_dip_limit_rad: float = math.radians(8.0)
    earth_field_min_uT: float = 15.0
    earth_field_max_uT: float = 100.0
    acc_bias_m_s2: float = 0.0
