"""Codec round trips and malformed payloads."""

from __future__ import annotations

import gc
import weakref

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from telepick import codec
from telepick.errors import DecodeError
from telepick.messages import (
    CameraIntrinsics,
    Detection,
    Detections,
    JointState,
    Message,
    NDArray,
    PointCloud,
    RGBDFrame,
    Trajectory,
)


class AnyArray(Message):
    """A test-only model with an array of any dtype and shape."""

    schema_name = "test.AnyArray/1"
    values: NDArray  # type: ignore[valid-type]


DTYPES = st.sampled_from(["u1", "i1", "u2", "i2", "<u4", "<i4", "<i8", "<f4", "<f8", ">f8", ">i4", "?", "<c8"])


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(dtype=DTYPES, shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=40)))
def test_any_array_round_trips(values: np.ndarray) -> None:
    message = AnyArray(stamp_nanos=1, values=values)
    decoded = codec.decode(codec.encode(message), AnyArray)
    assert decoded.values.shape == values.shape
    assert decoded.values.dtype == values.dtype.newbyteorder("<") or decoded.values.dtype == values.dtype
    np.testing.assert_array_equal(decoded.values, values)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 70_000),
    with_colours=st.booleans(),
    with_normals=st.booleans(),
    stamp=st.integers(0, 2**63 - 1),
    frame=st.text(max_size=20),
)
def test_point_cloud_round_trips(n: int, with_colours: bool, with_normals: bool, stamp: int, frame: str) -> None:
    rng = np.random.default_rng(n)
    cloud = PointCloud(
        stamp_nanos=stamp,
        frame_id=frame,
        points=rng.normal(size=(n, 3)).astype(np.float32),
        colours=rng.integers(0, 255, (n, 3), dtype=np.uint8) if with_colours else None,
        normals=rng.normal(size=(n, 3)).astype(np.float32) if with_normals else None,
    )
    assert codec.decode(codec.encode(cloud), PointCloud) == cloud


@settings(max_examples=20, deadline=None)
@given(h=st.integers(1, 120), w=st.integers(1, 160), prior=st.booleans())
def test_rgbd_frame_round_trips_without_copying(h: int, w: int, prior: bool) -> None:
    rng = np.random.default_rng(h * w)
    frame = RGBDFrame(
        stamp_nanos=5,
        frame_id="wrist",
        sequence=3,
        colour=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        depth=rng.integers(0, 65535, (h, w), dtype=np.uint16),
        depth_scale=1000.0,
        intrinsics=CameraIntrinsics(width=w, height=h, fx=500, fy=500, cx=w / 2, cy=h / 2),
        world_from_camera=np.eye(4) if prior else None,
    )
    payload = bytes(codec.encode(frame))
    decoded = codec.decode(payload, RGBDFrame)
    assert decoded == frame
    # Views on the received payload, read-only: no per-element decoding, no copies.
    assert not decoded.depth.flags.writeable
    if len(payload) >= 16 * 1024:
        assert np.shares_memory(decoded.colour, np.frombuffer(payload, np.uint8))


def test_encoding_a_received_frame_leaves_no_reference_cycle() -> None:
    """A re-published frame is freed as soon as its last reference goes, not at the next
    cyclic collection: until then its payload stays mapped and the next one lands in fresh
    pages (an echo's copy out of Zenoh took 4x as long)."""
    points = np.ones((10_000, 3), np.float32)
    payload = bytes(codec.encode(PointCloud(stamp_nanos=1, points=points)))
    gc.disable()
    try:
        received = codec.decode(payload, PointCloud)
        codec.encode(received)
        watch = weakref.ref(received.points)
        del received
        assert watch() is None
    finally:
        gc.enable()


def test_large_payload_is_plain_msgpack() -> None:
    cloud = PointCloud(stamp_nanos=1, points=np.ones((10_000, 3), np.float32))
    fields = msgpack.unpackb(bytes(codec.encode(cloud)))
    assert fields["points"]["dtype"] == "<f4"
    assert fields["points"]["shape"] == [10_000, 3]
    assert len(fields["points"]["data"]) == 120_000


def test_nested_models_round_trip() -> None:
    detections = Detections(
        stamp_nanos=9,
        model_stamp_nanos=8,
        detections=[
            Detection(
                instance_id=f"obj_04#{i}",
                name="obj_04",
                world_from_object=np.eye(4),
                score=0.9,
                fitness=0.8,
                rmse_m=0.001,
                bbox_min_m=np.zeros(3),
                bbox_max_m=np.ones(3),
            )
            for i in range(3)
        ],
    )
    assert codec.decode(codec.encode(detections), Detections) == detections


def test_schema_name_goes_into_encoding() -> None:
    assert codec.encoding_for(RGBDFrame) == "application/msgpack;capture.RGBDFrame/1"
    assert codec.schema_of_encoding("application/msgpack;capture.RGBDFrame/1") == "capture.RGBDFrame/1"
    assert codec.schema_of_encoding("zenoh/bytes") is None
    assert codec.model_for_schema("robot.JointState/1") is JointState


def _frame_payload() -> bytes:
    frame = RGBDFrame(
        stamp_nanos=1,
        sequence=0,
        colour=np.zeros((120, 160, 3), np.uint8),
        depth=np.zeros((120, 160), np.uint16),
        depth_scale=1000,
        intrinsics=CameraIntrinsics(width=160, height=120, fx=1, fy=1, cx=0, cy=0),
    )
    return bytes(codec.encode(frame))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # never-used type byte
        b"not msgpack at all",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"stamp_nanos": -1, "frame_id": "x"}),
        msgpack.packb({"stamp_nanos": 1, "frame_id": "x", "sequence": 0, "surprise": 1}),
    ],
)
def test_malformed_payloads_raise_decode_error(payload: bytes) -> None:
    with pytest.raises(DecodeError):
        codec.decode(payload, RGBDFrame)


