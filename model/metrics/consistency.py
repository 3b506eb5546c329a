"""A label-free check of predicted occupancy against the frame's own LiDAR (real frames have no occupancy truth).

- **recall**: of the newest sweep's returns above ``min_height`` (off the ego car, inside the grid), the
  share whose voxel or a voxel of its 3×3×3 neighbourhood is predicted occupied;
- **violation**: of the predicted occupied voxels, the share whose whole 3×3×3 neighbourhood the LiDAR
  saw free (rays from the sensor passed through it before their return).

Example::

    lidar_consistency(labels, scene.lidar_points)   # {"recall": 91.2, "violation": 3.4, ...}
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from drivepi.clients.wire import FREE_LABEL, GRID_SHAPE, RANGE_MIN, VOXEL_SIZE

from ..world.config import LidarConfig
from ..world.ego import on_ego_footprint

LIDAR_ORIGIN = LidarConfig().origin  # nuScenes' LIDAR_TOP in the ego frame, as the world mounts it
RAY_STEP = VOXEL_SIZE / 2  # m between the samples a ray marks as seen free
HIT_MARGIN = VOXEL_SIZE  # m before a return that a ray does not call free (the surface it hit)


def voxel_index(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices [N, 3] of points [N, 3] and which of them fall inside the grid."""
    index = np.floor((points - np.asarray(RANGE_MIN)) / VOXEL_SIZE).astype(np.int64)
    inside = ((index >= 0) & (index < np.asarray(GRID_SHAPE))).all(axis=1)
    return index, inside


def near_returns(points: np.ndarray) -> np.ndarray:
    """bool [X, Y, Z]: voxels that hold a LiDAR return of ``points`` [P, ≥3] (any sweep) or touch one that does
    (3×3×3). What the LiDAR says nothing about lies outside: the far side and inside of an object."""
    index, inside = voxel_index(np.asarray(points, dtype=np.float64)[:, :3])
    hit = np.zeros(GRID_SHAPE, dtype=bool)
    hit[tuple(index[inside].T)] = True
    return ndimage.maximum_filter(hit, size=3, mode="constant", cval=False)


def seen_free(returns: np.ndarray, origin: tuple[float, float, float] = LIDAR_ORIGIN,
              chunk: int = 4096) -> np.ndarray:
    """bool [X, Y, Z]: voxels a ray from ``origin`` to one of ``returns`` [N, 3] passed through, short of its hit."""
    free = np.zeros(GRID_SHAPE, dtype=bool)
    origin_array = np.asarray(origin, dtype=np.float64)
    for start in range(0, len(returns), chunk):
        ends = returns[start : start + chunk].astype(np.float64)
        lengths = np.linalg.norm(ends - origin_array, axis=1)
        steps = int(np.ceil(lengths.max() / RAY_STEP)) if len(ends) else 0
        distance = np.arange(steps) * RAY_STEP  # (S,)
        keep = distance[None] < (lengths - HIT_MARGIN)[:, None]  # (N, S): samples before the surface
        directions = (ends - origin_array) / np.maximum(lengths, 1e-6)[:, None]
        samples = origin_array + directions[:, None] * distance[None, :, None]  # (N, S, 3)
        index, inside = voxel_index(samples[keep])
        free[tuple(index[inside].T)] = True
    hit, inside = voxel_index(returns)
    free[tuple(hit[inside].T)] = False  # a voxel holding a return is not free, whatever passed through it
    return free


def lidar_consistency(labels: np.ndarray, points: np.ndarray, origin: tuple[float, float, float] = LIDAR_ORIGIN,
                      min_height: float = 0.3) -> dict[str, float]:
    """Recall and violation (%) of predicted ``labels`` [X, Y, Z] against LiDAR ``points`` [P, 5] (ego frame)."""
    newest = points[points[:, 4] <= points[:, 4].min() + 1e-6, :3] if len(points) else np.zeros((0, 3))
    returns = newest[~on_ego_footprint(newest)]
    occupied = labels != FREE_LABEL
    near_occupied = ndimage.maximum_filter(occupied, size=3, mode="constant", cval=False)
    index, inside = voxel_index(returns)
    above = inside & (returns[:, 2] > min_height)
    recall = float(near_occupied[tuple(index[above].T)].mean()) * 100 if above.any() else float("nan")
    # Outside the grid counts as not seen: a voxel at the edge is never all-free on that side.
    all_free = ndimage.minimum_filter(seen_free(returns, origin), size=3, mode="constant", cval=False)
    violation = float(all_free[occupied].mean()) * 100 if occupied.any() else float("nan")
    return {"recall": recall, "violation": violation, "returns": float(above.sum()),
            "occupied_voxels": float(occupied.sum())}
