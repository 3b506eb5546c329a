"""Multi-sweep spinning LiDAR, as nuScenes' LIDAR_TOP delivers it: the newest sweep plus older sweeps
cast from where the ego was then, against agents where they were then, all expressed in the current
ego frame with each sweep's time lag in column 4 — which is how motion (and so flow) shows in points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.clients.wire import CLASSES, GRID_SHAPE, RANGE_MIN, VOXEL_SIZE
from drivepi.model.world.builder import World
from drivepi.model.world.config import LidarConfig
from drivepi.model.world.geometry import Boxes, range_pairs, wrap_angle
from drivepi.model.world.raycast import GROUND, cast_rays

# Typical return intensity (nuScenes scale 0…255) per class; road paint and cones are retro-reflective.
REFLECTIVITY = np.array([30, 25, 25, 30, 25, 20, 25, 15, 90, 40, 8, 10, 14, 6, 22, 12, 0], dtype=np.float32)
PAINT_REFLECTIVITY = 60.0


@dataclass
class LidarScan:
    """``points`` [P,5] float32 (x, y, z, intensity, time_lag), the class each point hit ``labels`` [P], the
    world box it hit ``targets`` int64 [P] (an index into ``World.boxes``; ``raycast.GROUND`` for the ground)
    and the sensor ``origins`` [S,3] of the sweeps (newest first), all in the ego frame at t = 0."""

    points: np.ndarray
    labels: np.ndarray
    targets: np.ndarray
    origins: np.ndarray

    def newest_hits(self, num_boxes: int) -> np.ndarray:
        """int64 [num_boxes]: the newest sweep's returns on each world box (nuScenes' ``num_lidar_pts``)."""
        newest = (self.points[:, 4] == 0) & (self.targets >= 0)
        return np.bincount(self.targets[newest], minlength=num_boxes)

    def newest_static_hits(self, num_static: int) -> np.ndarray:
        """int64 [len(CLASSES)]: the newest sweep's returns inside the occupancy grid on the static structure (world
        boxes ``0 … num_static − 1``), by class."""
        low = np.asarray(RANGE_MIN)
        inside = ((self.points[:, :3] >= low) & (self.points[:, :3] < low + VOXEL_SIZE * np.asarray(GRID_SHAPE))).all(axis=1)
        chosen = (self.points[:, 4] == 0) & (self.targets >= 0) & (self.targets < num_static) & inside
        return np.bincount(self.labels[chosen], minlength=len(CLASSES))


def _cull(boxes: Boxes, origin: np.ndarray, azimuth0: float, num_columns: int, elevations: np.ndarray,
          max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (box, ray) pairs: the beams and columns whose angles fall inside each box's silhouette."""
    step = 2 * np.pi / num_columns
    corners = boxes.corners_xy() - origin[None, None, :2]  # [N,4,2]
    centre = boxes.centers[:, :2] - origin[:2]
    centre_azimuth = np.arctan2(centre[:, 1], centre[:, 0])
    spread = wrap_angle(np.arctan2(corners[..., 1], corners[..., 0]) - centre_azimuth[:, None])  # [N,4]
    low, high = centre_azimuth + spread.min(axis=1), centre_azimuth + spread.max(axis=1)
    # Horizontal distance from the sensor to the nearest and farthest point of each footprint.
    cos, sin = np.cos(boxes.yaws), np.sin(boxes.yaws)
    along = np.abs(cos * centre[:, 0] + sin * centre[:, 1]) - boxes.sizes[:, 0] / 2
    across = np.abs(-sin * centre[:, 0] + cos * centre[:, 1]) - boxes.sizes[:, 1] / 2
    nearest = np.hypot(np.maximum(along, 0), np.maximum(across, 0))
    farthest = np.linalg.norm(corners, axis=-1).max(axis=1)
    inside = (along < 0) & (across < 0)
    low_column = np.ceil((low - azimuth0) / step).astype(np.int64)
    high_column = np.floor((high - azimuth0) / step).astype(np.int64)
    low_column[inside], high_column[inside] = 0, num_columns - 1
    below, above = boxes.bottoms() - origin[2], boxes.tops() - origin[2]
    lowest = np.arctan2(below, np.where(below < 0, nearest, farthest))
    highest = np.arctan2(above, np.where(above < 0, farthest, nearest))
    low_beam = np.searchsorted(elevations, lowest, side="left")
    high_beam = np.searchsorted(elevations, highest, side="right") - 1
    high_beam[nearest > max_range] = -1  # out of range: no candidates
    box, column, beam = range_pairs(low_column, high_column, low_beam, high_beam)
    return box, beam * num_columns + column % num_columns


