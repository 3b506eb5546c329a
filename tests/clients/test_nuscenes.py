"""The nuScenes adapter on the real sample frame: loose files + frame.json, and a tiny dataroot built from it.

The checks are the ones a wrong transform fails: the ground lies at z = 0 in the ego frame, and the
annotated boxes (LIDAR_TOP frame, moved with the frame's own calibration) hold as many points as
nuScenes counted in them. The fake dataroot writes the real calibration as nuScenes' JSON tables
(quaternions) and puts the car on a known curve, so sweeps, camera timing and ego status have exact
expected values.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from support import NUSCENES_SAMPLE

from drivepi.clients.nuscenes import (
    NuScenesError,
    NuScenesTables,
    boxes_from_frame,
    load_points,
    scene_from_dataroot,
    scene_from_frame,
)
from drivepi.clients.wire import CAMERA_NAMES, decode_scene, encode_scene
from drivepi.model.metrics.objects import in_boxes
from drivepi.service.cli import main as cli_main

SAMPLE = NUSCENES_SAMPLE
SAMPLE_TOKEN = "ca9a282c9e77460f8360f564131a8af5"
SCENE_NAME = "scene-0103"
SWEEP_DT = 0.05  # LIDAR_TOP spins at 20 Hz
NUM_PREVIOUS = 10  # sweeps before the keyframe in the fake dataroot (0.5 s of poses)

pytestmark = pytest.mark.skipif(not (SAMPLE / "frame.json").exists(), reason=f"the nuScenes sample is not at {SAMPLE}")


@pytest.fixture(scope="module")
def frame() -> dict:
    return json.loads((SAMPLE / "frame.json").read_text())


@pytest.fixture(scope="module")
def scene():
    return scene_from_frame(SAMPLE / "frame.json")


# ------------------------------------------------------------------------------------------ geometry helpers


def ground_height(points: np.ndarray) -> float:
    """The most common height (0.1 m bins) of the points 3–30 m away: the road surface."""
    distance = np.hypot(points[:, 0], points[:, 1])
    near = points[(distance > 3) & (distance < 30), 2]
    counts, edges = np.histogram(near, bins=np.arange(-4.0, 4.0, 0.1))
    return float(edges[counts.argmax()] + 0.05)


def box_agreement(points: np.ndarray, frame: dict) -> float:
    """The share of the frame's boxes with ≥ 5 annotated points whose count of ``points`` (ego frame) inside
    the box, as ``boxes_from_frame`` moves it into the ego frame, matches nuScenes' (±20%, ±2)."""
    boxes, _ = boxes_from_frame(SAMPLE / "frame.json")
    counted = [(int(inside.sum()), box["num_lidar_pts"]) for inside, box in
               zip(in_boxes(points[:, :3].astype(np.float64), boxes), frame["boxes"]) if box["num_lidar_pts"] >= 5]
    return float(np.mean([abs(got - want) <= max(2, 0.2 * want) for got, want in counted]))


# ------------------------------------------------------------------------------------------ frame.json


def test_frame_points_are_in_the_ego_frame(scene, frame):
    raw = load_points(SAMPLE / frame["lidar"]["file"])
    points = scene.lidar_points
    assert points.shape == (len(raw), 5) and points.dtype == np.float32
    np.testing.assert_array_equal(points[:, 3], raw[:, 3])  # intensity kept (nuScenes scale 0…255)
    assert (points[:, 4] == 0).all()  # one sweep: no time lag (the ring column is dropped)
    assert abs(ground_height(points)) < 0.3
    # Level, not tilted: the road is at z = 0 ahead of and behind the car.
    assert abs(ground_height(points[points[:, 0] > 0])) < 0.3 and abs(ground_height(points[points[:, 0] < 0])) < 0.3
    assert abs(ground_height(raw)) > 1.5  # the sensor sits 1.84 m up: the check tells the frames apart


def test_frame_boxes_hold_their_points(scene, frame):
    boxes, names = boxes_from_frame(SAMPLE)
    assert boxes.shape == (len(frame["boxes"]), 7) and names == [box["label"] for box in frame["boxes"]]
    assert box_agreement(scene.lidar_points, frame) >= 0.9
    # The same check fails for the classic mistakes: no transform, the rotation transposed.
    raw = load_points(SAMPLE / frame["lidar"]["file"])
    lidar_to_ego = np.asarray(frame["lidar"]["lidar_to_ego"])
    transposed = raw[:, :3] @ lidar_to_ego[:3, :3] + lidar_to_ego[:3, 3]
    assert box_agreement(raw, frame) < 0.3 and box_agreement(transposed, frame) < 0.3


