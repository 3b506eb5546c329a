"""One call from a seed to a sensor frame and its ground truth."""

from __future__ import annotations

import numpy as np

from drivepi.clients.wire import CLASSES, Ego, Scene
from drivepi.model.world.builder import build_world
from drivepi.model.world.cameras import render_cameras
from drivepi.model.world.config import WorldConfig
from drivepi.model.world.groundtruth import GroundTruth, build_ground_truth
from drivepi.model.world.lidar import cast_lidar


def generate_scene(seed: int, config: WorldConfig = WorldConfig(), name: str | None = None) -> tuple[Scene, GroundTruth]:
    """A synthetic nuScenes-like frame (multi-sweep LiDAR, six JPEG cameras, ego status) and its truth.

    The same ``seed`` and ``config`` always give the same scene, byte for byte.

    Example::

        scene, truth = generate_scene(42)
        body = wire.encode_scene(scene)        # ready for POST /v1/scenes
        truth.labels.shape                     # (200, 200, 16)
    """
    rng = np.random.default_rng(seed)
    world = build_world(rng, config)
    # Sensor noise draws from its own stream, so turning a sensor off leaves the world unchanged.
    sensor_rng = np.random.default_rng([seed, 1])
    ego = world.ego
    if config.with_lidar:
        scan = cast_lidar(world, config.lidar, sensor_rng)
        points, origins, hits = scan.points, scan.origins, scan.newest_hits(len(world.boxes))
        static_hits = scan.newest_static_hits(world.num_static)
    else:
        points, hits = None, np.zeros(len(world.boxes), dtype=np.int64)
        static_hits = np.zeros(len(CLASSES), dtype=np.int64)
        origins = np.zeros((0, 3), dtype=np.float32)
    cameras = render_cameras(world, config.cameras) if config.with_cameras else []
    status = Ego(
        velocity=(float(ego.speed), 0.0),
        acceleration=tuple(float(a) for a in ego.acceleration),
        yaw_rate=float(ego.yaw_rate),
        command=ego.command,
    )
    scene = Scene(lidar_points=points, cameras=cameras, ego=status)
    truth = build_ground_truth(world, name or f"seed_{seed}", seed, origins, hits, static_hits)
    return scene, truth