@pytest.mark.parametrize("cut", [1, 100, 20_000, 50_000])
def test_truncated_payloads_raise_decode_error(cut: int) -> None:
    payload = _frame_payload()
    with pytest.raises(DecodeError):
        codec.decode(payload[:-cut], RGBDFrame)


def test_extra_bytes_raise_decode_error() -> None:
    with pytest.raises(DecodeError, match="extra"):
        codec.decode(_frame_payload() + b"\x00", RGBDFrame)


def test_array_size_must_match_shape() -> None:
    fields = msgpack.unpackb(_frame_payload())
    fields["depth"]["shape"] = [121, 160]
    with pytest.raises(DecodeError, match="depth"):
        codec.decode(msgpack.packb(fields), RGBDFrame)


def test_image_size_must_match_intrinsics() -> None:
    fields = msgpack.unpackb(_frame_payload())
    fields["intrinsics"]["width"] = 161
    with pytest.raises(DecodeError, match="intrinsics"):
        codec.decode(msgpack.packb(fields), RGBDFrame)


def test_mismatched_schema_raises_decode_error() -> None:
    with pytest.raises(DecodeError, match="expected schema"):
        codec.decode(_frame_payload(), RGBDFrame, encoding="application/msgpack;robot.JointState/1")
    with pytest.raises(DecodeError):
        codec.decode(_frame_payload(), JointState)


def test_object_dtype_is_refused() -> None:
    fields = {"stamp_nanos": 1, "frame_id": "x", "values": {"dtype": "|O", "shape": [1], "data": b"\x00" * 8}}
    with pytest.raises(DecodeError, match="object"):
        codec.decode(msgpack.packb(fields), AnyArray)


def test_messages_are_frozen_and_strict() -> None:
    cloud = PointCloud(stamp_nanos=1, points=np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError):
        cloud.stamp_nanos = 2  # type: ignore[misc]
    with pytest.raises(ValueError):
        PointCloud(stamp_nanos=1, points=np.zeros((2, 3), np.float32), extra=1)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="rows"):
        PointCloud(stamp_nanos=1, points=np.zeros((2, 3), np.float32), colours=np.zeros((3, 3), np.uint8))


def test_trajectory_validation() -> None:
    good = dict(stamp_nanos=1, joint_names=["a", "b"], positions_rad=np.zeros((3, 2)), times_from_start_s=np.array([0.0, 1.0, 2.0]))
    assert codec.decode(codec.encode(Trajectory(**good)), Trajectory) == Trajectory(**good)
    with pytest.raises(ValueError, match="increase"):
        Trajectory(**{**good, "times_from_start_s": np.array([0.0, 2.0, 1.0])})
    with pytest.raises(ValueError, match="finite"):
        Trajectory(**{**good, "positions_rad": np.full((3, 2), np.nan)})
    with pytest.raises(ValueError, match="columns"):
        Trajectory(**{**good, "positions_rad": np.zeros((3, 3))})


def test_every_schema_has_a_version_and_a_json_schema() -> None:
    models = {codec.model_for_schema(n) for n in ["capture.RGBDFrame/1", "fusion.PointCloud/1", "fusion.Mesh/1",
              "robot.JointState/1", "planner.Trajectory/1", "objectdb.ObjectTemplate/1", "detector.Detections/1",
              "fusion.FrameStats/1", "system.Health/1", "system.LogEvent/1"]}
    assert None not in models
    for model in models:
        assert model is not None
        assert model.model_json_schema()["additionalProperties"] is False


# Values msgpack can carry, with binaries on both sides of the zero-copy threshold.
_BINARIES = st.one_of(
    st.binary(max_size=64),
    st.integers(16 * 1024 - 2, 16 * 1024 + 2).map(lambda n: bytes(range(256)) * (n // 256) + bytes(n % 256)),
)
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=False),
    st.text(max_size=40),
    _BINARIES,
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5),
        st.dictionaries(st.one_of(st.text(max_size=10), st.integers(-5, 300)), inner, max_size=5),
    ),
    max_leaves=20,
)


def _plain(value: object) -> object:
    """Binaries as bytes, so that views and bytes compare."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, memoryview):
        return bytes(value)
    return value


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.text(max_size=10), _VALUES, max_size=6))
def test_chunked_encoding_is_the_same_bytes_as_msgpack(fields: dict[str, object]) -> None:
    # Binaries go in as views and bytearrays (as arrays do): large ones take the zero-copy path.
    def as_views(value: object) -> object:
        if isinstance(value, dict):
            return {k: as_views(v) for k, v in value.items()}
        if isinstance(value, list):
            return [as_views(v) for v in value]
        if isinstance(value, bytes):
            return memoryview(value) if len(value) % 2 else bytearray(value)
        return value

    chunks = codec._chunks(as_views(fields))  # type: ignore[arg-type]
    assert b"".join(bytes(c) for c in chunks) == msgpack.packb(fields, use_bin_type=True)


@settings(max_examples=200, deadline=None)
@given(_VALUES)
def test_zero_copy_reader_agrees_with_msgpack(value: object) -> None:
    payload = msgpack.packb([value, b"\x00" * 16 * 1024], use_bin_type=True)  # large: our reader
    assert _plain(codec._unpack(payload)) == msgpack.unpackb(payload, raw=False, strict_map_key=False)