def test_frame_cameras_and_wire_round_trip(scene, frame):
    assert [camera.name for camera in scene.cameras] == [camera["name"] for camera in frame["cameras"]]
    front = scene.cameras[0]
    assert front.image == (SAMPLE / "CAM_FRONT.jpg").read_bytes()  # passed through, not re-encoded
    np.testing.assert_allclose(front.intrinsics, frame["cameras"][0]["intrinsics"])
    np.testing.assert_allclose(front.cam_to_ego, frame["cameras"][0]["cam_to_ego"])
    assert scene.ego is None and scene.timestamp == frame["timestamp"]
    decoded = decode_scene(encode_scene(scene))  # the service's validation accepts it
    assert len(decoded.cameras) == 6 and np.array_equal(decoded.lidar_points, scene.lidar_points)


def test_frame_errors_name_the_field(tmp_path, frame):
    broken = {**frame, "lidar": {k: v for k, v in frame["lidar"].items() if k != "lidar_to_ego"}}
    (tmp_path / "frame.json").write_text(json.dumps(broken))
    with pytest.raises(NuScenesError) as error:
        scene_from_frame(tmp_path)
    assert error.value.field == "frame.lidar.lidar_to_ego"
    (tmp_path / "frame.json").write_text(json.dumps({**frame, "cameras": [{**frame["cameras"][0], "intrinsics": [1, 2]}]}))
    (tmp_path / "LIDAR_TOP.bin").symlink_to(SAMPLE / "LIDAR_TOP.bin")
    with pytest.raises(NuScenesError, match="3×3"):
        scene_from_frame(tmp_path)


def test_frame_boxes_are_optional_and_checked(tmp_path, frame):
    (tmp_path / "frame.json").write_text(json.dumps({k: v for k, v in frame.items() if k != "boxes"}))
    boxes, names = boxes_from_frame(tmp_path)
    assert boxes.shape == (0, 7) and names == []
    (tmp_path / "frame.json").write_text(json.dumps({**frame, "boxes": [{**frame["boxes"][0], "size": [1.0, 2.0]}]}))
    with pytest.raises(NuScenesError, match="3 numbers") as error:
        boxes_from_frame(tmp_path)
    assert error.value.field == "frame.boxes[0]"


# ------------------------------------------------------------------------------------------ a fake dataroot


def matrix_quaternion(matrix: np.ndarray) -> list[float]:
    """[w, x, y, z] of a (nearly orthonormal) rotation: what nuScenes' tables store."""
    u, _, vt = np.linalg.svd(matrix[:3, :3])
    r = u @ vt  # the nearest rotation (the frame's matrices are rounded to 8 digits)
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return [w, x, y, z]


def motion(tau: float, speed: float, yaw_rate: float) -> np.ndarray:
    """Ego pose at time ``tau`` relative to the keyframe's, driving a circle arc at constant speed (4×4)."""
    yaw = yaw_rate * tau
    if yaw_rate:
        x, y = speed / yaw_rate * math.sin(yaw), speed / yaw_rate * (1 - math.cos(yaw))
    else:
        x, y = speed * tau, 0.0
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = x, y
    return pose


