"""The parts every message is made of: the envelope, the array map, and the validating readers of its fields.

`protocol/codec.py` and `protocol/payloads.py` build each message's encoder and decoder from these. A message is
one msgpack map: `schema_version`, `kind`, then the kind's fields (`pack`, `open_message`). An array is a map
{dtype: "<f4", shape: [..], data: <bin>} (`encode_array`, `decode_array`). Each field encoder writes one value
(`FieldEncoder`); each reader checks one field's type, range or shape and raises a `ProtocolError` subclass naming
the field and what is allowed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Collection, Mapping
from typing import Any

import msgpack
import numpy as np

from dcrl.core.envs.tasks import TaskSpec

from .messages import (
    SCHEMA_VERSION,
    InvalidArrayError,
    InvalidValueError,
    Limits,
    MalformedMessageError,
    MessageKind,
    MissingFieldError,
    NonFiniteValueError,
    OutOfRangeError,
    TooLargeError,
    UnknownFieldError,
    UnsupportedVersionError,
    WrongKindError,
)

WIRE_DTYPE = "<f4"
"""The only array dtype on the wire: little-endian IEEE 754 float32, whatever the sender's byte order."""
_FLOAT32_BYTES = 4

_ENVELOPE_FIELDS = ("schema_version", "kind")
_ARRAY_FIELDS = frozenset({"dtype", "shape", "data"})

# Service and instance names become key chunks (`dcrl/<run>/status/<service>/<instance>`), so they obey the same
# rule as run names; counter and metric names may also hold "." and "/" ("loss/critic"), as TensorBoard tags do.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
VALUE_NAME_PATTERN = re.compile(r"[A-Za-z0-9_./-]{1,128}")

Shape = tuple[int | None, ...]
"""An expected array shape; None marks a dimension whose size the decoder checks separately."""

FieldEncoder = Callable[[Any, str], Any]
"""How a field's value goes on the wire: (the value, where it is for an error message) -> its msgpack form."""


# ----------------------------------------------------------------------------------------------------- envelope


def pack(kind: MessageKind, fields: dict[str, Any]) -> bytes:
    """The message of `kind` with these fields, in this order, after the envelope."""
    message = {"schema_version": SCHEMA_VERSION, "kind": kind.value, **fields}
    return msgpack.packb(message, use_bin_type=True)


