"""The estimators, calibration and per-device logic (no bus). Importing it checks that numba's
cache of the compiled kernels matches their sources (``kernel_cache``)."""

from service.core.kernel_cache import ensure_fresh

try:
    ensure_fresh()
except RuntimeError as err:  # nowhere to cache the kernels: numba would refuse each of them
    raise SystemExit(f"imu-aligner: {err}") from None
