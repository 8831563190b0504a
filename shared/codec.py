"""msgpack codec for bus messages and the schema registry.

A payload is the msgpack map of a model's fields; arrays inside are described bytes (see
:mod:`telepick.messages.base`). The Zenoh encoding carries ``application/msgpack;<schema name>``
so that a receiver (or a recording) knows which model a payload is without decoding it.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from . import messages
from .errors import DecodeError
from .messages import Message

__all__ = [
    "MSGPACK",
    "decode",
    "decode_any",
    "encode",
    "encoding_for",
    "model_for_schema",
    "schema_of_encoding",
]

M = TypeVar("M", bound=Message)

MSGPACK = "application/msgpack"


def _all_models() -> dict[str, type[Message]]:
    found: dict[str, type[Message]] = {}
    stack: list[type[Message]] = [Message]
    while stack:
        cls = stack.pop()
        stack.extend(cls.__subclasses__())
        if cls.schema_name:
            other = found.setdefault(cls.schema_name, cls)
            if other is not cls:
                raise TypeError(f"{cls.__name__} and {other.__name__} share schema {cls.schema_name}")
    return found


def model_for_schema(schema_name: str) -> type[Message] | None:
    """The model registered under ``schema_name`` (imported models only), or None."""
    assert messages  # the import registers the built-in models
    return _all_models().get(schema_name)


def encoding_for(model: type[Message] | Message) -> str:
    """The Zenoh encoding string of a model's payloads."""
    return f"{MSGPACK};{model.schema_name}"


def schema_of_encoding(encoding: str) -> str | None:
    """The schema name in an encoding string, if it is one of ours."""
    prefix, _, schema = encoding.partition(";")
    return schema if prefix == MSGPACK and schema else None


# Binaries at least this large are not copied through msgpack's buffers: encoding joins them
# into the payload with one copy, decoding hands out views of the received bytes.
_LARGE_BIN = 16 * 1024
_packer = msgpack.Packer(use_bin_type=True)


def _has_arrays(model: type[Message]) -> bool:
    cached = model.__dict__.get("_telepick_has_arrays")
    if cached is None:
        cached = "ndarray" in repr(model.model_fields)  # array_field annotations name np.ndarray
        model._telepick_has_arrays = cached  # type: ignore[attr-defined]
    return bool(cached)


def _bin_header(size: int) -> bytes:
    if size < 1 << 8:
        return bytes((0xC4, size))
    if size < 1 << 16:
        return b"\xc5" + size.to_bytes(2, "big")
    return b"\xc6" + size.to_bytes(4, "big")


def _chunks(value: Any, out: list[Any]) -> None:
    if isinstance(value, dict):
        out.append(_packer.pack_map_header(len(value)))
        for k, v in value.items():
            out.append(_packer.pack(k))
            _chunks(v, out)
    elif isinstance(value, list | tuple):
        out.append(_packer.pack_array_header(len(value)))
        for v in value:
            _chunks(v, out)
    elif isinstance(value, memoryview | bytearray) and len(value) >= _LARGE_BIN:
        out.append(_bin_header(len(value)))
        out.append(value)
    else:
        out.append(_packer.pack(bytes(value) if isinstance(value, memoryview | bytearray) else value))


def encode(message: Message, *, allocate: Callable[[int], bytearray] | None = None) -> bytes | bytearray:
    """Serialise ``message`` to msgpack; arrays go in as raw bytes (one copy, into the payload).

    ``allocate(size)`` lets a sender recycle payload buffers: writing into fresh pages costs
    page faults that, for a 1.5 MB frame, take longer than the copy itself.
    """
    fields = message.model_dump(mode="python")
    if not _has_arrays(type(message)):
        return msgpack.packb(fields, use_bin_type=True)
    chunks: list[Any] = []
    _chunks(fields, chunks)
    size = sum(len(c) for c in chunks)
    payload = allocate(size) if allocate is not None else bytearray(size)
    # Slice assignment into one buffer: bytes.join is ~20x slower on memoryviews.
    position = 0
    for chunk in chunks:
        payload[position : position + len(chunk)] = chunk
        position += len(chunk)
    return payload