def write_dataroot(root: Path, frame: dict, speed: float = 0.0, yaw_rate: float = 0.0,
                   can_velocity: tuple[float, float] | None = None) -> Path:
    """A v1.0-mini dataroot with the real sample: keyframe, ``NUM_PREVIOUS`` earlier sweeps, six cameras.

    Every sensor reading gets an ego pose on the same arc (``motion``), so the adapter's chains
    (sensor → ego → global → keyframe ego) have exact expected values.
    """
    tables: dict[str, list[dict]] = {name: [] for name in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")}
    t0 = frame["timestamp"]
    ego0 = np.asarray(frame["ego_to_global"])

    def add(channel: str, modality: str, sensor_to_ego: np.ndarray, intrinsic: list) -> str:
        tables["sensor"].append({"token": f"sensor-{channel}", "channel": channel, "modality": modality})
        token = f"calib-{channel}"
        tables["calibrated_sensor"].append({"token": token, "sensor_token": f"sensor-{channel}",
                                            "translation": sensor_to_ego[:3, 3].tolist(),
                                            "rotation": matrix_quaternion(sensor_to_ego), "camera_intrinsic": intrinsic})
        return token

    def reading(token: str, calib: str, seconds: float, filename: str, source: Path, key: bool,
                prev: str = "", fileformat: str = "jpg") -> None:
        pose = ego0 @ motion(seconds - t0, speed, yaw_rate)
        tables["ego_pose"].append({"token": f"pose-{token}", "timestamp": round(seconds * 1e6),
                                   "rotation": matrix_quaternion(pose), "translation": pose[:3, 3].tolist()})
        tables["sample_data"].append({
            "token": token, "sample_token": SAMPLE_TOKEN, "ego_pose_token": f"pose-{token}",
            "calibrated_sensor_token": calib, "timestamp": round(seconds * 1e6), "fileformat": fileformat,
            "is_key_frame": key, "height": 0, "width": 0, "filename": filename, "prev": prev, "next": "",
        })
        (root / filename).parent.mkdir(parents=True, exist_ok=True)
        (root / filename).symlink_to(source)

    lidar_calib = add("LIDAR_TOP", "lidar", np.asarray(frame["lidar"]["lidar_to_ego"]), [])
    lidar_file = SAMPLE / frame["lidar"]["file"]
    for k in range(NUM_PREVIOUS + 1):  # sweep k is k·50 ms old; k = 0 is the keyframe
        folder = "samples" if k == 0 else "sweeps"
        reading(f"lidar-{k}", lidar_calib, t0 - k * SWEEP_DT, f"{folder}/LIDAR_TOP/sweep{k}.pcd.bin", lidar_file,
                key=k == 0, prev=f"lidar-{k + 1}" if k < NUM_PREVIOUS else "", fileformat="pcd")
    for camera in frame["cameras"]:
        calib = add(camera["name"], "camera", np.asarray(camera["cam_to_ego"]), camera["intrinsics"])
        reading(f"cam-{camera['name']}", calib, camera["timestamp"], f"samples/{camera['name']}/{camera['file']}",
                SAMPLE / camera["file"], key=True)
    tables["sample"].append({"token": SAMPLE_TOKEN, "timestamp": round(t0 * 1e6), "prev": "", "next": "",
                             "scene_token": "scene-token"})
    tables["scene"] = [{"token": "scene-token", "name": SCENE_NAME, "first_sample_token": SAMPLE_TOKEN}]
    (root / "v1.0-mini").mkdir(parents=True)
    for name, records in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(records))
    if can_velocity is not None:
        (root / "can_bus").mkdir()
        messages = [{"utime": round((t0 - 0.02) * 1e6), "vel": [*can_velocity, 0.0], "accel": [0.4, 0.1, 9.8],
                     "rotation_rate": [0.0, 0.0, 0.05]},
                    {"utime": round((t0 + 0.02) * 1e6), "vel": [99.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.8],
                     "rotation_rate": [0.0, 0.0, 0.0]}]  # from the future: must not be used
        (root / "can_bus" / f"{SCENE_NAME}_pose.json").write_text(json.dumps(messages))
    return root


@pytest.fixture(scope="module")
def parked(tmp_path_factory, frame) -> Path:
    return write_dataroot(tmp_path_factory.mktemp("parked"), frame)


@pytest.fixture(scope="module")
def driving(tmp_path_factory, frame) -> Path:
    """The car at 8 m/s on a left curve (0.2 rad/s)."""
    return write_dataroot(tmp_path_factory.mktemp("driving"), frame, speed=8.0, yaw_rate=0.2)


def test_dataroot_matches_the_frame_files(parked, scene):
    """Same data, two layouts: the tables (quaternions) give the scene that frame.json (matrices) gives."""
    from_tables = scene_from_dataroot(parked, SAMPLE_TOKEN)
    np.testing.assert_allclose(from_tables.lidar_points, scene.lidar_points, atol=2e-4)
    by_name = {camera.name: camera for camera in from_tables.cameras}
    assert list(by_name) == list(CAMERA_NAMES)
    for camera in scene.cameras:
        assert by_name[camera.name].image == camera.image
        np.testing.assert_allclose(by_name[camera.name].intrinsics, camera.intrinsics)
        np.testing.assert_allclose(by_name[camera.name].cam_to_ego, camera.cam_to_ego, atol=1e-6)
    assert from_tables.ego.velocity == pytest.approx((0.0, 0.0))  # ten sweeps of ego poses, standing still
    assert from_tables.timestamp == pytest.approx(scene.timestamp)


