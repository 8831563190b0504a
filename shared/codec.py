"""msgpack codec for bus messages and the schema registry.

A payload is the msgpack map of a model's fields; arrays inside are described bytes (see
:mod:`telepick.messages.base`). The Zenoh encoding carries ``application/msgpack;<schema name>``
so that a receiver (or a recording) knows which model a payload is without decoding it.
"""

from __future__ import annotations

import struct
import threading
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


_CONTAINERS = (dict, list, tuple, memoryview, bytearray)
_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's Packer, kept: a Packer allocates a 1 MiB buffer when it is made, and making
    one per message makes the allocator hand Zenoh fresh (page-faulting) memory for every put."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True, autoreset=False)
    return packer


def _chunks(fields: dict[str, Any]) -> list[Any]:
    """The msgpack encoding of ``fields`` as a few pieces: runs of packed small items, and large
    binaries as they are (views of the arrays, not yet copied).

    Small items accumulate in one Packer's buffer (a C call each, no bytes object per item);
    only a large binary cuts the run. Same bytes as ``msgpack.packb(fields)``.
    """
    packer = _packer()
    packer.reset()  # in case an earlier call failed half-way
    out: list[Any] = []
    _walk(fields, packer, out)
    out.append(packer.bytes())
    packer.reset()
    return out


def _walk(value: Any, packer: msgpack.Packer, out: list[Any]) -> None:
    # A module function, not a closure: a recursive closure refers to itself through its cell,
    # and that cycle would keep the message's arrays (views of a received payload) alive until
    # the cyclic garbage collector ran, so every received frame would land in fresh pages.
    kind = type(value)
    if kind is dict:
        packer.pack_map_header(len(value))
        for k, v in value.items():
            packer.pack(k)
            if type(v) in _CONTAINERS:
                _walk(v, packer, out)
            else:
                packer.pack(v)
    elif kind is list or kind is tuple:
        packer.pack_array_header(len(value))
        for v in value:
            _walk(v, packer, out)
    elif (kind is memoryview or kind is bytearray) and len(value) >= _LARGE_BIN:
        out.append(packer.bytes())
        packer.reset()
        out.append(_bin_header(len(value)))
        out.append(value)
    else:
        packer.pack(value)


def encode(message: Message, *, allocate: Callable[[int], bytearray] | None = None) -> bytes | bytearray:
    """Serialise ``message`` to msgpack; arrays go in as raw bytes (one copy, into the payload).

    ``allocate(size)`` lets a sender recycle payload buffers: writing into fresh pages costs
    page faults that, for a 1.5 MB frame, take longer than the copy itself.
    """
    fields = message.model_dump(mode="python")
    if not _has_arrays(type(message)):
        return msgpack.packb(fields, use_bin_type=True)
    chunks = _chunks(fields)
    size = sum(len(c) for c in chunks)
    payload = allocate(size) if allocate is not None else bytearray(size)
    # One memcpy per chunk through a memoryview of the buffer: a bytearray's own slice assignment
    # first copies a non-bytearray source into a temporary bytearray (two copies of each array).
    view = memoryview(payload)
    position = 0
    for chunk in chunks:
        end = position + len(chunk)
        view[position:end] = chunk
        position = end
    view.release()
    return payload


# msgpack type bytes -> (struct format, size): fixed-size numbers, and the length prefixes of
# bin / str / array / map.
_SIMPLE: dict[int, Any] = {0xC0: None, 0xC2: False, 0xC3: True}
_NUMBER = {
    0xCA: (">f", 4), 0xCB: (">d", 8),
    0xCC: (">B", 1), 0xCD: (">H", 2), 0xCE: (">I", 4), 0xCF: (">Q", 8),
    0xD0: (">b", 1), 0xD1: (">h", 2), 0xD2: (">i", 4), 0xD3: (">q", 8),
}  # fmt: skip
_LENGTH = {
    0xC4: (">B", 1), 0xC5: (">H", 2), 0xC6: (">I", 4),  # bin
    0xD9: (">B", 1), 0xDA: (">H", 2), 0xDB: (">I", 4),  # str
    0xDC: (">H", 2), 0xDD: (">I", 4),  # array
    0xDE: (">H", 2), 0xDF: (">I", 4),  # map
}  # fmt: skip
_ARRAY, _MAP = 0xDC, 0xDE
_unpack_from = struct.unpack_from


def _truncated() -> ValueError:
    return ValueError("payload is truncated")


def _read(view: memoryview, pos: int, end: int, depth: int) -> tuple[Any, int]:
    """One msgpack value at ``pos`` of ``view``: (value, position after it).

    Binaries come out as zero-copy memoryviews of ``view``. Used for large payloads only:
    msgpack's own unpacker copies every binary.
    """
    if pos >= end:
        raise _truncated()
    b = view[pos]
    pos += 1
    if b <= 0x7F:
        return b, pos
    if b >= 0xE0:
        return b - 0x100, pos
    if b <= 0x8F:
        n, kind = b & 0x0F, _MAP
    elif b <= 0x9F:
        n, kind = b & 0x0F, _ARRAY
    elif b <= 0xBF:
        stop = pos + (b & 0x1F)
        if stop > end:
            raise _truncated()
        return str(view[pos:stop], "utf-8"), stop
    elif b in _SIMPLE:
        return _SIMPLE[b], pos
    elif b in _NUMBER:
        fmt, size = _NUMBER[b]
        if pos + size > end:
            raise _truncated()
        return _unpack_from(fmt, view, pos)[0], pos + size
    elif b in _LENGTH:
        fmt, size = _LENGTH[b]
        if pos + size > end:
            raise _truncated()
        n = _unpack_from(fmt, view, pos)[0]
        pos += size
        if b <= 0xDB:  # bin or str
            stop = pos + n
            if stop > end:
                raise _truncated()
            return (view[pos:stop] if b <= 0xC6 else str(view[pos:stop], "utf-8")), stop
        kind = _ARRAY if b <= 0xDD else _MAP
    else:
        raise ValueError(f"unsupported msgpack type byte 0x{b:02x}")
    if depth >= 64:
        raise ValueError("payload nests too deeply")
    if kind == _ARRAY:
        items = []
        for _ in range(n):
            value, pos = _read(view, pos, end, depth + 1)
            items.append(value)
        return items, pos
    mapping = {}
    for _ in range(n):
        key, pos = _read(view, pos, end, depth + 1)
        if not isinstance(key, str | int):
            raise ValueError("map keys must be strings or integers")
        mapping[key], pos = _read(view, pos, end, depth + 1)
    return mapping, pos


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    if len(payload) < _LARGE_BIN:
        return msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    view = memoryview(payload).cast("B")
    value, pos = _read(view, 0, len(view), 0)
    if pos != len(view):
        raise ValueError(f"{len(view) - pos} bytes of extra data after the payload")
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