class _Reader:
    """A msgpack reader over received bytes whose binaries are zero-copy memoryviews.

    Only used for large payloads: msgpack's own unpacker copies every binary.
    """

    __slots__ = ("buf", "pos", "view")

    def __init__(self, payload: bytes | bytearray | memoryview) -> None:
        self.view = memoryview(payload).cast("B")
        self.buf = self.view
        self.pos = 0

    def _take(self, n: int) -> memoryview:
        start, end = self.pos, self.pos + n
        if end > len(self.view):
            raise ValueError("payload is truncated")
        self.pos = end
        return self.view[start:end]

    def _uint(self, n: int) -> int:
        return int.from_bytes(self._take(n), "big")

    def read(self, depth: int = 0) -> Any:
        if depth > 64:
            raise ValueError("payload nests too deeply")
        b = self._uint(1)
        if b <= 0x7F:
            return b
        if b >= 0xE0:
            return b - 0x100
        if 0x80 <= b <= 0x8F:
            return self._map(b & 0x0F, depth)
        if 0x90 <= b <= 0x9F:
            return [self.read(depth + 1) for _ in range(b & 0x0F)]
        if 0xA0 <= b <= 0xBF:
            return self._str(b & 0x1F)
        simple = {0xC0: None, 0xC2: False, 0xC3: True}
        if b in simple:
            return simple[b]
        if b in (0xC4, 0xC5, 0xC6):
            return self._take(self._uint({0xC4: 1, 0xC5: 2, 0xC6: 4}[b]))
        if b == 0xCA:
            return struct.unpack(">f", self._take(4))[0]
        if b == 0xCB:
            return struct.unpack(">d", self._take(8))[0]
        if 0xCC <= b <= 0xCF:
            return self._uint(1 << (b - 0xCC))
        if 0xD0 <= b <= 0xD3:
            return int.from_bytes(self._take(1 << (b - 0xD0)), "big", signed=True)
        if b in (0xD9, 0xDA, 0xDB):
            return self._str(self._uint({0xD9: 1, 0xDA: 2, 0xDB: 4}[b]))
        if b in (0xDC, 0xDD):
            return [self.read(depth + 1) for _ in range(self._uint(2 if b == 0xDC else 4))]
        if b in (0xDE, 0xDF):
            return self._map(self._uint(2 if b == 0xDE else 4), depth)
        raise ValueError(f"unsupported msgpack type byte 0x{b:02x}")

    def _str(self, n: int) -> str:
        return str(self._take(n), "utf-8")

    def _map(self, n: int, depth: int) -> dict[Any, Any]:
        out = {}
        for _ in range(n):
            k = self.read(depth + 1)
            if not isinstance(k, str | int):
                raise ValueError("map keys must be strings or integers")
            out[k] = self.read(depth + 1)
        return out


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    if len(payload) < _LARGE_BIN:
        return msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    reader = _Reader(payload)
    value = reader.read()
    if reader.pos != len(reader.view):
        raise ValueError(f"{len(reader.view) - reader.pos} bytes of extra data after the payload")
    return value


def decode(payload: bytes | bytearray | memoryview, model: type[M], *, encoding: str | None = None) -> M:
    """Decode ``payload`` into ``model``.

    Raises :class:`DecodeError` for anything that is not a valid payload of that model: bytes
    that are not msgpack, a truncated buffer, fields that fail validation, or an ``encoding``
    that names another schema.
    """
    if encoding is not None:
        schema = schema_of_encoding(encoding)
        if schema is not None and schema != model.schema_name:
            raise DecodeError(f"expected schema {model.schema_name}, payload says {schema}")
    try:
        fields = _unpack(payload)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError, UnicodeDecodeError) as error:
        raise DecodeError(f"{model.schema_name}: not a msgpack payload ({type(error).__name__}: {error})") from error
    if not isinstance(fields, dict):
        raise DecodeError(f"{model.schema_name}: payload is a {type(fields).__name__}, not a map")
    try:
        return model.model_validate(fields)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        raise DecodeError(
            f"{model.schema_name}: {where}: {first['msg']} ({error.error_count()} error(s))"
        ) from error


def decode_any(payload: bytes | bytearray | memoryview, encoding: str) -> Message:
    """Decode a payload whose model is named by its encoding."""
    schema = schema_of_encoding(encoding)
    model = model_for_schema(schema) if schema else None
    if model is None:
        raise DecodeError(f"no known schema in encoding {encoding!r}")
    return decode(payload, model)


