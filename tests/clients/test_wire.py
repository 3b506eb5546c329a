"""Wire formats: scene and occupancy round trips, and every bad scene refused with the field named."""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from drivepi.clients.wire import (
    FREE_LABEL,
    GRID_SHAPE,
    OCCUPANCY_FORMAT,
    Occupancy,
    Scene,
    SceneLimits,
    Trajectory,
    WireError,
    decode_occupancy,
    decode_scene,
    encode_occupancy,
    encode_scene,
    encode_tensor,
    scene_id,
)


@pytest.fixture(scope="module")
def scene(scene_factory) -> Scene:
    return scene_factory(21, cameras=2)


@pytest.fixture(scope="module")
def body(scene) -> bytes:
    return encode_scene(scene)


def tampered(body: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The scene body with ``change`` applied to its decoded msgpack map."""
    raw = msgpack.unpackb(body, raw=False)
    change(raw)
    return msgpack.packb(raw, use_bin_type=True)


def refused(body: bytes, limits: SceneLimits = SceneLimits()) -> WireError:
    with pytest.raises(WireError) as error:
        decode_scene(body, limits)
    assert str(error.value).startswith(error.value.field + ": ") and error.value.reason
    return error.value


# ---------------------------------------------------------------------------------------------- scenes


def test_scene_round_trip(scene, body):
    decoded = decode_scene(body)
    assert decoded.lidar_points.dtype == np.float32
    np.testing.assert_array_equal(decoded.lidar_points, scene.lidar_points)
    assert len(decoded.cameras) == len(scene.cameras)
    for got, want in zip(decoded.cameras, scene.cameras):
        assert got.name == want.name and got.image == want.image
        np.testing.assert_allclose(got.intrinsics, want.intrinsics, rtol=1e-6)
        np.testing.assert_allclose(got.cam_to_ego, want.cam_to_ego, atol=1e-6)
    assert decoded.ego.command == scene.ego.command and decoded.timestamp == scene.timestamp
    # Ego status is decoded as float32 numbers.
    assert decoded.ego.velocity == pytest.approx(scene.ego.velocity, rel=1e-6)
    assert decoded.ego.acceleration == pytest.approx(scene.ego.acceleration, rel=1e-6)
    assert decoded.ego.yaw_rate == pytest.approx(scene.ego.yaw_rate, rel=1e-6)
    # Deterministic: the same scene encodes to the same bytes, hence the same content id.
    assert encode_scene(scene) == body
    assert scene_id(body) == scene_id(encode_scene(scene)) and len(scene_id(body)) == 64


def test_single_modality_scenes(scene_factory):
    lidar_only = decode_scene(encode_scene(scene_factory(22, cameras=0, ego=False)))
    assert lidar_only.cameras == [] and lidar_only.ego is None and lidar_only.lidar_points.shape[1] == 5
    camera_only = decode_scene(encode_scene(scene_factory(23, lidar=False, cameras=1)))
    assert camera_only.lidar_points is None and len(camera_only.cameras) == 1
    assert refused(encode_scene(Scene())).field == "lidar"  # neither modality


def test_png_images_are_accepted(scene):
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (32, 16), (10, 20, 30)).save(buffer, format="PNG")

    def to_png(raw: dict[str, Any]) -> None:
        raw["cameras"][0]["image"] = buffer.getvalue()

    assert decode_scene(tampered(encode_scene(scene), to_png)).cameras[0].image == buffer.getvalue()


# ---------------------------------------------------------------------------------------------- bad scenes


def set_points(points: np.ndarray) -> Callable[[dict[str, Any]], None]:
    def change(raw: dict[str, Any]) -> None:
        raw["lidar"]["points"] = encode_tensor(points)

    return change


def test_non_finite_points(scene, body):
    for bad in (np.nan, np.inf, -np.inf):
        points = scene.lidar_points.copy()
        points[7, 1] = bad
        error = refused(tampered(body, set_points(points)))
        assert error.field == "lidar.points" and "finite" in error.reason


def test_wrong_column_count(scene, body):
    error = refused(tampered(body, set_points(scene.lidar_points[:, :4].copy())))
    assert error.field == "lidar.points" and "[P, 5]" in error.reason


def test_shape_data_length_mismatch(body):
    def change(raw: dict[str, Any]) -> None:
        raw["lidar"]["points"]["shape"][0] += 1

    error = refused(tampered(body, change))
    assert error.field == "lidar.points.data" and "bytes" in error.reason


def test_bad_dtype(scene, body):
    error = refused(tampered(body, set_points(scene.lidar_points.astype(np.float16))))
    assert error.field == "lidar.points.dtype"

    def unknown_dtype(raw: dict[str, Any]) -> None:
        raw["lidar"]["points"]["dtype"] = "float64"

    assert refused(tampered(body, unknown_dtype)).field == "lidar.points.dtype"


def test_negative_time_lag(scene, body):
    points = scene.lidar_points.copy()
    points[0, 4] = -0.1
    assert refused(tampered(body, set_points(points))).field == "lidar.points"


def test_too_many_points(scene, body):
    limit = len(scene.lidar_points) - 1
    error = refused(body, SceneLimits(max_points=limit))
    assert error.field == "lidar.points" and f"{limit + 1} points exceed the limit of {limit}" in error.reason
    decode_scene(body, SceneLimits(max_points=len(scene.lidar_points)))  # exactly at the limit is fine


def test_too_many_cameras(body):
    error = refused(body, SceneLimits(max_cameras=1))
    assert error.field == "cameras"


@pytest.mark.parametrize("image", [b"", b"not an image at all", b"GIF89a" + bytes(64), b"\xff\xd8\xff"])
def test_non_image_bytes(body, image):
    def change(raw: dict[str, Any]) -> None:
        raw["cameras"][1]["image"] = image

    assert refused(tampered(body, change)).field == "cameras[1].image"


def test_image_pixel_bomb_is_refused_from_the_header(body):
    # A PNG header claiming 60000×60000 pixels: refused before any decoding.
    header = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">II", 60000, 60000) + bytes(5)

    def change(raw: dict[str, Any]) -> None:
        raw["cameras"][0]["image"] = header

    error = refused(tampered(body, change))
    assert error.field == "cameras[0].image" and "pixels" in error.reason


@pytest.mark.parametrize("matrix", [
    np.diag([2.0, 1.0, 1.0, 1.0]),  # scales
    np.diag([1.0, 1.0, -1.0, 1.0]),  # mirrors (det −1)
    np.array([[1.0, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),  # shears
    np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.1, 0, 0, 1]]),  # projective last row
], ids=["scale", "mirror", "shear", "last-row"])
def test_non_rigid_cam_to_ego(body, matrix):
    def change(raw: dict[str, Any]) -> None:
        raw["cameras"][0]["cam_to_ego"] = matrix.tolist()

    assert refused(tampered(body, change)).field == "cameras[0].cam_to_ego"


@pytest.mark.parametrize("matrix", [
    [[0.0, 0, 100], [0, 250, 90], [0, 0, 1]],  # fx = 0
    [[250.0, 0, 100], [0, 250, 90], [0.1, 0, 1]],  # not a pinhole last row
    [[250.0, 0, 100], [0, 250, 90]],  # 2×3
    [[250.0, 0, 100], [0, float("nan"), 90], [0, 0, 1]],
    "K",
], ids=["zero-focal", "last-row", "shape", "nan", "string"])
def test_bad_intrinsics(body, matrix):
    def change(raw: dict[str, Any]) -> None:
        raw["cameras"][1]["intrinsics"] = matrix

    assert refused(tampered(body, change)).field == "cameras[1].intrinsics"


def test_unknown_field(body):
    def change(raw: dict[str, Any]) -> None:
        raw["radar"] = {"points": b""}

    assert refused(tampered(body, change)).field == "radar"


def test_bad_format_and_ego(body):
    def wrong_format(raw: dict[str, Any]) -> None:
        raw["format"] = "drivepi.scene/0"

    assert refused(tampered(body, wrong_format)).field == "format"

    def bad_command(raw: dict[str, Any]) -> None:
        raw["ego"]["command"] = "reverse"

    assert refused(tampered(body, bad_command)).field == "ego.command"

    def bad_velocity(raw: dict[str, Any]) -> None:
        raw["ego"]["velocity"] = [1.0, float("inf")]

    assert refused(tampered(body, bad_velocity)).field == "ego.velocity"


@pytest.mark.parametrize("cut", [1, 10, 1000, -1])
def test_truncated_msgpack(body, cut):
    assert refused(body[:cut]).field == "body"


def test_not_a_map():
    assert refused(msgpack.packb([1, 2, 3])).field == "body"
    assert refused(b"\xc1").field == "body"  # a byte msgpack never uses


# ---------------------------------------------------------------------------------------------- occupancy


@pytest.fixture(scope="module")
def occupancy() -> Occupancy:
    rng = np.random.default_rng(0)
    labels = np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    occupied = rng.random(GRID_SHAPE) < 0.03
    labels[occupied] = rng.integers(0, FREE_LABEL, int(occupied.sum()))
    flow = rng.normal(0, 3, (*GRID_SHAPE, 2)).astype(np.float32) * (labels != FREE_LABEL)[..., None]
    return Occupancy(labels=labels, flow=flow, scene_id="ab" * 32)


def test_occupancy_round_trips(occupancy):
    dense = decode_occupancy(encode_occupancy(occupancy, "dense"))
    sparse = decode_occupancy(encode_occupancy(occupancy, "sparse"))
    for decoded in (dense, sparse):
        np.testing.assert_array_equal(decoded.labels, occupancy.labels)
        assert decoded.flow.dtype == np.float32
        np.testing.assert_allclose(decoded.flow, occupancy.flow, atol=5e-3, rtol=1e-3)  # float16 on the wire
        assert decoded.scene_id == occupancy.scene_id
    # Both encodings decode to the very same voxels.
    np.testing.assert_array_equal(dense.labels, sparse.labels)
    np.testing.assert_array_equal(dense.flow, sparse.flow)
    assert len(encode_occupancy(occupancy, "sparse")) < len(encode_occupancy(occupancy, "dense")) / 4


def test_occupancy_header_and_options(occupancy):
    raw = msgpack.unpackb(encode_occupancy(occupancy, "sparse", include_flow=False), raw=False)
    assert raw["format"] == OCCUPANCY_FORMAT and raw["free_label"] == FREE_LABEL and len(raw["classes"]) == 17
    assert raw["grid"] == {"shape": [200, 200, 16], "voxel_size": 0.4, "range_min": [-40.0, -40.0, -1.0], "frame": "ego"}
    assert raw["indices"]["dtype"] == "uint16" and "flow" not in raw
    assert decode_occupancy(encode_occupancy(occupancy, "dense", include_flow=False)).flow is None
    empty = Occupancy(labels=np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8))
    assert (decode_occupancy(encode_occupancy(empty, "sparse")).labels == FREE_LABEL).all()
    with pytest.raises(WireError, match="encoding"):
        encode_occupancy(occupancy, "rle")


def test_bad_occupancy_is_refused(occupancy):
    body = encode_occupancy(occupancy, "sparse")

    def decode_changed(change: Callable[[dict[str, Any]], None]) -> WireError:
        raw = msgpack.unpackb(body, raw=False)
        change(raw)
        with pytest.raises(WireError) as error:
            decode_occupancy(msgpack.packb(raw, use_bin_type=True))
        return error.value

    def outside(raw: dict[str, Any]) -> None:
        raw["indices"] = encode_tensor(np.array([[200, 0, 0]], dtype=np.uint16))
        raw["labels"] = encode_tensor(np.array([1], dtype=np.uint8))
        raw.pop("flow")

    assert decode_changed(outside).field == "indices"

    def bad_label(raw: dict[str, Any]) -> None:
        raw["labels"] = encode_tensor(np.full(len(occupancy.occupied_indices()), 17, dtype=np.uint8))

    assert decode_changed(bad_label).field == "labels"

    def bad_grid(raw: dict[str, Any]) -> None:
        raw["grid"]["shape"] = [100, 100, 16]

    assert decode_changed(bad_grid).field == "grid.shape"
    with pytest.raises(WireError):
        decode_occupancy(body[:-10])


# ---------------------------------------------------------------------------------------------- trajectory


def test_trajectory_json_round_trip():
    waypoints = np.cumsum(np.full((6, 2), [2.5, 0.1], dtype=np.float32), axis=0)
    samples = np.stack([waypoints, waypoints * 1.1])
    body = Trajectory(waypoints, command="straight", samples=samples).to_json()
    assert body["dt"] == 0.5 and body["frame"] == "ego" and len(body["waypoints"]) == 6
    back = Trajectory.from_json(body)
    np.testing.assert_allclose(back.waypoints, waypoints, atol=1e-4)
    np.testing.assert_allclose(back.samples, samples, atol=1e-4)
    with pytest.raises(WireError) as error:
        Trajectory.from_json({"waypoints": [[0.0, 0.0]] * 5})
    assert error.value.field == "waypoints"
