"""nuScenes sensor data → :class:`~drivepi.clients.wire.Scene` (numpy only; images pass through as JPEG bytes).

Two entry points:

- :func:`scene_from_frame` reads loose files plus their calibration in the layout of
  ``frame.json`` (one keyframe: ``lidar.file`` + ``lidar.lidar_to_ego``, ``cameras[]`` with ``file``,
  ``intrinsics``, ``cam_to_ego``, and ``ego_to_global``), paths relative to the JSON file.
- :class:`NuScenesTables` (and the one-shot :func:`scene_from_dataroot`) read a nuScenes dataroot
  (``v1.0-mini``, ``v1.0-trainval`` …): the ``sample``, ``sample_data``, ``calibrated_sensor``,
  ``ego_pose`` and ``sensor`` JSON tables. They are read directly rather than through
  ``nuscenes-devkit``, because the devkit pins ``numpy<2`` and the client must install beside numpy 2.

Geometry, as the nuScenes devkit and mmdetection3d do it: LIDAR_TOP points go sensor → ego with the
lidar's ``calibrated_sensor``; each previous sweep goes sensor → its own ego pose → global → the
keyframe's ego frame, with its time lag (keyframe time − sweep time, seconds) in column 4. Each
camera's ``cam_to_ego`` likewise goes through that camera's own ego pose, so the car's motion between
the camera's exposure and the LiDAR keyframe (≈0.4 m at 10 m/s) does not shift the picture.

Ego status: from the CAN bus expansion (``<dataroot>/can_bus/<scene>_pose.json``) when present, else
from the LIDAR_TOP ego poses of the last ~0.5 s (backward differences, so nothing from the future is
used), else ``None`` — the model then sees zeros with the ego mask off. nuScenes has no navigation
command; pass ``command`` to set one.

Example::

    scene = scene_from_frame("nuscenes-sample/frame.json")
    tables = NuScenesTables("/data/nuscenes", "v1.0-mini")
    scene = tables.scene("ca9a282c9e77460f8360f564131a8af5", num_sweeps=9)
    body = encode_scene(scene)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .wire import CAMERA_NAMES, COMMANDS, Camera, Ego, Scene, WireError

LIDAR_CHANNEL = "LIDAR_TOP"
TABLES = ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")
# Ego motion from poses: velocity over the last BASELINE_S, acceleration from the two baselines before now.
POSE_BASELINE_S = 0.25
CAN_MAX_AGE_S = 0.5  # an older CAN message says nothing about now


class NuScenesError(WireError):
    """The nuScenes input is missing or inconsistent; ``field`` names where, ``reason`` says why."""


# ---------------------------------------------------------------------------------------------- geometry


def quaternion_matrix(quaternion: Sequence[float]) -> np.ndarray:
    """3×3 rotation of a nuScenes quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """4×4 transform of a nuScenes record's ``translation`` [3] and ``rotation`` quaternion [w, x, y, z]."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrix(rotation)
    matrix[:3, 3] = translation
    return matrix


def rigid_inverse(matrix: np.ndarray) -> np.ndarray:
    inverse = np.eye(4)
    inverse[:3, :3] = matrix[:3, :3].T
    inverse[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return inverse


def load_points(path: str | os.PathLike) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` LiDAR file: float32 [N, 5] (x, y, z, intensity 0…255, ring) in the sensor frame."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 5:
        raise NuScenesError(str(path), f"holds {raw.size} float32 values, not a multiple of 5 (x, y, z, intensity, ring)")
    return raw.reshape(-1, 5)


@dataclass
class LidarSweep:
    """One LIDAR_TOP sweep as recorded: points in the sensor frame, where the sensor and the car were, when.

    Example::

        LidarSweep(load_points(path), lidar_to_ego, ego_to_global, timestamp=1532402927.647951)
    """

    points: np.ndarray  # [N, ≥4] x, y, z, intensity, … in the sensor frame
    lidar_to_ego: np.ndarray  # [4, 4]
    ego_to_global: np.ndarray  # [4, 4]
    timestamp: float  # seconds


def merge_sweeps(sweeps: Sequence[LidarSweep]) -> np.ndarray:
    """[P, 5] float32 (x, y, z, intensity, time lag) in the ego frame of ``sweeps[0]``, the keyframe."""
    keyframe = sweeps[0]
    global_to_keyframe = rigid_inverse(keyframe.ego_to_global)
    merged = []
    for sweep in sweeps:
        to_ego = global_to_keyframe @ sweep.ego_to_global @ sweep.lidar_to_ego  # sensor → its ego → global → keyframe ego
        xyz = sweep.points[:, :3].astype(np.float64) @ to_ego[:3, :3].T + to_ego[:3, 3]  # (N, 3)
        lag = np.full(len(xyz), max(0.0, keyframe.timestamp - sweep.timestamp))
        merged.append(np.column_stack([xyz, sweep.points[:, 3], lag]))  # (N, 5)
    return np.concatenate(merged).astype(np.float32)


def ego_from_poses(poses: Sequence[tuple[float, np.ndarray]], command: str | None = None) -> Ego | None:
    """Ego status from ``(timestamp s, ego_to_global)`` poses, newest first, by backward differences.

    Velocity and yaw rate come from now and the pose ``POSE_BASELINE_S`` earlier, acceleration from the
    velocity over the baseline before that; all in the current ego frame. None with fewer than two poses.
    """
    now_t, now = poses[0]
    picked = [(now_t, now)]
    for t, pose in poses[1:]:
        if picked[-1][0] - t >= POSE_BASELINE_S * 0.8:  # ego poses come at ~20 Hz: take the first far enough back
            picked.append((t, pose))
            if len(picked) == 3:
                break
    if len(picked) < 2:
        return None
    to_ego = now[:3, :3].T  # global → current ego axes

    def velocity(newer: tuple[float, np.ndarray], older: tuple[float, np.ndarray]) -> np.ndarray:
        return (newer[1][:3, 3] - older[1][:3, 3]) / (newer[0] - older[0])  # (3,) global frame

    v_now = velocity(picked[0], picked[1])
    yaw_rate = _wrap(_yaw(picked[0][1]) - _yaw(picked[1][1])) / (picked[0][0] - picked[1][0])
    acceleration = np.zeros(3)
    if len(picked) == 3:
        dt = (picked[0][0] - picked[2][0]) / 2  # between the two velocity midpoints
        acceleration = (v_now - velocity(picked[1], picked[2])) / dt
    v_ego, a_ego = to_ego @ v_now, to_ego @ acceleration
    return Ego((float(v_ego[0]), float(v_ego[1])), (float(a_ego[0]), float(a_ego[1])), float(yaw_rate), command)


def _yaw(pose: np.ndarray) -> float:
    return math.atan2(pose[1, 0], pose[0, 0])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _check_command(command: str | None) -> None:
    if command is not None and command not in COMMANDS:
        raise NuScenesError("command", f"must be one of {list(COMMANDS)}, got {command!r}")


# ---------------------------------------------------------------------------------------------- frame.json


def _field(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise NuScenesError(f"{where}.{key}", "is missing")
    return obj[key]


def _matrix(value: Any, where: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.zeros(0)
    if matrix.shape != shape or not np.isfinite(matrix).all():
        raise NuScenesError(where, f"must be a finite {shape[0]}×{shape[1]} matrix")
    return matrix


def _read_frame(frame: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """``frame.json`` (or the folder holding it): its path and its parsed contents."""
    path = Path(frame)
    if path.is_dir():
        path = path / "frame.json"
    try:
        return path, json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise NuScenesError(str(path), f"is not valid JSON ({exc})") from exc


def scene_from_frame(frame: str | os.PathLike, ego: Ego | None = None) -> Scene:
    """A Scene from ``frame.json`` (or the folder holding it) and the files it names.

    The frame holds one sweep and one ego pose, so the time lag is 0 and ``ego`` is whatever is passed.
    """
    path, spec = _read_frame(frame)
    folder = path.parent
    lidar = _field(spec, "lidar", "frame")
    lidar_to_ego = _matrix(_field(lidar, "lidar_to_ego", "frame.lidar"), "frame.lidar.lidar_to_ego", (4, 4))
    points = load_points(folder / _field(lidar, "file", "frame.lidar"))
    # One sweep: merging it with itself only moves it into the ego frame, with time lag 0.
    merged = merge_sweeps([LidarSweep(points, lidar_to_ego, np.eye(4), 0.0)])
    cameras = []
    for i, cam in enumerate(_field(spec, "cameras", "frame")):
        where = f"frame.cameras[{i}]"
        intrinsics = _matrix(_field(cam, "intrinsics", where), f"{where}.intrinsics", (3, 3))
        cam_to_ego = _matrix(_field(cam, "cam_to_ego", where), f"{where}.cam_to_ego", (4, 4))
        image = (folder / _field(cam, "file", where)).read_bytes()
        cameras.append(Camera(str(_field(cam, "name", where)), image, intrinsics, cam_to_ego))
    timestamp = spec.get("timestamp")
    return Scene(merged, cameras, ego, None if timestamp is None else float(timestamp))


def boxes_from_frame(frame: str | os.PathLike) -> tuple[np.ndarray, list[str]]:
    """The annotated boxes of ``frame.json`` in the ego frame: float64 [M, 7] (x, y, z of the gravity centre,
    length, width, height, yaw) and their class names; none when the frame carries no ``boxes``.

    The frame gives them in the LIDAR_TOP frame with the length along the yaw (what the points inside them
    confirm: that convention matches the boxes' ``num_lidar_pts``, the swapped one misses most).
    """
    _, spec = _read_frame(frame)
    lidar_to_ego = _matrix(_field(_field(spec, "lidar", "frame"), "lidar_to_ego", "frame.lidar"),
                           "frame.lidar.lidar_to_ego", (4, 4))
    turn = math.atan2(lidar_to_ego[1, 0], lidar_to_ego[0, 0])
    rows, names = [], []
    for i, box in enumerate(spec.get("boxes") or []):
        where = f"frame.boxes[{i}]"
        centre = lidar_to_ego @ np.append(np.asarray(_field(box, "center", where), dtype=np.float64), 1.0)
        size = np.asarray(_field(box, "size", where), dtype=np.float64)
        if centre.shape != (4,) or size.shape != (3,):
            raise NuScenesError(where, "center and size must hold 3 numbers each")
        rows.append([*centre[:3], *size, _wrap(float(_field(box, "yaw", where)) + turn)])
        names.append(str(_field(box, "label", where)))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7), names


# ---------------------------------------------------------------------------------------------- dataroot


class NuScenesTables:
    """The tables of one nuScenes release, read straight from ``<dataroot>/<version>/*.json``.

    Load once, convert many samples (the trainval tables take a while to parse).

    Example::

        tables = NuScenesTables("/data/nuscenes", "v1.0-mini")
        scene = tables.scene(tables.sample_tokens()[0], num_sweeps=9, command="straight")
    """

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-mini") -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        folder = self.dataroot / version
        if not folder.is_dir():
            raise NuScenesError("dataroot", f"{folder} is not a directory; expected the JSON tables of {version} there")
        self._tables = {name: self._read(folder / f"{name}.json") for name in TABLES}
        self._can: dict[str, list[dict[str, Any]]] = {}  # scene token → CAN bus pose messages
        self._channels = {token: record["channel"] for token, record in self._tables["sensor"].items()}
        # (sample token, channel) → its keyframe sample_data record, as the devkit's sample["data"] holds it.
        self._keyframes: dict[tuple[str, str], dict[str, Any]] = {}
        for record in self._tables["sample_data"].values():
            if record.get("is_key_frame"):
                channel = self._channel(record)
                self._keyframes[(record["sample_token"], channel)] = record

    @staticmethod
    def _read(path: Path) -> dict[str, dict[str, Any]]:
        if not path.is_file():
            raise NuScenesError("dataroot", f"{path} is missing (needed: {', '.join(t + '.json' for t in TABLES)})")
        try:
            records = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise NuScenesError(path.name, f"is not valid JSON ({exc})") from exc
        if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r for r in records):
            raise NuScenesError(path.name, "must be a JSON list of records with a 'token'")
        return {record["token"]: record for record in records}

    def get(self, table: str, token: str) -> dict[str, Any]:
        record = self._tables[table].get(token)
        if record is None:
            raise NuScenesError(table, f"token {token!r} is not in {self.version}/{table}.json")
        return record

    def sample_tokens(self) -> list[str]:
        """Every sample token, in time order."""
        return sorted(self._tables["sample"], key=lambda token: self._tables["sample"][token]["timestamp"])

    def _channel(self, sample_data: dict[str, Any]) -> str:
        sensor = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])["sensor_token"]
        return self._channels.get(sensor, "")

    def _calibration(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        return self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])

    def _ego_to_global(self, sample_data: dict[str, Any]) -> np.ndarray:
        pose = self.get("ego_pose", sample_data["ego_pose_token"])
        return pose_matrix(pose["translation"], pose["rotation"])

    def _file(self, sample_data: dict[str, Any]) -> Path:
        path = self.dataroot / sample_data["filename"]
        if not path.is_file():
            raise NuScenesError("sample_data.filename", f"{path} is missing (is the dataroot complete? "
                                "Previous sweeps need sweeps/; num_sweeps=0 reads samples/ only)")
        return path

    def _sweep(self, sample_data: dict[str, Any]) -> LidarSweep:
        calibration = self._calibration(sample_data)
        return LidarSweep(load_points(self._file(sample_data)),
                          pose_matrix(calibration["translation"], calibration["rotation"]),
                          self._ego_to_global(sample_data), sample_data["timestamp"] * 1e-6)

    def _history(self, sample_data: dict[str, Any], seconds: float) -> list[dict[str, Any]]:
        """``sample_data`` and the records before it on its channel, back ``seconds`` (newest first)."""
        chain = [sample_data]
        while chain[-1].get("prev") and (sample_data["timestamp"] - chain[-1]["timestamp"]) * 1e-6 < seconds:
            chain.append(self.get("sample_data", chain[-1]["prev"]))
        return chain

    def scene(self, sample_token: str, num_sweeps: int = 0, command: str | None = None) -> Scene:
        """The keyframe ``sample_token`` as a Scene: LIDAR_TOP plus ``num_sweeps`` previous sweeps, six cameras."""
        _check_command(command)
        if num_sweeps < 0:
            raise NuScenesError("num_sweeps", f"must be ≥ 0, got {num_sweeps}")
        sample = self.get("sample", sample_token)
        points = None
        ego_to_global = None
        lidar = self._keyframes.get((sample_token, LIDAR_CHANNEL))
        if lidar is not None:
            chain = [lidar]
            while len(chain) <= num_sweeps and chain[-1].get("prev"):
                chain.append(self.get("sample_data", chain[-1]["prev"]))
            points = merge_sweeps([self._sweep(record) for record in chain])
            ego_to_global = self._ego_to_global(lidar)
        cameras = []
        for name in CAMERA_NAMES:
            record = self._keyframes.get((sample_token, name))
            if record is None:
                continue
            calibration = self._calibration(record)
            cam_to_ego = pose_matrix(calibration["translation"], calibration["rotation"])
            if ego_to_global is not None:  # through the camera's own ego pose into the LiDAR keyframe's
                cam_to_ego = rigid_inverse(ego_to_global) @ self._ego_to_global(record) @ cam_to_ego
            intrinsics = _matrix(calibration.get("camera_intrinsic"), f"calibrated_sensor[{name}].camera_intrinsic", (3, 3))
            cameras.append(Camera(name, self._file(record).read_bytes(), intrinsics, cam_to_ego))
        if points is None and not cameras:
            raise NuScenesError("sample", f"sample {sample_token} has no LIDAR_TOP or camera keyframe in sample_data")
        ego = self._can_ego(sample, command) or (self._pose_ego(lidar, command) if lidar is not None else None)
        if ego is None and command is not None:
            ego = Ego(command=command)  # the wire's ego status is all or nothing: a command alone means zeros
        return Scene(points, cameras, ego, sample["timestamp"] * 1e-6)

    def _can_messages(self, scene_token: str) -> list[dict[str, Any]]:
        """The CAN bus pose messages of a scene ([] without the expansion), read once per scene."""
        if scene_token not in self._can:
            can_bus = self.dataroot / "can_bus"
            scene_file = self.dataroot / self.version / "scene.json"
            messages: list[dict[str, Any]] = []
            if can_bus.is_dir() and scene_file.is_file():
                name = self._read(scene_file).get(scene_token, {}).get("name")
                messages_file = can_bus / f"{name}_pose.json"
                if name is not None and messages_file.is_file():  # some scenes have no CAN data (the devkit's blacklist)
                    messages = json.loads(messages_file.read_text())
            self._can[scene_token] = messages
        return self._can[scene_token]

    def _pose_ego(self, lidar: dict[str, Any], command: str | None) -> Ego | None:
        chain = self._history(lidar, 2.5 * POSE_BASELINE_S)
        return ego_from_poses([(record["timestamp"] * 1e-6, self._ego_to_global(record)) for record in chain], command)

    def _can_ego(self, sample: dict[str, Any], command: str | None) -> Ego | None:
        """Ego status from the CAN bus expansion's pose messages (ego frame), if it is installed."""
        messages = self._can_messages(sample.get("scene_token", ""))
        earlier = [m for m in messages if m["utime"] <= sample["timestamp"]]  # the latest one not from the future
        if not earlier:
            return None
        latest = max(earlier, key=lambda m: m["utime"])
        if (sample["timestamp"] - latest["utime"]) * 1e-6 > CAN_MAX_AGE_S:
            return None
        vel, accel = latest["vel"], latest["accel"]
        return Ego((float(vel[0]), float(vel[1])), (float(accel[0]), float(accel[1])),
                   float(latest["rotation_rate"][2]), command)


def scene_from_dataroot(dataroot: str | os.PathLike, sample_token: str, version: str = "v1.0-mini",
                        num_sweeps: int = 0, command: str | None = None) -> Scene:
    """One sample of a nuScenes dataroot as a Scene (see :meth:`NuScenesTables.scene`)."""
    return NuScenesTables(dataroot, version).scene(sample_token, num_sweeps, command)