def _sweep(world: World, config: LidarConfig, rng: np.random.Generator, lag: float, num_columns: int):
    ego_x, ego_y, ego_yaw = world.ego.poses_at(-lag)[0]
    mount = np.asarray(config.origin)
    cos, sin = np.cos(ego_yaw), np.sin(ego_yaw)
    origin = np.array([ego_x + cos * mount[0] - sin * mount[1], ego_y + sin * mount[0] + cos * mount[1], mount[2]])
    elevations = np.deg2rad(np.linspace(config.min_elevation_deg, config.max_elevation_deg, config.num_beams))
    azimuth0 = ego_yaw + rng.uniform(0, 2 * np.pi / num_columns)  # sweeps start at unrelated phases
    azimuths = azimuth0 + 2 * np.pi * np.arange(num_columns) / num_columns
    # Ray r = beam * num_columns + column, [B*C,3].
    directions = np.stack(
        [
            np.cos(elevations)[:, None] * np.cos(azimuths)[None, :],
            np.cos(elevations)[:, None] * np.sin(azimuths)[None, :],
            np.broadcast_to(np.sin(elevations)[:, None], (config.num_beams, num_columns)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    boxes = world.boxes_at(-lag)
    box_index, ray_index = _cull(boxes, origin, azimuth0, num_columns, elevations, config.max_range)
    hits = cast_rays(origin, directions, boxes, box_index, ray_index, config.max_range)

    keep = np.isfinite(hits.distance) & (rng.random(len(directions)) >= config.dropout)
    distance = hits.distance[keep] + rng.normal(0.0, config.range_noise, keep.sum()).astype(np.float32)
    direction, target, normal = directions[keep], hits.target[keep], hits.normal[keep]
    xyz = origin[None] + distance[:, None] * direction
    labels = np.empty(len(target), dtype=np.uint8)
    reflectivity = np.empty(len(target), dtype=np.float32)
    on_box = target >= 0
    labels[on_box] = boxes.labels[target[on_box]]
    reflectivity[on_box] = REFLECTIVITY[labels[on_box]]
    ground = target == GROUND
    ground_labels, paint = world.ground.classify(xyz[ground, 0], xyz[ground, 1])
    labels[ground] = ground_labels
    reflectivity[ground] = np.where(paint, PAINT_REFLECTIVITY, REFLECTIVITY[ground_labels])
    # Lambertian fall-off with incidence, and speckle: real returns scatter by tens of percent.
    incidence = np.abs((normal * direction).sum(axis=1))
    intensity = reflectivity * (0.35 + 0.65 * incidence) * rng.lognormal(0.0, 0.3, len(target))
    columns = [xyz.astype(np.float32), np.clip(intensity, 0, 255)[:, None], np.full((len(target), 1), lag)]
    return np.concatenate(columns, axis=1).astype(np.float32), labels, target, origin


def cast_lidar(world: World, config: LidarConfig, rng: np.random.Generator) -> LidarScan:
    """All sweeps of one frame; the newest (time lag 0) has ``num_azimuth`` columns, older ones fewer."""
    sweeps = [
        _sweep(world, config, rng, index * config.sweep_interval, config.num_azimuth if index == 0 else config.num_azimuth_old)
        for index in range(config.num_sweeps)
    ]
    points = np.concatenate([sweep[0] for sweep in sweeps])
    labels = np.concatenate([sweep[1] for sweep in sweeps])
    targets = np.concatenate([sweep[2] for sweep in sweeps])
    origins = np.stack([sweep[3] for sweep in sweeps]).astype(np.float32)
    return LidarScan(points, labels, targets, origins)

