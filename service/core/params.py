"""Settings every estimator shares: the device's sensor noise and the limits of its data."""

from __future__ import annotations

import math
from dataclasses import dataclass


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
    """

    acc_noise_m_s2: float = 0.02
    gyr_noise_rad_s: float = 0.005
    mag_noise_uT: float = 0.5
    max_gap_s: float = 0.5
    mag_norm_limit: float = 0.12
    mag_dip_limit_rad: float = math.radians(8.0)
    earth_field_min_uT: float = 15.0
    earth_field_max_uT: float = 100.0
