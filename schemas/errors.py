"""Typed protocol errors, one code each (PROTOCOL.md "Errors")."""

from __future__ import annotations

from typing import Any

ERROR_CODES = (
    "bad_request",
    "unknown_device",
    "decode_error",
    "bad_shape",
    "non_finite",
    "non_monotonic_time",
    "too_large",
    "out_of_order",
    "insufficient_data",
    "poor_fit",
    "overloaded",  # project addition: a batch dropped by the overload policy (docs/PROTOCOL_NOTES.md)
    "store_error",  # project addition: the calibration store could not be written; nothing changed
    "out_of_range",  # project addition: a finite sample beyond any sensor's range (schemas.limits.SAMPLE_LIMITS)
)


class ProtocolError(Exception):
    """An error with a protocol code, a human message and context fields for the wire map."""

    def __init__(self, code: str, message: str, **context: Any) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.context = context

    def to_wire(self) -> dict[str, Any]:
        """The error map of PROTOCOL.md: ``{"v": 1, "error", "message", ...context}``."""
        out: dict[str, Any] = {"v": 1, "error": self.code, "message": self.message}
        out.update(self.context)
        return out
