"""Wire formats shared by every part of DrivePI Serve (DESIGN §5): numpy dataclasses and msgpack codecs.

numpy and msgpack only, so that the client never pulls torch. Decoding treats its input as untrusted:
every field is checked (type, dtype, shape against data length, finite values, limits) and any problem
raises :class:`WireError` naming the field and the reason.

Example::

    body = encode_scene(Scene(lidar_points=points, cameras=[Camera("CAM_FRONT", jpeg, K, T)]))
    scene = decode_scene(body)          # raises WireError("cameras[0].intrinsics", "...") on bad input
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

SCENE_FORMAT = "drivepi.scene/1"
OCCUPANCY_FORMAT = "drivepi.occupancy/1"

# OpenOcc v2 grid and labels (DESIGN §3).
GRID_SHAPE = (200, 200, 16)
VOXEL_SIZE = 0.4
RANGE_MIN = (-40.0, -40.0, -1.0)
CLASSES = (
    "car", "truck", "trailer", "bus", "construction_vehicle", "bicycle", "motorcycle", "pedestrian",
    "traffic_cone", "barrier", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "free",
)
FREE_LABEL = 16
MOVABLE_CLASSES = CLASSES[:8]
COMMANDS = ("straight", "left", "right")
CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NUM_WAYPOINTS = 6
WAYPOINT_DT = 0.5

_DTYPES = {"float32": np.float32, "float16": np.float16, "uint8": np.uint8, "uint16": np.uint16, "int32": np.int32}


def shown(value: Any, limit: int = 64) -> str:
    """``repr(value)`` cut to ``limit`` characters: error messages name bad input, never echo megabytes of it."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