def test_dataroot_sweeps_move_with_their_ego_pose(driving, scene, frame):
    merged = scene_from_dataroot(driving, SAMPLE_TOKEN, num_sweeps=2).lidar_points
    keyframe = scene.lidar_points
    assert len(merged) == 3 * len(keyframe)
    lags = merged[:, 4]
    np.testing.assert_allclose(np.unique(lags), [0.0, SWEEP_DT, 2 * SWEEP_DT], atol=1e-6)
    for k in (1, 2):
        # The same sensor reading, taken k·50 ms earlier, seen from the car where it is now.
        expected = motion(-k * SWEEP_DT, 8.0, 0.2)
        want = keyframe[:, :3] @ expected[:3, :3].T + expected[:3, 3]
        np.testing.assert_allclose(merged[np.isclose(lags, k * SWEEP_DT), :3], want, atol=2e-3)
    assert np.median(np.linalg.norm(want - keyframe[:, :3], axis=1)) > 0.5  # 0.8 m travelled: the check has teeth
    # Annotated boxes still hold the keyframe's points (the keyframe is where they were labelled).
    assert box_agreement(merged[lags == 0], frame) >= 0.9


def test_dataroot_cameras_are_motion_compensated(driving, frame):
    cameras = {camera.name: camera for camera in scene_from_dataroot(driving, SAMPLE_TOKEN).cameras}
    for spec in frame["cameras"]:
        expected = motion(spec["timestamp"] - frame["timestamp"], 8.0, 0.2) @ np.asarray(spec["cam_to_ego"])
        np.testing.assert_allclose(cameras[spec["name"]].cam_to_ego, expected, atol=1e-5)
    # CAM_FRONT fired 35 ms before the LiDAR: at 8 m/s it sits 0.28 m behind its mounting position.
    front = next(spec for spec in frame["cameras"] if spec["name"] == "CAM_FRONT")
    shift = cameras["CAM_FRONT"].cam_to_ego[:3, 3] - np.asarray(front["cam_to_ego"])[:3, 3]
    assert shift[0] == pytest.approx(8.0 * (front["timestamp"] - frame["timestamp"]), abs=0.01)


def test_dataroot_ego_status_from_poses(driving):
    ego = scene_from_dataroot(driving, SAMPLE_TOKEN, command="left").ego
    assert ego is not None and ego.command == "left"
    assert ego.velocity == pytest.approx((8.0, 0.0), abs=0.25)
    assert ego.yaw_rate == pytest.approx(0.2, abs=0.01)
    assert ego.acceleration == pytest.approx((0.0, 8.0 * 0.2), abs=0.3)  # centripetal, to the left


def test_dataroot_ego_status_from_can_bus(tmp_path, frame):
    root = write_dataroot(tmp_path, frame, speed=8.0, can_velocity=(5.5, 0.1))
    ego = NuScenesTables(root).scene(SAMPLE_TOKEN).ego
    assert ego.velocity == pytest.approx((5.5, 0.1)) and ego.acceleration == pytest.approx((0.4, 0.1))
    assert ego.yaw_rate == pytest.approx(0.05) and ego.command is None


def test_dataroot_errors_name_the_field(parked, tmp_path):
    tables = NuScenesTables(parked, "v1.0-mini")
    with pytest.raises(NuScenesError) as error:
        tables.scene("0" * 32)
    assert error.value.field == "sample" and "0" * 32 in error.value.reason
    with pytest.raises(NuScenesError) as error:
        tables.scene(SAMPLE_TOKEN, command="sideways")
    assert error.value.field == "command"
    with pytest.raises(NuScenesError) as error:
        NuScenesTables(parked, "v1.0-trainval")
    assert error.value.field == "dataroot" and "v1.0-trainval" in error.value.reason
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "v1.0-mini" / "sample.json").write_text("[]")
    with pytest.raises(NuScenesError, match="sample_data.json is missing"):
        NuScenesTables(tmp_path)


# ------------------------------------------------------------------------------------------ the CLI command


def test_cli_converts_both_layouts(parked, scene, tmp_path, capsys):
    out = tmp_path / "frame.msgpack"
    cli_main(["scene", "from-nuscenes", "--frame", str(SAMPLE / "frame.json"), "--out", str(out)])
    assert decode_scene(out.read_bytes()).lidar_points.shape == scene.lidar_points.shape
    printed = capsys.readouterr().out
    assert "34688 points" in printed and "6 cameras" in printed

    out = tmp_path / "tables.msgpack"
    cli_main(["scene", "from-nuscenes", "--dataroot", str(parked), "--version", "v1.0-mini", "--sample", SAMPLE_TOKEN,
              "--sweeps", "3", "--command", "straight", "--out", str(out)])
    converted = decode_scene(out.read_bytes())
    assert len(converted.lidar_points) == 4 * len(scene.lidar_points) and converted.ego.command == "straight"
    assert "4 sweeps" in capsys.readouterr().out


def test_cli_conversion_errors_exit_nonzero(parked, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli_main(["scene", "from-nuscenes", "--dataroot", str(parked), "--sample", "nope", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 1
    err = capsys.readouterr().err
    assert "sample" in err and "nope" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()
