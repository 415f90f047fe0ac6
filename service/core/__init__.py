"""The estimators, calibration and per-device logic (no bus). Importing it checks that numba's
cache of the compiled kernels matches their sources (``kernel_cache``)."""

from service.core.kernel_cache import ensure_fresh

ensure_fresh()