class WireError(ValueError):
    """A wire payload is malformed or invalid; ``field`` names where, ``reason`` says why."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class SceneLimits:
    """Bounds applied while decoding an untrusted scene (the service sets them from its settings)."""

    max_points: int = 1_500_000
    max_cameras: int = 12
    max_image_bytes: int = 16 * 1024 * 1024
    max_image_pixels: int = 4096 * 4096
    max_coordinate: float = 1000.0


# ---------------------------------------------------------------------------------------------- types


@dataclass
class Camera:
    """One camera: encoded image bytes (JPEG or PNG), 3×3 intrinsics, 4×4 camera→ego transform."""

    name: str
    image: bytes
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray


@dataclass
class Ego:
    """Ego status; every part is optional context for the planner."""

    velocity: tuple[float, float] = (0.0, 0.0)
    acceleration: tuple[float, float] = (0.0, 0.0)
    yaw_rate: float = 0.0
    command: str | None = None


@dataclass
class Scene:
    """One sensor frame: multi-sweep LiDAR [P,5] (x, y, z, intensity, time_lag) and/or cameras."""

    lidar_points: np.ndarray | None = None
    cameras: list[Camera] = field(default_factory=list)
    ego: Ego | None = None
    timestamp: float | None = None


@dataclass
class Occupancy:
    """Dense semantic occupancy ``labels`` uint8 [X,Y,Z] (free = 16) and optional ``flow`` [X,Y,Z,2] m/s."""

    labels: np.ndarray
    flow: np.ndarray | None = None
    scene_id: str | None = None

    def occupied_indices(self) -> np.ndarray:
        """Grid indices [M,3] of every non-free voxel, in C order."""
        return np.argwhere(self.labels != FREE_LABEL)


@dataclass
class Trajectory:
    """Planned ego trajectory: cumulative (x, y) waypoints [6,2] in the ego frame, ``dt`` s apart."""

    waypoints: np.ndarray
    dt: float = WAYPOINT_DT
    frame: str = "ego"
    command: str | None = None
    samples: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "waypoints": np.round(self.waypoints.astype(float), 4).tolist(),
            "dt": self.dt,
            "frame": self.frame,
            "command": self.command,
        }
        if self.samples is not None:
            out["samples"] = np.round(self.samples.astype(float), 4).tolist()
        return out

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Trajectory:
        waypoints = _float_array(body.get("waypoints"), "waypoints", (NUM_WAYPOINTS, 2))
        samples = body.get("samples")
        return cls(
            waypoints=waypoints,
            dt=float(body.get("dt", WAYPOINT_DT)),
            frame=str(body.get("frame", "ego")),
            command=body.get("command"),
            samples=None if samples is None else _float_array(samples, "samples", (-1, NUM_WAYPOINTS, 2)),
        )


def scene_id(body: bytes) -> str:
    """Content address of an encoded scene: any replica can recompute it from the same bytes."""
    return hashlib.sha256(body).hexdigest()


# ---------------------------------------------------------------------------------------------- tensors


def encode_tensor(array: np.ndarray) -> dict[str, Any]:
    name = np.dtype(array.dtype).name
    if name not in _DTYPES:
        raise WireError("tensor", f"dtype {name} is not one of {sorted(_DTYPES)}")
    little = np.ascontiguousarray(array, dtype=np.dtype(name).newbyteorder("<"))
    return {"dtype": name, "shape": list(array.shape), "data": little.tobytes()}


def decode_tensor(obj: Any, name: str, dtypes: tuple[str, ...], max_elements: int | None = None) -> np.ndarray:
    """Decode a tensor dict, checking dtype, shape and that the data length matches."""
    if not isinstance(obj, dict):
        raise WireError(name, f"expected a tensor map with dtype/shape/data, got {type(obj).__name__}")
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in dtypes:
        raise WireError(f"{name}.dtype", f"must be one of {list(dtypes)}, got {shown(dtype)}")
    if not isinstance(shape, (list, tuple)) or len(shape) > 8:
        raise WireError(f"{name}.shape", "must be a list of at most 8 non-negative integers")
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise WireError(f"{name}.shape", f"must hold non-negative integers, got {shown(shape)}")
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"{name}.data", "must be binary (msgpack bin)")
    num_elements = math.prod(shape)
    if max_elements is not None and num_elements > max_elements:
        raise WireError(f"{name}.shape", f"{num_elements} elements exceed the limit of {max_elements}")
    item = np.dtype(_DTYPES[dtype]).itemsize
    if num_elements * item != len(data):
        raise WireError(f"{name}.data", f"holds {len(data)} bytes but shape {list(shape)} of {dtype} needs {num_elements * item}")
    array = np.frombuffer(data, dtype=np.dtype(_DTYPES[dtype]).newbyteorder("<")).reshape(shape)
    return array.astype(_DTYPES[dtype])  # native byte order, writable copy


def _float_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise WireError(name, f"must be numbers of shape {list(shape)}") from exc
    if array.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, array.shape)):
        raise WireError(name, f"must have shape {list(shape)}, got {list(array.shape)}")
    with np.errstate(over="ignore"):
        array = array.astype(np.float32)
    # Checked after the cast: a finite float64 such as 1e300 becomes inf in float32.
    if not np.isfinite(array).all():
        raise WireError(name, "must be finite float32 numbers (no NaN, inf or magnitude above 3.4e38)")
    return array


# ---------------------------------------------------------------------------------------------- images


def image_size(data: bytes, name: str) -> tuple[int, int]:
    """(width, height) read from a JPEG or PNG header without decoding pixels, so bombs are refused cheaply."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise WireError(name, "PNG header is truncated")
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if data[:3] == b"\xff\xd8\xff":
        # Walk the JPEG markers to the first start-of-frame segment, which holds the size.
        pos = 2
        while pos + 4 <= len(data):
            if data[pos] != 0xFF:
                raise WireError(name, "JPEG marker stream is corrupt")
            marker = data[pos + 1]
            if marker == 0xFF:
                pos += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                pos += 2
                continue
            (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if pos + 9 > len(data):
                    break
                height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
                return width, height
            pos += 2 + length
        raise WireError(name, "JPEG has no frame header (truncated?)")
    raise WireError(name, "is not a JPEG or PNG image")


# ---------------------------------------------------------------------------------------------- scene


def encode_scene(scene: Scene) -> bytes:
    """Scene → ``drivepi.scene/1`` msgpack bytes (deterministic, so equal scenes get equal ids)."""
    body: dict[str, Any] = {"format": SCENE_FORMAT}
    if scene.timestamp is not None:
        body["timestamp"] = float(scene.timestamp)
    if scene.lidar_points is not None:
        body["lidar"] = {"points": encode_tensor(np.asarray(scene.lidar_points, dtype=np.float32))}
    body["cameras"] = [
        {
            "name": cam.name,
            "image": bytes(cam.image),
            "intrinsics": np.asarray(cam.intrinsics, dtype=float).tolist(),
            "cam_to_ego": np.asarray(cam.cam_to_ego, dtype=float).tolist(),
        }
        for cam in scene.cameras
    ]
    if scene.ego is not None:
        ego = scene.ego
        body["ego"] = {
            "velocity": [float(v) for v in ego.velocity],
            "acceleration": [float(a) for a in ego.acceleration],
            "yaw_rate": float(ego.yaw_rate),
        }
        if ego.command is not None:
            body["ego"]["command"] = ego.command
    return msgpack.packb(body, use_bin_type=True)


def unpack(body: bytes, max_bytes: int) -> Any:
    """msgpack → Python objects with container sizes bounded by the body size; errors are WireErrors."""
    try:
        return msgpack.unpackb(
            body,
            raw=False,
            strict_map_key=True,
            max_bin_len=max_bytes,
            max_str_len=1 << 20,
            # The longest list in any wire format is a trajectory's 64 samples; msgpack allocates a
            # declared array's slots before reading them, so a large bound lets 5 nested bytes cost 512 kB.
            max_array_len=1024,
            max_map_len=1 << 10,
            max_ext_len=0,
            object_pairs_hook=_string_keyed,
        )
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, StackError, ValueError...)
        raise WireError("body", f"is not valid msgpack ({type(exc).__name__}: {str(exc)[:200]})") from exc


