"""msgpack codec for bus messages and the schema registry.

A payload is the msgpack map of a model's fields; arrays inside are described bytes (see
:mod:`telepick.messages.base`). The Zenoh encoding carries ``application/msgpack;<schema name>``
so that a receiver (or a recording) knows which model a payload is without decoding it.
"""

from __future__ import annotations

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


def encode(message: Message) -> bytes:
    """Serialise ``message`` to msgpack; arrays go in as raw bytes."""
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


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
        fields = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as error:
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


