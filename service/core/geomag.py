"""Expected geomagnetic field from the World Magnetic Model (via pygeomag; no hand-typed coefficients)."""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from functools import lru_cache


@dataclass(frozen=True)
class ExpectedField:
    """WMM field at a place and time: total intensity (µT), inclination and declination (°)."""

    field_uT: float
    inclination_deg: float
    declination_deg: float


def decimal_year(when: _dt.datetime | None = None) -> float:
    """A UTC time as a decimal year, as the WMM wants it."""
    t = when or _dt.datetime.now(_dt.UTC)
    start = _dt.datetime(t.year, 1, 1, tzinfo=_dt.UTC)
    end = _dt.datetime(t.year + 1, 1, 1, tzinfo=_dt.UTC)
    return t.year + (t - start).total_seconds() / (end - start).total_seconds()


@lru_cache(maxsize=1)
def _model():  # type: ignore[no-untyped-def]
    from pygeomag import GeoMag

    return GeoMag()


def expected_field(lat_deg: float, lon_deg: float, alt_m: float = 0.0, year: float | None = None) -> ExpectedField:
    """WMM total intensity, inclination and declination at ``lat_deg``, ``lon_deg``, ``alt_m`` (WGS84)."""
    result = _model().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m / 1000.0, time=year if year is not None else decimal_year(), allow_date_outside_lifespan=True)
    return ExpectedField(field_uT=float(result.f) / 1000.0, inclination_deg=float(result.i), declination_deg=float(result.d))