def _string_keyed(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """A map whose keys are all strings: strict_map_key still admits bytes keys, which no format uses and
    which sort and print unlike strings (a mixed map made field checks raise TypeError)."""
    for key, _ in pairs:
        if not isinstance(key, str):
            raise ValueError(f"map keys must be strings, got a {type(key).__name__} key")
    return dict(pairs)


def decode_scene(body: bytes, limits: SceneLimits = SceneLimits()) -> Scene:
    """``drivepi.scene/1`` bytes → Scene, validating every field (see module docstring)."""
    obj = unpack(body, max_bytes=len(body))
    if not isinstance(obj, dict):
        raise WireError("body", "must be a msgpack map")
    if obj.get("format") != SCENE_FORMAT:
        raise WireError("format", f"must be {SCENE_FORMAT!r}, got {shown(obj.get('format'))}")
    unknown = set(obj) - {"format", "timestamp", "lidar", "cameras", "ego"}
    if unknown:
        raise WireError(sorted(unknown)[0], "is not a field of a scene")

    timestamp = obj.get("timestamp")
    if timestamp is not None and (not isinstance(timestamp, (int, float)) or not math.isfinite(timestamp)):
        raise WireError("timestamp", "must be a finite number of seconds")

    points = None
    if obj.get("lidar") is not None:
        points = _decode_points(obj["lidar"], limits)

    cameras_obj = obj.get("cameras", [])
    if not isinstance(cameras_obj, list):
        raise WireError("cameras", "must be a list")
    if len(cameras_obj) > limits.max_cameras:
        raise WireError("cameras", f"{len(cameras_obj)} cameras exceed the limit of {limits.max_cameras}")
    cameras = [_decode_camera(cam, f"cameras[{i}]", limits) for i, cam in enumerate(cameras_obj)]
    seen: dict[str, int] = {}
    for i, cam in enumerate(cameras):
        if cam.name in seen:  # GET /v1/scenes/{id}/cameras/{name} could only ever serve the first
            raise WireError(f"cameras[{i}].name", f"repeats the name of cameras[{seen[cam.name]}]")
        seen[cam.name] = i
    if (points is None or not len(points)) and not cameras:
        raise WireError("lidar", "a scene needs LiDAR points or at least one camera")

    ego = _decode_ego(obj["ego"]) if obj.get("ego") is not None else None
    return Scene(lidar_points=points, cameras=cameras, ego=ego, timestamp=None if timestamp is None else float(timestamp))


def _decode_points(lidar: Any, limits: SceneLimits) -> np.ndarray:
    if not isinstance(lidar, dict) or "points" not in lidar:
        raise WireError("lidar", "must be a map with 'points'")
    shape = lidar["points"].get("shape") if isinstance(lidar["points"], dict) else None
    if isinstance(shape, list) and shape and isinstance(shape[0], int) and shape[0] > limits.max_points:
        # Said in points, before the generic element-count check would say it in elements.
        raise WireError("lidar.points", f"{shape[0]} points exceed the limit of {limits.max_points}")
    points = decode_tensor(lidar["points"], "lidar.points", ("float32",), max_elements=limits.max_points * 5)
    if points.ndim != 2 or points.shape[1] != 5:
        raise WireError("lidar.points", f"must have shape [P, 5] (x, y, z, intensity, time_lag), got {list(points.shape)}")
    if points.shape[0] > limits.max_points:
        raise WireError("lidar.points", f"{points.shape[0]} points exceed the limit of {limits.max_points}")
    if not np.isfinite(points).all():
        raise WireError("lidar.points", "must be finite (found NaN or inf)")
    if np.abs(points[:, :3]).max(initial=0.0) > limits.max_coordinate:
        raise WireError("lidar.points", f"coordinates must lie within ±{limits.max_coordinate} m of the ego")
    if (points[:, 4] < 0).any():
        raise WireError("lidar.points", "time_lag (column 4) must be ≥ 0 seconds")
    return points


def _decode_camera(cam: Any, name: str, limits: SceneLimits) -> Camera:
    if not isinstance(cam, dict):
        raise WireError(name, "must be a map with name, image, intrinsics, cam_to_ego")
    cam_name = cam.get("name")
    if not isinstance(cam_name, str) or not cam_name or len(cam_name) > 64:
        raise WireError(f"{name}.name", "must be a non-empty string of at most 64 characters")
    # The name is a URL path segment (GET /v1/scenes/{id}/cameras/{name}): refuse what no URL can carry.
    if any(c in "/\\" or not c.isprintable() for c in cam_name) or cam_name.strip(".") == "" \
            or cam_name != cam_name.strip():
        raise WireError(f"{name}.name", f"{shown(cam_name)} cannot be a URL path segment: no '/', '\\', control "
                        "characters, surrounding spaces or dots only")
    image = cam.get("image")
    if not isinstance(image, (bytes, bytearray)):
        raise WireError(f"{name}.image", "must be binary JPEG or PNG bytes")
    if len(image) > limits.max_image_bytes:
        raise WireError(f"{name}.image", f"{len(image)} bytes exceed the limit of {limits.max_image_bytes}")
    width, height = image_size(bytes(image), f"{name}.image")
    if width == 0 or height == 0 or width * height > limits.max_image_pixels:
        raise WireError(f"{name}.image", f"{width}×{height} pixels is outside 1…{limits.max_image_pixels} pixels")
    intrinsics = _float_array(cam.get("intrinsics"), f"{name}.intrinsics", (3, 3))
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0 or not np.allclose(intrinsics[2], [0, 0, 1]):
        raise WireError(f"{name}.intrinsics", "must be a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    cam_to_ego = _float_array(cam.get("cam_to_ego"), f"{name}.cam_to_ego", (4, 4))
    check_rigid(cam_to_ego, f"{name}.cam_to_ego")
    return Camera(name=cam_name, image=bytes(image), intrinsics=intrinsics, cam_to_ego=cam_to_ego)


def check_rigid(matrix: np.ndarray, name: str, tol: float = 1e-3) -> None:
    """A 4×4 must be a rotation plus translation: R orthonormal with det +1, last row [0,0,0,1]."""
    rotation = matrix[:3, :3].astype(np.float64)
    if not np.allclose(matrix[3], [0, 0, 0, 1], atol=tol):
        raise WireError(name, "last row must be [0, 0, 0, 1]")
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=tol) or np.linalg.det(rotation) < 0:
        raise WireError(name, "is not a rigid transform (rotation part is not orthonormal with det +1)")
    if np.abs(matrix[:3, 3]).max() > 100:
        raise WireError(name, "translation is more than 100 m from the ego origin")


def _decode_ego(ego: Any) -> Ego:
    if not isinstance(ego, dict):
        raise WireError("ego", "must be a map")
    velocity = _float_array(ego.get("velocity", [0.0, 0.0]), "ego.velocity", (2,))
    acceleration = _float_array(ego.get("acceleration", [0.0, 0.0]), "ego.acceleration", (2,))
    yaw_rate = _float_array(ego.get("yaw_rate", 0.0), "ego.yaw_rate", ())
    if np.abs(velocity).max() > 100 or np.abs(acceleration).max() > 50 or abs(float(yaw_rate)) > 10:
        raise WireError("ego", "velocity (≤100 m/s), acceleration (≤50 m/s²) or yaw_rate (≤10 rad/s) out of range")
    command = ego.get("command")
    if command is not None and command not in COMMANDS:
        raise WireError("ego.command", f"must be one of {list(COMMANDS)}, got {shown(command)}")
    return Ego(
        velocity=(float(velocity[0]), float(velocity[1])),
        acceleration=(float(acceleration[0]), float(acceleration[1])),
        yaw_rate=float(yaw_rate),
        command=command,
    )


# ---------------------------------------------------------------------------------------------- occupancy


def _grid_header() -> dict[str, Any]:
    return {"shape": list(GRID_SHAPE), "voxel_size": VOXEL_SIZE, "range_min": list(RANGE_MIN), "frame": "ego"}


def encode_occupancy(occupancy: Occupancy, encoding: str = "dense", include_flow: bool = True) -> bytes:
    """Occupancy → ``drivepi.occupancy/1`` msgpack; ``sparse`` sends only the non-free voxels."""
    labels = np.asarray(occupancy.labels, dtype=np.uint8)
    if labels.shape != GRID_SHAPE:
        raise WireError("labels", f"must have shape {list(GRID_SHAPE)}, got {list(labels.shape)}")
    flow = occupancy.flow if include_flow else None
    body: dict[str, Any] = {
        "format": OCCUPANCY_FORMAT,
        "scene_id": occupancy.scene_id,
        "grid": _grid_header(),
        "classes": list(CLASSES),
        "free_label": FREE_LABEL,
        "encoding": encoding,
    }
    if encoding == "dense":
        body["labels"] = encode_tensor(labels)
        if flow is not None:
            body["flow"] = encode_tensor(np.asarray(flow, dtype=np.float16))
    elif encoding == "sparse":
        indices = np.argwhere(labels != FREE_LABEL)  # [M, 3], C order
        body["indices"] = encode_tensor(indices.astype(np.uint16))
        body["labels"] = encode_tensor(labels[tuple(indices.T)])
        if flow is not None:
            body["flow"] = encode_tensor(np.asarray(flow, dtype=np.float16)[tuple(indices.T)])
    else:
        raise WireError("encoding", f"must be 'dense' or 'sparse', got {shown(encoding)}")
    return msgpack.packb(body, use_bin_type=True)


def decode_occupancy(body: bytes) -> Occupancy:
    """``drivepi.occupancy/1`` bytes (dense or sparse) → dense Occupancy (flow as float32)."""
    obj = unpack(body, max_bytes=len(body))
    if not isinstance(obj, dict) or obj.get("format") != OCCUPANCY_FORMAT:
        raise WireError("format", f"must be {OCCUPANCY_FORMAT!r}")
    grid = obj.get("grid")
    if not isinstance(grid, dict):
        raise WireError("grid", "must be a map with shape, voxel_size, range_min and frame")
    if grid.get("shape") != list(GRID_SHAPE):
        raise WireError("grid.shape", f"must be {list(GRID_SHAPE)}")
    scene = obj.get("scene_id")
    if scene is not None and not isinstance(scene, str):
        raise WireError("scene_id", "must be a string")
    size = math.prod(GRID_SHAPE)
    encoding = obj.get("encoding")
    flow: np.ndarray | None = None
    if encoding == "dense":
        labels = decode_tensor(obj.get("labels"), "labels", ("uint8",), max_elements=size)
        if labels.size != size:
            raise WireError("labels", f"dense labels must hold {size} voxels {list(GRID_SHAPE)}, got {labels.size}")
        labels = labels.reshape(GRID_SHAPE)
        if "flow" in obj:
            flow = decode_tensor(obj["flow"], "flow", ("float16", "float32"), max_elements=size * 2)
            if flow.size != size * 2:
                raise WireError("flow", f"dense flow must hold {size * 2} values {[*GRID_SHAPE, 2]}, got {flow.size}")
            flow = flow.reshape(*GRID_SHAPE, 2).astype(np.float32)
    elif encoding == "sparse":
        indices = decode_tensor(obj.get("indices"), "indices", ("uint16", "int32"), max_elements=size * 3)
        if indices.ndim != 2 or indices.shape[1] != 3:
            raise WireError("indices", "must have shape [M, 3]")
        if (indices.astype(np.int64) >= np.array(GRID_SHAPE)).any() or (indices < 0).any():
            raise WireError("indices", "lie outside the grid")
        values = decode_tensor(obj.get("labels"), "labels", ("uint8",), max_elements=size)
        if values.shape != (len(indices),):
            raise WireError("labels", "must have one label per index")
        labels = np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
        labels[tuple(indices.T)] = values
        if "flow" in obj:
            sparse_flow = decode_tensor(obj["flow"], "flow", ("float16", "float32"), max_elements=size * 2)
            if sparse_flow.shape != (len(indices), 2):
                raise WireError("flow", "must have shape [M, 2]")
            flow = np.zeros((*GRID_SHAPE, 2), dtype=np.float32)
            flow[tuple(indices.T)] = sparse_flow
    else:
        raise WireError("encoding", f"must be 'dense' or 'sparse', got {shown(encoding)}")
    if labels.max(initial=0) > FREE_LABEL:
        raise WireError("labels", f"must lie in 0…{FREE_LABEL}")
    return Occupancy(labels=labels, flow=flow, scene_id=scene)