def open_message(payload: bytes, kind: MessageKind, field_names: Collection[str], limits: Limits) -> dict[str, Any]:
    """Parse the payload and check its envelope and exact field set; the fields' values are checked by the caller."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MalformedMessageError(f"a {kind} payload must be bytes, got {type(payload).__name__}")
    size = len(payload) if not isinstance(payload, memoryview) else payload.nbytes
    if size > limits.max_payload_bytes:
        raise TooLargeError(f"{kind} payload of {size} bytes; allowed: at most {limits.max_payload_bytes} bytes")
    message = _unpack(payload, kind, limits)
    if not isinstance(message, dict):
        raise MalformedMessageError(f"a {kind} message must be a msgpack map, got {type(message).__name__}")
    non_text_keys = [key for key in message if not isinstance(key, str)]
    if non_text_keys:
        raise MalformedMessageError(f"{kind} message has a non-string field name {non_text_keys[0]!r}")

    if "schema_version" not in message:
        raise MissingFieldError(f"{kind} message lacks 'schema_version'; allowed: the integer {SCHEMA_VERSION}")
    version = message["schema_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise MalformedMessageError(
            f"{kind} message has schema_version {version!r}; allowed: the integer {SCHEMA_VERSION}"
        )
    if version != SCHEMA_VERSION:
        raise UnsupportedVersionError(
            f"{kind} message has schema_version {version}; this code speaks only version {SCHEMA_VERSION} "
            "(every service of a run must run the same dcrl protocol version)"
        )
    if "kind" not in message:
        raise MissingFieldError(f"message lacks 'kind'; allowed: {kind.value!r} on this key")
    found_kind = message["kind"]
    if found_kind != kind.value:
        known = ", ".join(repr(k.value) for k in MessageKind)
        raise WrongKindError(f"message of kind {found_kind!r} where {kind.value!r} is expected (known kinds: {known})")

    expected = set(_ENVELOPE_FIELDS) | set(field_names)
    missing = [name for name in (*_ENVELOPE_FIELDS, *field_names) if name not in message]
    if missing:
        raise MissingFieldError(f"{kind} message lacks {missing}; a {kind} has exactly {sorted(expected)}")
    unknown = sorted(set(message) - expected)
    if unknown:
        raise UnknownFieldError(
            f"{kind} message has unknown fields {unknown}; a {kind} of schema_version {SCHEMA_VERSION} has exactly "
            f"{sorted(expected)}"
        )
    return message


def _unpack(payload: bytes | bytearray | memoryview, kind: MessageKind, limits: Limits) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=limits.max_payload_bytes,
            max_str_len=4 * limits.max_text_chars,  # UTF-8 takes at most 4 bytes per character
            max_array_len=1024,  # only array shapes are lists; their length is checked precisely later
            max_map_len=max(limits.max_weight_tensors, limits.max_counters, limits.max_actors, 16),
            max_ext_len=0,  # no extension types (timestamps included) belong to this contract
        )
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError) as error:
        # msgpack signals its length caps with a plain ValueError whose text reads "N exceeds max_xxx_len(M)".
        if "exceeds max_" in str(error):
            raise TooLargeError(f"{kind} payload exceeds a size cap: {error}") from None
        raise MalformedMessageError(
            f"{kind} payload is not a valid msgpack message: {type(error).__name__}: {error}"
        ) from None


# ----------------------------------------------------------------------------------------------- field encoders


def encode_fields(value: Any, fields: Mapping[str, FieldEncoder], where: str) -> dict[str, Any]:
    """The attributes of `value` named in `fields`, in their order, each written by its encoder."""
    return {name: encode(getattr(value, name), f"{where}.{name}") for name, encode in fields.items()}


def as_int(value: Any, where: str) -> int:
    return int(value)


def as_float(value: Any, where: str) -> float:
    return float(value)


def as_bool(value: Any, where: str) -> bool:
    return bool(value)


def as_is(value: Any, where: str) -> Any:
    return value


# ------------------------------------------------------------------------------------------------------- arrays


def encode_array(array: np.ndarray, where: str) -> dict[str, Any]:
    # Only float32 goes on the wire: a float64 array here is a bug at the sender, better caught before it is sent.
    if not isinstance(array, np.ndarray) or array.dtype.kind != "f" or array.dtype.itemsize != _FLOAT32_BYTES:
        found = array.dtype if isinstance(array, np.ndarray) else type(array).__name__
        raise InvalidArrayError(f"{where} must be a float32 numpy array to be sent, got {found}")
    little_endian = np.ascontiguousarray(array, dtype=WIRE_DTYPE)
    return {"dtype": WIRE_DTYPE, "shape": list(array.shape), "data": little_endian.tobytes()}


def read_array(fields: Mapping[str, Any], name: str, shape: Shape, limits: Limits) -> np.ndarray:
    kind = fields["kind"]
    return decode_array(fields[name], f"{kind}.{name}", shape, limits)


def decode_array(value: Any, where: str, shape: Shape | None, limits: Limits) -> np.ndarray:
    """A writable native float32 array from {dtype, shape, data}, all finite, with `shape`'s rank and fixed sizes
    (any shape for None: the caller compares it, as policy weights are compared with their template)."""
    if not isinstance(value, dict):
        raise InvalidArrayError(f"{where} must be an array map {{dtype, shape, data}}, got {type(value).__name__}")
    if set(value) != _ARRAY_FIELDS:
        raise InvalidArrayError(
            f"{where} has the fields {sorted(map(str, value))}; an array has exactly dtype, shape, data"
        )
    dtype, dims, data = value["dtype"], value["shape"], value["data"]
    if dtype != WIRE_DTYPE:
        raise InvalidArrayError(f"{where} has dtype {dtype!r}; allowed: {WIRE_DTYPE!r} (little-endian float32)")
    if not isinstance(dims, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims):
        raise InvalidArrayError(f"{where} has shape {dims!r}; allowed: a list of integers >= 0")
    if len(dims) > limits.max_array_dims:
        raise TooLargeError(f"{where} has {len(dims)} dimensions; allowed: at most {limits.max_array_dims}")
    # Every dimension is bounded, not only their product: a product of 0 ([0, 2**63]) would pass an element cap and
    # then make numpy's reshape raise its own error. Zeros count as 1 here, so no dimension can exceed the cap.
    if math.prod(max(size, 1) for size in dims) > limits.max_array_elements:
        raise TooLargeError(
            f"{where} has shape {tuple(dims)}; allowed: at most {limits.max_array_elements} elements, counting "
            "each dimension of size 0 as 1"
        )
    elements = math.prod(dims)
    if not isinstance(data, bytes):
        raise InvalidArrayError(f"{where}.data must be msgpack bin, got {type(data).__name__}")
    if len(data) != elements * _FLOAT32_BYTES:
        raise InvalidArrayError(
            f"{where}.data holds {len(data)} bytes; shape {tuple(dims)} of float32 needs {elements * _FLOAT32_BYTES}"
        )
    if shape is not None:
        check_shape(where, tuple(dims), shape)
    # astype copies: the result owns writable memory in native byte order instead of viewing the payload.
    array = np.frombuffer(data, dtype=WIRE_DTYPE).astype(np.float32).reshape(dims)
    if not np.isfinite(array).all():
        raise NonFiniteValueError(f"{where} holds NaN or infinity; allowed: finite float32 values")
    return array


def check_shape(where: str, dims: tuple[int, ...], shape: Shape) -> None:
    if len(dims) != len(shape) or any(wanted not in (None, size) for wanted, size in zip(shape, dims, strict=True)):
        allowed = tuple("any" if size is None else size for size in shape)
        raise InvalidArrayError(f"{where} has shape {dims}; allowed: {allowed}")


def check_range(where: str, array: np.ndarray, low: float, high: float) -> None:
    if array.size and not ((array >= low).all() and (array <= high).all()):
        raise OutOfRangeError(f"{where} spans [{array.min()}, {array.max()}]; allowed: {low} to {high}")


def check_goal_box(where: str, goals: np.ndarray, task: TaskSpec) -> None:
    low = np.asarray(task.goal_low, dtype=np.float32)
    high = np.asarray(task.goal_high, dtype=np.float32)
    if goals.size and not ((goals >= low).all() and (goals <= high).all()):
        raise OutOfRangeError(
            f"{where} has a goal outside the goal box of {task.env_id}; allowed: {task.goal_low} to {task.goal_high}"
        )


# ------------------------------------------------------------------------------------------------------ scalars


def read_integer(fields: Mapping[str, Any], kind: str, name: str, minimum: int) -> int:
    value = fields[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: an integer >= {minimum}")
    if value < minimum:
        raise OutOfRangeError(f"{kind}.{name} = {value}; allowed: an integer >= {minimum}")
    return value


def read_number(fields: Mapping[str, Any], kind: str, name: str, low: float, high: float) -> float:
    value = fields[name]
    # Integers are accepted for float fields: a client in another language may well write 1 for 1.0.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: a number from {low} to {high}")
    number = float(value)
    if not math.isfinite(number):
        raise NonFiniteValueError(f"{kind}.{name} = {number}; allowed: a finite number from {low} to {high}")
    if not low <= number <= high:
        raise OutOfRangeError(f"{kind}.{name} = {number}; allowed: {low} to {high} inclusive")
    return number


def read_boolean(fields: Mapping[str, Any], kind: str, name: str) -> bool:
    value = fields[name]
    if not isinstance(value, bool):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: true or false (msgpack bool)")
    return value


def read_name(fields: Mapping[str, Any], kind: str, name: str) -> str:
    value = fields[name]
    if not isinstance(value, str):
        raise MalformedMessageError(f"{kind}.{name} = {value!r}; allowed: a string of 1 to 64 of [A-Za-z0-9_-]")
    if not NAME_PATTERN.fullmatch(value):
        raise InvalidValueError(f"{kind}.{name} = {value[:80]!r}; allowed: 1 to 64 characters of [A-Za-z0-9_-]")
    return value


def decode_text(value: Any, where: str, limits: Limits) -> str:
    if not isinstance(value, str):
        raise MalformedMessageError(f"{where} = {value!r}; allowed: a string")
    if len(value) > limits.max_text_chars:
        raise TooLargeError(f"{where} has {len(value)} characters; allowed: at most {limits.max_text_chars}")
    return value


# ---------------------------------------------------------------------------------------------------------- maps


def decode_mapping(value: Any, where: str, max_entries: int) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise MalformedMessageError(f"{where} must be a map, got {type(value).__name__}")
    if len(value) > max_entries:
        raise TooLargeError(f"{where} has {len(value)} entries; allowed: at most {max_entries}")
    for key in value:
        if not isinstance(key, str):
            raise MalformedMessageError(f"{where} has a non-string key {key!r}")
    return value


def decode_scalar_map(value: Any, where: str, limits: Limits) -> dict[str, float]:
    entries = decode_mapping(value, where, limits.max_counters)
    result: dict[str, float] = {}
    for name in entries:
        if not VALUE_NAME_PATTERN.fullmatch(name):
            raise InvalidValueError(
                f"{where} has the name {name[:80]!r}; allowed: 1 to 128 characters of [A-Za-z0-9_./-]"
            )
        result[name] = read_number(entries, where, name, -math.inf, math.inf)
    return result
