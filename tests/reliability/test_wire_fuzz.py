"""Hypothesis fuzzing of the untrusted-input decoders in clients/wire.py.

The contract a server relies on: whatever bytes arrive, ``decode_scene`` and ``decode_occupancy``
either return a value that satisfies the format's invariants or raise ``WireError`` naming a field;
nothing else escapes (a KeyError, AttributeError or numpy error would be a 500), and nothing hangs.
Quick (seconds), so it runs in the default suite.
"""

from __future__ import annotations

import io
import math
import os
import time
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivepi.clients.wire import (
    FREE_LABEL,
    GRID_SHAPE,
    Camera,
    Ego,
    Occupancy,
    Scene,
    SceneLimits,
    WireError,
    decode_occupancy,
    decode_scene,
    encode_occupancy,
    encode_scene,
    image_size,
)

FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "300")), deadline=None, suppress_health_check=[HealthCheck.too_slow])
HANG_GUARD_S = 10.0  # generous: a decode of these small bodies takes milliseconds
LIMITS = SceneLimits(max_points=5_000, max_cameras=4, max_image_bytes=1 << 20, max_image_pixels=640 * 480)


def _jpeg(width: int = 32, height: int = 24) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.full((height, width, 3), 128, np.uint8)).save(buffer, format="JPEG")
    return buffer.getvalue()


def _good_scene_body() -> bytes:
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-30, 30, (50, 3)), rng.uniform(0, 1, 50), np.zeros(50)]).astype(np.float32)
    intrinsics = np.array([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    camera = Camera("CAM_FRONT", _jpeg(), intrinsics, np.eye(4))
    return encode_scene(Scene(points, [camera], Ego((3.0, 0.0), (0.1, 0.0), 0.01, "left"), timestamp=1.0))


GOOD_SCENE = _good_scene_body()
GOOD_SCENE_OBJ = msgpack.unpackb(GOOD_SCENE, raw=False)


def _good_occupancy_bodies() -> dict[str, bytes]:
    labels = np.full(GRID_SHAPE, FREE_LABEL, np.uint8)
    labels[100, 100, :3] = [0, 7, 10]
    labels[5, 6, 7] = 15
    flow = np.zeros((*GRID_SHAPE, 2), np.float16)
    flow[100, 100, 0] = (1.5, -0.5)
    occupancy = Occupancy(labels, flow, scene_id="ab" * 32)
    return {"sparse": encode_occupancy(occupancy, "sparse"), "dense": encode_occupancy(occupancy, "dense", include_flow=False)}


GOOD_OCCUPANCY = _good_occupancy_bodies()

# Any msgpack-representable value, nested a little.
LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True, allow_infinity=True)
          | st.text(max_size=16) | st.binary(max_size=48))
VALUES = st.recursive(LEAVES, lambda children: st.lists(children, max_size=5)
                      | st.dictionaries(st.text(max_size=10), children, max_size=5), max_leaves=30)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (a tuple of keys / indices) to a value inside a decoded msgpack object."""
    found = [prefix] if prefix else []
    if isinstance(obj, dict):
        for key, value in obj.items():
            found += _paths(value, (*prefix, key))
    elif isinstance(obj, list):
        for index, value in enumerate(obj):
            found += _paths(value, (*prefix, index))
    return found


def _replaced(obj: Any, path: tuple, value: Any) -> Any:
    """A copy of ``obj`` with the value at ``path`` replaced (or deleted when ``value`` is the DELETE marker)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        copy = dict(obj)
        if rest or value is not DELETE:
            copy[head] = _replaced(obj[head], rest, value)
        else:
            copy.pop(head)
        return copy
    copy = list(obj)
    copy[head] = _replaced(obj[head], rest, value) if rest or value is not DELETE else None
    return copy


DELETE = object()
SCENE_PATHS = _paths(GOOD_SCENE_OBJ)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _check_scene(body: bytes) -> None:
    """decode_scene returns a valid Scene or raises WireError, and does so promptly."""
    started = time.monotonic()
    try:
        scene = decode_scene(body, LIMITS)
    except WireError as error:
        assert error.field and error.reason, error
    else:
        assert scene.lidar_points is not None or scene.cameras
        if scene.lidar_points is not None:
            points = scene.lidar_points
            assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 5
            assert len(points) <= LIMITS.max_points and np.isfinite(points).all() and (points[:, 4] >= 0).all()
        assert len(scene.cameras) <= LIMITS.max_cameras
        for camera in scene.cameras:
            width, height = image_size(camera.image, "image")
            assert 0 < width * height <= LIMITS.max_image_pixels
            assert camera.intrinsics.shape == (3, 3) and camera.cam_to_ego.shape == (4, 4)
            assert np.isfinite(camera.intrinsics).all() and np.isfinite(camera.cam_to_ego).all()
        if scene.timestamp is not None:
            assert math.isfinite(scene.timestamp)
    assert time.monotonic() - started < HANG_GUARD_S


