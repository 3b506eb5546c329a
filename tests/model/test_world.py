"""Synthetic world: determinism, sensors and ground truth agree with each other."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from drivepi.clients import wire
from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, MOVABLE_CLASSES, RANGE_MIN, VOXEL_SIZE
from drivepi.model import prompts
from drivepi.model.metrics.objects import in_boxes
from drivepi.model.world import AgentSpec, CameraConfig, LidarConfig, WorldConfig, generate_scene
from drivepi.model.world.builder import build_world
from drivepi.model.world.cameras import CAMERA_CLASS_COLORS, camera_rig
from drivepi.model.world.ego import COMMAND_LATERAL, STOP_ACTION, STOP_DISTANCE
from drivepi.model.world.geometry import Boxes, footprint_corners, footprints_overlap
from drivepi.model.world.groundtruth import GROUND_LEVEL

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def scenes():
    return {seed: generate_scene(seed) for seed in SEEDS}


def voxel_index(xyz: np.ndarray) -> np.ndarray:
    return np.floor((xyz - np.array(RANGE_MIN)) / VOXEL_SIZE).astype(np.int64)


def dilate(mask: np.ndarray) -> np.ndarray:
    """3×3×3 dilation of a boolean grid (no wrap-around)."""
    padded = np.pad(mask, 1)
    out = np.zeros_like(mask)
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out |= padded[dx : dx + mask.shape[0], dy : dy + mask.shape[1], dz : dz + mask.shape[2]]
    return out


def test_same_seed_same_scene_and_different_seeds_differ(scenes):
    scene, truth = scenes[0]
    again, truth_again = generate_scene(0)
    assert wire.encode_scene(scene) == wire.encode_scene(again)
    np.testing.assert_array_equal(truth.labels, truth_again.labels)
    np.testing.assert_array_equal(truth.flow, truth_again.flow)
    np.testing.assert_array_equal(truth.boxes, truth_again.boxes)
    other_scene, other_truth = scenes[1]
    assert wire.encode_scene(other_scene) != wire.encode_scene(scene)
    assert (other_truth.labels != truth.labels).mean() > 0.01


def test_encoded_scene_passes_wire_validation(scenes):
    scene, _ = scenes[0]
    decoded = wire.decode_scene(wire.encode_scene(scene))
    assert [camera.name for camera in decoded.cameras] == list(wire.CAMERA_NAMES)
    for camera in decoded.cameras:
        wire.check_rigid(camera.cam_to_ego, camera.name)
    assert decoded.ego is not None and decoded.ego.command in wire.COMMANDS
    assert decoded.lidar_points.dtype == np.float32 and decoded.lidar_points.shape[1] == 5


def test_scene_has_every_class_of_the_world(scenes):
    seen = set()
    for _, truth in scenes.values():
        seen |= set(np.unique(truth.labels).tolist())
        seen |= set(truth.box_labels.tolist())
    assert seen == set(range(len(CLASSES))), [CLASSES[label] for label in set(range(17)) - seen]
    world = build_world(np.random.default_rng(0), WorldConfig())
    assert set(world.agents.labels.tolist()) == set(range(len(MOVABLE_CLASSES)))


def test_agent_sizes_and_speeds_fit_their_class():
    world = build_world(np.random.default_rng(5), WorldConfig())
    agents = world.agents
    speeds = np.linalg.norm(agents.velocities, axis=1)
    names = [CLASSES[label] for label in agents.labels]
    for name, size, speed in zip(names, agents.sizes, speeds):
        if name == "pedestrian":
            assert size[0] < 1.2 and 1.2 < size[2] < 2.3 and speed < 2.0
        elif name in ("bus", "trailer"):
            assert size[0] > 6
        elif name == "car":
            assert 3.0 < size[0] < 6.5 and speed < 15
    assert (speeds == 0).any() and (speeds > 1).any()  # some parked, some moving
    moving = speeds > 0
    heading = np.stack([np.cos(agents.yaws), np.sin(agents.yaws)], axis=1)
    along = (agents.velocities[moving] * heading[moving]).sum(axis=1) / speeds[moving]
    assert (along > 0.99).all()  # they move the way they face


def test_agents_do_not_overlap():
    for seed in range(4):
        agents = build_world(np.random.default_rng(seed), WorldConfig()).agents
        corners = agents.corners_xy()
        for index in range(len(agents)):
            overlap = footprints_overlap(corners[index], corners)
            overlap[index] = False
            assert not overlap.any(), (seed, index)


def test_lidar_points_are_nuscenes_like(scenes):
    for scene, truth in scenes.values():
        points = scene.lidar_points
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 5
        assert 50_000 < len(points) <= 150_000
        lags = np.unique(points[:, 4])
        np.testing.assert_allclose(lags, 0.05 * np.arange(10), atol=1e-6)
        assert (points[:, 3] >= 0).all() and (points[:, 3] <= 255).all()
        newest = points[points[:, 4] == 0, :3] - truth.lidar_origins[0]
        assert np.linalg.norm(newest, axis=1).max() < 70.5  # max_range plus range noise
        np.testing.assert_allclose(truth.lidar_origins[0], (0.94, 0.0, 1.84), atol=1e-5)
        assert truth.lidar_origins.shape == (10, 3)


def test_newest_sweep_falls_in_occupied_voxels(scenes):
    for scene, truth in scenes.values():
        newest = scene.lidar_points[scene.lidar_points[:, 4] == 0]
        index = voxel_index(newest[:, :3])
        in_grid = ((index >= 0) & (index < np.array(GRID_SHAPE))).all(axis=1)
        near_occupied = dilate(truth.labels != FREE_LABEL)
        share = near_occupied[tuple(index[in_grid].T)].mean()
        assert share >= 0.9, share


def test_occlusion_hides_what_is_behind_a_wall():
    # A bus right beside the ego blocks the beams that would reach the cars behind it.
    config = WorldConfig(extra_agents=(AgentSpec("bus", x=1.5, y=5.0, size=(12.0, 2.9, 3.4)),
                                       AgentSpec("car", x=1.5, y=12.0)), with_cameras=False)
    scene, truth = generate_scene(11, config)
    newest = scene.lidar_points[scene.lidar_points[:, 4] == 0]
    behind = (np.abs(newest[:, 0] - 1.5) < 2.0) & (newest[:, 1] > 10.5) & (newest[:, 1] < 13.5) & (newest[:, 2] > 0.3)
    facing = (np.abs(newest[:, 0] - 1.5) < 5.0) & (np.abs(newest[:, 1] - 3.55) < 0.2)
    assert facing.sum() > 100 and behind.sum() == 0
    # The truth's count of returns (nuScenes' num_lidar_pts) says so too: the bus is hit, the car is not.
    (bus,) = np.flatnonzero(np.hypot(truth.boxes[:, 0] - 1.5, truth.boxes[:, 1] - 5.0) < 0.01)
    (car,) = np.flatnonzero(np.hypot(truth.boxes[:, 0] - 1.5, truth.boxes[:, 1] - 12.0) < 0.01)
    assert truth.box_returns[bus] >= facing.sum() and truth.box_returns[car] == 0


def test_box_returns_are_the_newest_sweeps_returns_on_each_agent(scenes):
    for scene, truth in scenes.values():
        newest = scene.lidar_points[scene.lidar_points[:, 4] == 0, :3].astype(np.float64)
        boxes = truth.boxes[:, :7].astype(np.float64)
        # A return lies on its box's surface, give or take the range noise; a box without returns holds none.
        assert (in_boxes(newest, boxes, margin=-0.1).sum(axis=1) <= truth.box_returns).all()
        assert (truth.box_returns <= in_boxes(newest, boxes, margin=0.15).sum(axis=1)).all()
        assert (truth.box_returns == 0).any() and (truth.box_returns > 0).mean() > 0.5


def test_static_returns_are_the_newest_sweeps_returns_on_the_structure_by_class(scenes):
    for scene, truth in scenes.values():
        newest = scene.lidar_points[scene.lidar_points[:, 4] == 0, :3]
        index = voxel_index(newest)
        index = index[((index >= 0) & (index < np.array(GRID_SHAPE))).all(axis=1)]
        above_ground = index[:, 2] > GROUND_LEVEL
        assert truth.static_returns.shape == (len(CLASSES),) and truth.static_returns.dtype == np.uint32
        assert not truth.static_returns[: len(MOVABLE_CLASSES)].any()  # agents are boxes of their own
        for name in ("traffic_cone", "barrier", "manmade"):
            label = CLASSES.index(name)
            # A return on a structure lands in (or, by the range noise, next to) one of its voxels.
            inside = (truth.labels[tuple(index[above_ground].T)] == label).sum()
            near = dilate(truth.labels == label)[tuple(index.T)].sum()
            assert 0.5 * inside <= truth.static_returns[label] <= near, name
        assert truth.static_returns[CLASSES.index("manmade")] > 1000  # the buildings along the street


def test_older_sweeps_see_moving_agents_where_they_were():
    speed = 10.0
    config = WorldConfig(extra_agents=(AgentSpec("car", x=14.0, y=0.0, speed=speed),), with_cameras=False)
    seed = next(s for s in range(50) if build_world(np.random.default_rng(s), config).ego.manoeuvre == "straight")
    scene, truth = generate_scene(seed, config)
    points = scene.lidar_points
    on_car = (np.abs(points[:, 1]) < 0.6) & (points[:, 2] > 0.4) & (points[:, 2] < 1.5) & (points[:, 0] < 16.5) & (points[:, 0] > 3)
    for lag in (0.0, 0.25, 0.45):
        rear = points[on_car & np.isclose(points[:, 4], lag), 0]
        assert len(rear) > 5
        expected = 14.0 - 4.6 / 2 - speed * lag
        assert abs(np.median(rear) - expected) < 0.25, (lag, np.median(rear), expected)
    assert (np.diff(truth.lidar_origins[:, 0]) < 0).all()  # the ego was further back in older sweeps


def test_moving_car_voxels_carry_its_velocity_and_static_ones_zero(scenes):
    checked = 0
    for _, truth in scenes.values():
        static = (truth.labels >= len(MOVABLE_CLASSES)) | (truth.labels == FREE_LABEL)
        assert not truth.flow[static].any()
        for box, label in zip(truth.boxes, truth.box_labels):
            velocity = box[7:9]
            if CLASSES[label] != "car" or np.linalg.norm(velocity) < 1:
                continue
            core = Boxes.from_rows([[*box[:3], *(box[3:6] - 0.8), box[6]]], [label])  # well inside the car
            corners = core.corners_xy()[0]
            centre_index = voxel_index(box[None, :3])[0]
            i, j = np.meshgrid(np.arange(centre_index[0] - 8, centre_index[0] + 9),
                               np.arange(centre_index[1] - 8, centre_index[1] + 9), indexing="ij")
            cells = np.stack([i.ravel(), j.ravel()], axis=1)
            cells = cells[((cells >= 0) & (cells < 200)).all(axis=1)]
            centres = RANGE_MIN[0] + VOXEL_SIZE * (cells + 0.5)
            tiny = footprint_corners(centres, np.full((len(centres), 2), 1e-3), np.zeros(len(centres)))
            inside = np.array([footprints_overlap(corner, corners[None])[0] for corner in tiny])
            k = centre_index[2]
            for ci, cj in cells[inside]:
                assert truth.labels[ci, cj, k] == label
                np.testing.assert_allclose(truth.flow[ci, cj, k], velocity, atol=1e-5)
                checked += 1
    assert checked > 0


def test_every_box_shows_in_the_occupancy(scenes):
    for _, truth in scenes.values():
        assert len(truth.boxes) > 5
        for box, label in zip(truth.boxes, truth.box_labels):
            index = voxel_index(box[None, :3])[0]
            assert truth.labels[index[0], index[1], index[2]] == label


def test_trajectory_agrees_with_command_and_action():
    actions = set()
    for seed in range(60):
        world = build_world(np.random.default_rng(seed), WorldConfig())
        ego = world.ego
        final = ego.trajectory[-1]
        actions.add(ego.action)
        assert ego.trajectory.shape == (6, 2) and ego.trajectory.dtype == np.float32
        if ego.action == STOP_ACTION:
            assert np.linalg.norm(final) < STOP_DISTANCE
        else:
            assert np.linalg.norm(final) >= STOP_DISTANCE
            assert prompts.ACTION_NAMES[ego.action] == ego.command
        if ego.command == "left":
            assert final[1] > COMMAND_LATERAL
        elif ego.command == "right":
            assert final[1] < -COMMAND_LATERAL
        else:
            assert abs(final[1]) <= COMMAND_LATERAL
        steps = np.diff(np.vstack([[0, 0], ego.trajectory]), axis=0)
        assert (steps[:, 0] > -0.1).all()  # the ego drives forwards (in the frame it started in)
    assert actions == {0, 1, 2, 3}


def test_ego_status_matches_the_ground_truth(scenes):
    for scene, truth in scenes.values():
        assert scene.ego.command == truth.command
        np.testing.assert_allclose(scene.ego.velocity, truth.ego_velocity, atol=1e-5)
        assert prompts.ACTIONS[truth.action]


def test_images_are_jpeg_of_the_configured_size(scenes):
    scene, _ = scenes[0]
    for camera in scene.cameras:
        image = Image.open(io.BytesIO(camera.image))
        assert image.format == "JPEG" and image.size == (352, 192)
        assert camera.intrinsics[0, 2] == 176 and camera.intrinsics[1, 2] == 96
    config = WorldConfig(cameras=CameraConfig(width=160, height=90), lidar=LidarConfig(num_sweeps=1))
    small, _ = generate_scene(0, config)
    assert Image.open(io.BytesIO(small.cameras[3].image)).size == (160, 90)
    np.testing.assert_allclose(small.cameras[0].intrinsics[0, 0], 1266.4 * 160 / 1600)


def test_car_in_front_of_the_ego_appears_in_cam_front():
    config = WorldConfig(extra_agents=(AgentSpec("car", x=9.0, y=0.0),), lidar=LidarConfig(num_sweeps=1))
    scene, truth = generate_scene(4, config)
    front = next(camera for camera in scene.cameras if camera.name == "CAM_FRONT")
    image = np.asarray(Image.open(io.BytesIO(front.image)).convert("RGB")).astype(float)
    # Project the car's centre through the camera's own calibration.
    centre = np.array([9.0, 0.0, 0.87, 1.0])
    in_camera = np.linalg.inv(front.cam_to_ego) @ centre
    u, v, w = front.intrinsics @ in_camera[:3]
    patch = image[int(v / w) - 3 : int(v / w) + 4, int(u / w) - 3 : int(u / w) + 4].reshape(-1, 3).mean(axis=0)
    car = CAMERA_CLASS_COLORS[CLASSES.index("car")].astype(float)  # the cameras' paint, not the BEV palette
    cosine = patch @ car / (np.linalg.norm(patch) * np.linalg.norm(car))
    assert cosine > 0.97, patch
    assert CLASSES.index("car") in truth.box_labels[np.linalg.norm(truth.boxes[:, :2] - [9.0, 0.0], axis=1) < 0.1]


def test_rig_is_the_nuscenes_arrangement():
    rig = camera_rig(CameraConfig())
    axes = rig.cam_to_ego[:, :3, 2]  # optical axes in the ego frame
    yaws = np.rad2deg(np.arctan2(axes[:, 1], axes[:, 0]))
    np.testing.assert_allclose(yaws, [0.0, -56.4, 55.2, 180.0, 108.6, -110.8], atol=1e-6)
    np.testing.assert_allclose(rig.cam_to_ego[:, :3, 1], np.tile([0, 0, -1], (6, 1)), atol=1e-12)  # y down


def test_config_is_checked():
    with pytest.raises(ValueError, match="layouts"):
        WorldConfig(layouts=("roundabout",))
    with pytest.raises(ValueError, match="movable"):
        AgentSpec("building", 1.0, 2.0)
    with pytest.raises(ValueError):
        replace(WorldConfig(), with_lidar=False, with_cameras=False)
