"""MessagePack codec: bytes ⇄ validated models, failures as protocol errors."""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from schemas.errors import ProtocolError

ENCODING = "application/msgpack"
M = TypeVar("M", bound=BaseModel)

# pydantic's own error types that mean "wrong shape of a container"
_SHAPE_TYPES = {"too_short", "too_long", "list_type", "tuple_type"}
_OUR_CODES = {"bad_shape", "non_finite", "out_of_range", "non_monotonic_time", "too_large", "bad_request"}


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(message: dict[str, Any] | BaseModel) -> bytes:
    """Encode a map (or a model, dumped without unset optional fields) as MessagePack."""
    if isinstance(message, BaseModel):
        message = message.model_dump(exclude_none=False)
    return msgpack.packb(message, default=_default, use_bin_type=True)


def decode_map(payload: bytes) -> dict[str, Any]:
    """Decode MessagePack bytes to a map; anything else is ``decode_error``."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise ProtocolError("decode_error", f"payload is not valid MessagePack: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("decode_error", f"payload must be a MessagePack map, got {type(obj).__name__}")
    return obj


def error_from_validation(exc: ValidationError) -> ProtocolError:
    """Map the first pydantic error to a protocol code with field and reason."""
    first = exc.errors(include_url=False)[0]
    loc = ".".join(str(p) for p in first.get("loc", ()))
    etype = first.get("type", "")
    msg = first.get("msg", "")
    if etype in _OUR_CODES:
        code = etype
        text = msg
    elif etype in _SHAPE_TYPES:
        code = "bad_shape"
        text = f"{loc}: {msg}"
    else:
        code = "bad_request"
        text = f"{loc or 'message'}: {msg}"
    return ProtocolError(code, text, field=loc) if loc else ProtocolError(code, text)


def validate(model: type[M], obj: dict[str, Any]) -> M:
    """Validate a decoded map against a model; failures raise :class:`ProtocolError`."""
    if obj.get("v") != 1 or type(obj.get("v")) is not int:  # true == 1 in Python; not on the wire
        raise ProtocolError("bad_request", f"v: expected 1, got {obj.get('v')!r}", field="v")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise error_from_validation(exc) from None


def decode(model: type[M], payload: bytes) -> M:
    """Bytes → validated model, or :class:`ProtocolError`."""
    return validate(model, decode_map(payload))
