"""msgpack <-> message models.

A message is a msgpack map of its fields. A numpy array field is a map
`{"__nd__": True, "dtype": "<f4", "shape": [...], "data": <raw bytes>}`, always
little-endian, decoded without copying (`np.frombuffer`, read-only).

Every problem with an incoming payload raises `MessageError` naming the field,
so a service can log it, count it and keep serving.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
PAYLOAD_FIELD = "<payload>"

# Plain numeric dtypes only: object, void or datetime arrays are refused.
ALLOWED_DTYPES = frozenset(
    {"|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8"}
)
MAX_ARRAY_NDIM = 4
_ARRAY_KEYS = frozenset({"__nd__", "dtype", "shape", "data"})

# Unpacking limits: a hostile payload must not turn 4 MiB into gigabytes of Python objects.
# Our messages hold a few dozen maps and lists; arrays travel as single bin blobs.
MAX_CONTAINERS = 1024
MAX_STR_LEN = 64 * 1024
MAX_LIST_LEN = 65536
MAX_MAP_LEN = 64

ModelT = TypeVar("ModelT", bound=BaseModel)


class MessageError(ValueError):
    """A payload that is not a valid message; `field` is the dotted field name or "<payload>"."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def encode(model: BaseModel, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> bytes:
    """Model -> msgpack bytes; refuses what a receiver would refuse as too large."""
    payload = msgpack.packb(model.model_dump(), default=_pack_array, use_bin_type=True)
    if len(payload) > max_bytes:
        raise MessageError(PAYLOAD_FIELD, f"{len(payload)} bytes, more than the {max_bytes} limit")
    return payload


def decode(payload: Any, model_cls: type[ModelT], *, max_bytes: int = MAX_PAYLOAD_BYTES) -> ModelT:
    """msgpack bytes (or anything with `to_bytes()`, e.g. zenoh.ZBytes) -> validated model."""
    data = _as_buffer(payload)
    if len(data) > max_bytes:
        raise MessageError(PAYLOAD_FIELD, f"{len(data)} bytes, more than the {max_bytes} limit")
    fields = _unpack(data, max_bytes)
    if not isinstance(fields, dict):
        raise MessageError(PAYLOAD_FIELD, f"expected a msgpack map, got {type(fields).__name__}")
    for name, value in fields.items():
        if isinstance(value, dict) and "__nd__" in value:
            fields[name] = _unpack_array(value, name)
    try:
        # Strict on the wire: "1.0" is not a float, 1.0 is not an int, 1 is not a bool.
        return model_cls.model_validate(fields, strict=True)
    except ValidationError as err:
        raise _first_problem(err) from None


def _as_buffer(payload: Any) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)
    if callable(to_bytes):
        return to_bytes()
    raise MessageError(PAYLOAD_FIELD, f"expected bytes, got {type(payload).__name__}")


def _unpack(data: bytes | bytearray | memoryview, max_bytes: int) -> Any:
    containers = 0

    def count_container(container: Any) -> Any:
        nonlocal containers
        containers += 1
        if containers > MAX_CONTAINERS:
            raise MessageError(PAYLOAD_FIELD, f"more than {MAX_CONTAINERS} maps and lists")
        return container

    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            list_hook=count_container,
            object_hook=count_container,
            max_bin_len=max_bytes,
            max_str_len=MAX_STR_LEN,
            max_array_len=MAX_LIST_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=0,  # no ext types in the protocol
        )
    except MessageError:
        raise
    except msgpack.ExtraData:
        raise MessageError(PAYLOAD_FIELD, "trailing bytes after the message") from None
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        detail = str(err) or type(err).__name__
        raise MessageError(PAYLOAD_FIELD, f"not valid msgpack ({detail})") from None


def _pack_array(obj: Any) -> dict[str, Any]:
    if not isinstance(obj, np.ndarray):
        raise TypeError(f"cannot encode {type(obj).__name__}")
    little = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
    return {
        "__nd__": True,
        "dtype": little.dtype.str,
        "shape": list(little.shape),
        "data": little.tobytes(),
    }


def _unpack_array(value: dict[str, Any], field: str) -> np.ndarray:
    if set(value) != _ARRAY_KEYS or value["__nd__"] is not True:
        raise MessageError(field, f"an array map has exactly the keys {sorted(_ARRAY_KEYS)}")
    dtype_str, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype_str, str) or dtype_str not in ALLOWED_DTYPES:
        raise MessageError(
            field, f"dtype {dtype_str!r} not allowed, use one of {sorted(ALLOWED_DTYPES)}"
        )
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_NDIM
        or not all(type(n) is int and n >= 0 for n in shape)
    ):
        raise MessageError(
            field,
            f"shape must be a list of at most {MAX_ARRAY_NDIM} non-negative ints, got {shape!r}",
        )
    if not isinstance(data, bytes):
        raise MessageError(field, f"array data must be msgpack bin, got {type(data).__name__}")
    dtype = np.dtype(dtype_str)
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise MessageError(
            field, f"{len(data)} data bytes, but dtype {dtype_str} x shape {shape} needs {expected}"
        )
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    return array.astype(dtype.newbyteorder("="), copy=False)  # no copy on little-endian hosts


def _first_problem(err: ValidationError) -> MessageError:
    problems = err.errors(include_url=False)
    first = problems[0]
    field = ".".join(str(part) for part in first["loc"]) or PAYLOAD_FIELD
    reason = first["msg"].removeprefix("Value error, ")  # pydantic's wrapper around our ValueErrors
    if len(problems) > 1:
        reason += f" (and {len(problems) - 1} more problem(s))"
    return MessageError(field, reason)
