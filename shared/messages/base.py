"""The base every bus message derives from, and the array field type.

Arrays travel as described bytes: ``{"dtype": "<u2", "shape": [480, 640], "data": <bin>}``.
Encoding hands msgpack a ``memoryview`` of the array (no per-element work, one copy into the
packed buffer); decoding wraps the received bytes with ``numpy.frombuffer`` (no copy, the array
is read-only, which also keeps frozen messages honest).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, WithJsonSchema

__all__ = ["Message", "NDArray", "Pose", "Struct", "array_field", "array_from_wire", "array_to_wire"]

# A dimension of None accepts any length.
Shape = Sequence[int | None]

_ARRAY_JSON_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "A numpy array: raw little-endian bytes plus dtype and shape.",
    "properties": {
        "dtype": {"type": "string", "description": "numpy dtype string, e.g. '<f4'"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "binary"},
    },
    "required": ["dtype", "shape", "data"],
}


def array_to_wire(array: np.ndarray) -> dict[str, Any]:
    """Describe ``array`` as dtype + shape + a zero-copy view of its bytes."""
    # (np.ascontiguousarray would turn a 0-d array into a 1-d one.)
    contiguous = array if array.flags.c_contiguous else array.copy(order="C")
    if contiguous.dtype.byteorder == ">":
        contiguous = contiguous.astype(contiguous.dtype.newbyteorder("<"))
    return {
        "dtype": contiguous.dtype.str,
        "shape": list(contiguous.shape),
        "data": memoryview(contiguous).cast("B") if contiguous.size else b"",
    }


def array_from_wire(value: Any) -> np.ndarray:
    """Rebuild an array from its wire form without copying the bytes."""
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ValueError("array must be a mapping with exactly dtype, shape and data")
    dtype = np.dtype(value["dtype"])
    if dtype.hasobject:
        raise ValueError(f"object arrays are not allowed on the wire (dtype {dtype})")
    shape = tuple(int(n) for n in value["shape"])
    if any(n < 0 for n in shape):
        raise ValueError(f"negative dimension in shape {shape}")
    data = value["data"]
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError("array data must be bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise ValueError(f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _validator(dtype: np.dtype | None, shape: Shape | None):
    def validate(value: Any) -> np.ndarray:
        if isinstance(value, dict):
            array = array_from_wire(value)
        elif isinstance(value, np.ndarray):
            array = value
        else:
            array = np.asarray(value, dtype=dtype)
        if dtype is not None and array.dtype != dtype:
            if array.dtype.kind != dtype.kind or array.dtype.itemsize != dtype.itemsize:
                raise ValueError(f"expected dtype {dtype}, got {array.dtype}")
            array = array.astype(dtype)  # same kind and size, only byte order differs
        if shape is not None:
            if array.ndim != len(shape) or any(
                want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
            ):
                raise ValueError(f"expected shape {tuple(shape)}, got {array.shape}")
        return array

    return validate


def array_field(dtype: Any = None, shape: Shape | None = None) -> Any:
    """An ndarray field type with an optional fixed dtype and shape (None = any length)."""
    want = np.dtype(dtype) if dtype is not None else None
    return Annotated[
        np.ndarray,
        PlainValidator(_validator(want, shape)),
        PlainSerializer(array_to_wire, when_used="always"),
        WithJsonSchema(_ARRAY_JSON_SCHEMA),
    ]


NDArray = array_field()
# A rigid transform as a 4x4 homogeneous matrix; named `<to>_from_<from>` where it is used.
Pose = array_field(np.float64, (4, 4))


class Struct(BaseModel):
    """A frozen value with no extra fields; compares arrays by value (nested parts use it)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    def __eq__(self, other: object) -> bool:
        # pydantic compares fields with ==, which is ambiguous for arrays.
        if type(self) is not type(other):
            return NotImplemented
        return all(
            _values_equal(getattr(self, name), getattr(other, name)) for name in type(self).model_fields
        )

    __hash__ = None  # type: ignore[assignment]


class Message(Struct):
    """Base of every payload on the bus: frozen, no extra fields, stamped, framed.

    ``schema_name`` names the payload's schema and version (``"<service>.<Model>/<version>"``);
    it goes into the Zenoh encoding and becomes the MCAP schema name, so a reader can tell
    which model decodes a payload without opening it.
    """

    schema_name: ClassVar[str] = ""

    stamp_nanos: int = Field(ge=0, description="Time the content refers to, ns since the epoch")
    frame_id: str = Field(default="world", description="Frame the content is expressed in")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("schema_name")
        if name and ("/" not in name or not name.rsplit("/", 1)[1].isdigit()):
            raise TypeError(f"{cls.__name__}.schema_name must end with '/<version>', got {name!r}")


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
        )
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # NaN == NaN for round-trip purposes
    return bool(a == b)