def _check_occupancy(body: bytes) -> None:
    started = time.monotonic()
    try:
        occupancy = decode_occupancy(body)
    except WireError as error:
        assert error.field and error.reason, error
    else:
        assert occupancy.labels.shape == GRID_SHAPE and occupancy.labels.dtype == np.uint8
        assert occupancy.labels.max() <= FREE_LABEL
        assert occupancy.flow is None or occupancy.flow.shape == (*GRID_SHAPE, 2)
        assert occupancy.scene_id is None or isinstance(occupancy.scene_id, str)
    assert time.monotonic() - started < HANG_GUARD_S


# ------------------------------------------------------------------------------------------ scenes


def test_the_seed_bodies_are_valid():
    assert decode_scene(GOOD_SCENE, LIMITS).cameras[0].name == "CAM_FRONT"
    for body in GOOD_OCCUPANCY.values():
        assert decode_occupancy(body).labels[100, 100, 1] == 7


@FUZZ
@given(st.binary(max_size=4096))
def test_scene_from_random_bytes(body):
    _check_scene(body)


@FUZZ
@given(VALUES)
def test_scene_from_random_msgpack(obj):
    _check_scene(_pack(obj))


@FUZZ
@given(st.dictionaries(st.sampled_from(["format", "lidar", "cameras", "ego", "timestamp"]), VALUES, min_size=1)
       .map(lambda d: {**d, "format": "drivepi.scene/1"}))
def test_scene_with_the_right_format_and_random_fields(obj):
    _check_scene(_pack(obj))


@FUZZ
@given(st.sampled_from(SCENE_PATHS), VALUES | st.just(DELETE))
def test_scene_with_one_field_replaced(path, value):
    _check_scene(_pack(_replaced(GOOD_SCENE_OBJ, path, value)))


@FUZZ
@given(st.data())
def test_scene_with_corrupted_bytes(data):
    body = bytearray(GOOD_SCENE)
    for _ in range(data.draw(st.integers(1, 8))):
        body[data.draw(st.integers(0, len(body) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(body)))
    _check_scene(bytes(body[:cut]) if data.draw(st.booleans()) else bytes(body))


@FUZZ
@given(st.sampled_from(["float32", "float16", "uint8", "int32", "float64", "", None, 5]),
       st.lists(st.integers(-3, 2**40), max_size=10), st.binary(max_size=512))
def test_scene_with_arbitrary_point_tensors(dtype, shape, data):
    obj = _replaced(GOOD_SCENE_OBJ, ("lidar", "points"), {"dtype": dtype, "shape": shape, "data": data})
    _check_scene(_pack(obj))


@FUZZ
@given(st.binary(max_size=600))
def test_image_header_walker(data):
    for body in (data, b"\xff\xd8\xff" + data, b"\x89PNG\r\n\x1a\n" + data):
        try:
            width, height = image_size(body, "image")
        except WireError as error:
            assert error.field == "image"
        else:
            assert 0 <= width < 2**32 and 0 <= height < 2**32


# ------------------------------------------------------------------------------------------ occupancy


@FUZZ
@given(st.binary(max_size=4096))
def test_occupancy_from_random_bytes(body):
    _check_occupancy(body)


@FUZZ
@given(VALUES)
def test_occupancy_from_random_msgpack(obj):
    _check_occupancy(_pack(obj))


OCCUPANCY_OBJ = {name: msgpack.unpackb(body, raw=False) for name, body in GOOD_OCCUPANCY.items()}


@FUZZ
@given(st.sampled_from(["sparse", "dense"]), st.data())
def test_occupancy_with_one_field_replaced(encoding, data):
    obj = OCCUPANCY_OBJ[encoding]
    path = data.draw(st.sampled_from(_paths(obj)))
    value = data.draw(VALUES | st.just(DELETE))
    _check_occupancy(_pack(_replaced(obj, path, value)))


@FUZZ
@given(st.sampled_from(["indices", "labels", "flow"]), st.sampled_from(["uint16", "int32", "uint8", "float16", "float32"]),
       st.lists(st.integers(0, 70_000), max_size=4), st.binary(max_size=256))
def test_sparse_occupancy_with_arbitrary_tensors(name, dtype, shape, data):
    obj = _replaced(OCCUPANCY_OBJ["sparse"], (name,), {"dtype": dtype, "shape": shape, "data": data})
    _check_occupancy(_pack(obj))


@pytest.mark.parametrize("body", [
    _pack({"format": "drivepi.occupancy/1", "grid": [200, 200, 16]}),
    _pack({"format": "drivepi.occupancy/1", "grid": {"shape": 5}}),
    _pack({**OCCUPANCY_OBJ["dense"], "labels": {"dtype": "uint8", "shape": [4], "data": b"\x00" * 4}}),
    _pack({**OCCUPANCY_OBJ["dense"], "flow": {"dtype": "float16", "shape": [2], "data": b"\x00" * 4}}),
    _pack({**OCCUPANCY_OBJ["sparse"], "scene_id": 5}),
], ids=["grid is a list", "grid shape is a number", "dense labels too few", "dense flow too few", "scene_id not a string"])
def test_occupancy_cases_fuzzing_found(body):
    """Inputs that once escaped as AttributeError / TypeError / numpy ValueError (now WireError naming the field)."""
    with pytest.raises(WireError) as error:
        decode_occupancy(body)
    assert error.value.field in ("grid", "grid.shape", "labels", "flow", "scene_id")
