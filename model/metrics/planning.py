"""Open-loop planning metrics: L2 and collision rate at 1/2/3 s, ST-P3/VAD and UniAD protocols.

Sources: ST-P3 ``metrics.py`` ``PlanningMetric`` (``compute_L2``, ``evaluate_coll``), reused by VAD
(``VAD.py``, ``plan_L2_{t}s`` / ``plan_obj_box_col_{t}s``) and UniAD (``planning_metrics.py``).

- Trajectories are 6 cumulative (x, y) waypoints at 0.5 s in the ego frame (DESIGN §3), [6, 2].
- L2 per step is the Euclidean distance between predicted and true waypoints.
- **ST-P3 / VAD protocol** ("avg"): the value at t is the mean over every step up to t, e.g.
  L2@2s = mean of the errors at 0.5, 1.0, 1.5, 2.0 s; collision@t the fraction of those steps in
  collision. **UniAD protocol** ("at"): the value at the step t itself.
- Collision: the ego box (4.084 m × 1.85 m, its centre 0.5 m ahead of the rear axle as ST-P3 places
  it) is put at each predicted waypoint, heading along the displacement from the previous waypoint (the
  first from the ego origin; kept when the car barely moves), and collides when it overlaps — with
  positive area, tested exactly by separating axes — any occupied cell of the BEV obstacle map
  (200 × 200 cells of 0.5 m over [-50, 50] m, indexed [i, j] with i along x, as the occupancy grid).
  ST-P3 rasterises an axis-aligned box instead; the heading follows the later practice (e.g.
  BEV-Planner, SparseDrive) of rotating the box. As in ST-P3, a step where the *ground-truth*
  trajectory collides too is not counted (the obstacle labels disagree with the log there).
- Reported: L2 in metres, collision rates in percent; ``L2_avg``/``Collision_avg`` is the mean of the
  1, 2, 3 s values (the "Avg." column of VAD's table).

Example::

    obstacles = bev_obstacles_from_boxes(centers, sizes, yaws)   # bool [200, 200]
    acc = PlanningAccumulator()
    acc.update(pred_waypoints, gt_waypoints, obstacles)
    acc.compute()    # {"L2@1s": 0.31, ..., "Collision@3s": 0.4, "UniAD/L2@3s": ...}
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivepi.clients.wire import GRID_SHAPE, RANGE_MIN, VOXEL_SIZE, WAYPOINT_DT

from .common import MOVABLE_IDS

BEV_SHAPE = (200, 200)
BEV_RESOLUTION = 0.5
BEV_RANGE_MIN = (-50.0, -50.0)
EGO_LENGTH = 4.084
EGO_WIDTH = 1.85
EGO_CENTER_OFFSET = 0.5  # box centre ahead of the rear-axle waypoint (ST-P3)
HORIZONS = (1.0, 2.0, 3.0)
MIN_HEADING_STEP = 0.05  # m; below this the heading of the previous step is kept (noise at standstill)


# ---------------------------------------------------------------------------------------------- L2


def l2_per_step(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-waypoint Euclidean error [..., T] of trajectories [..., T, 2] (extra columns are ignored)."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt trajectories must share a shape, got {pred.shape} and {gt.shape}")
    return np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)


def horizon_steps(horizon: float, dt: float = WAYPOINT_DT) -> int:
    """Number of waypoints up to ``horizon`` seconds (2 for 1 s at 0.5 s)."""
    return int(round(horizon / dt))


# ---------------------------------------------------------------------------------------------- BEV maps


def bev_cell_centers(shape: tuple[int, int] = BEV_SHAPE) -> np.ndarray:
    """Centres (x, y) in metres of every planning cell, [H, W, 2]."""
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    return np.stack([BEV_RANGE_MIN[0] + (i + 0.5) * BEV_RESOLUTION, BEV_RANGE_MIN[1] + (j + 0.5) * BEV_RESOLUTION], axis=-1)


def bev_obstacles_from_boxes(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Planning map bool [200, 200]: cells whose centre lies inside any box (as a polygon fill does).

    ``centers`` [N, 2] (x, y) m, ``sizes`` [N, 2] (length along the heading, width) m, ``yaws`` [N] rad.
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    cells = bev_cell_centers().reshape(-1, 2)  # [H·W, 2]
    occupied = np.zeros(len(cells), dtype=bool)
    for center, (length, width), yaw in zip(centers, sizes, yaws):
        offset = cells - center  # [H·W, 2]
        along = offset @ np.array([math.cos(yaw), math.sin(yaw)])
        across = offset @ np.array([-math.sin(yaw), math.cos(yaw)])
        occupied |= (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    return occupied.reshape(BEV_SHAPE)


def bev_obstacles_from_occupancy(labels: np.ndarray, classes: Sequence[int] = MOVABLE_IDS) -> np.ndarray:
    """Planning map bool [200, 200] from a label grid [200, 200, 16]: the cells holding the centre of a
    voxel of one of ``classes`` (default the movable ones) at any height.

    Voxels (0.4 m) are finer than cells (0.5 m), so every cell under an object gets a voxel centre.
    """
    if labels.shape != GRID_SHAPE:
        raise ValueError(f"labels must have shape {GRID_SHAPE}, got {labels.shape}")
    column = np.isin(labels, np.asarray(classes)).any(axis=2)  # [200, 200] over the occupancy grid
    i, j = np.nonzero(column)
    x = RANGE_MIN[0] + (i + 0.5) * VOXEL_SIZE
    y = RANGE_MIN[1] + (j + 0.5) * VOXEL_SIZE
    occupied = np.zeros(BEV_SHAPE, dtype=bool)
    occupied[((x - BEV_RANGE_MIN[0]) // BEV_RESOLUTION).astype(int), ((y - BEV_RANGE_MIN[1]) // BEV_RESOLUTION).astype(int)] = True
    return occupied


# ---------------------------------------------------------------------------------------------- collision


def waypoint_headings(waypoints: np.ndarray, min_step: float = MIN_HEADING_STEP) -> np.ndarray:
    """Heading (rad) [T] at each waypoint [T, 2], from the displacement since the previous one."""
    points = np.vstack([np.zeros((1, 2)), np.asarray(waypoints, dtype=np.float64)[:, :2]])  # [T+1, 2]
    steps = np.diff(points, axis=0)  # [T, 2]
    headings = np.zeros(len(steps))
    heading = 0.0  # the ego starts facing +x
    for t, (dx, dy) in enumerate(steps):
        if math.hypot(dx, dy) >= min_step:
            heading = math.atan2(dy, dx)
        headings[t] = heading
    return headings


def box_collisions(
    waypoints: np.ndarray,
    obstacles: np.ndarray,
    length: float = EGO_LENGTH,
    width: float = EGO_WIDTH,
    center_offset: float = EGO_CENTER_OFFSET,
) -> np.ndarray:
    """Whether the ego box at each waypoint [T, 2] overlaps an occupied cell: bool [T].

    ``obstacles`` is a planning map bool [200, 200], or one per step [T, 200, 200] for moving objects.
    """
    waypoints = np.asarray(waypoints, dtype=np.float64)[:, :2]
    obstacles = np.asarray(obstacles, dtype=bool)
    if obstacles.shape[-2:] != BEV_SHAPE or obstacles.ndim not in (2, 3):
        raise ValueError(f"obstacles must be [{BEV_SHAPE[0]}, {BEV_SHAPE[1]}] or [T, ...], got {obstacles.shape}")
    per_step = obstacles if obstacles.ndim == 3 else np.broadcast_to(obstacles, (len(waypoints), *BEV_SHAPE))
    headings = waypoint_headings(waypoints)
    centers = bev_cell_centers()
    half_cell = BEV_RESOLUTION / 2
    collides = np.zeros(len(waypoints), dtype=bool)
    for t, (point, heading) in enumerate(zip(waypoints, headings)):
        cells = centers[per_step[t]]  # [M, 2] occupied cell centres
        if not len(cells):
            continue
        c, s = math.cos(heading), math.sin(heading)
        box_center = point + center_offset * np.array([c, s])
        offset = cells - box_center  # [M, 2]
        ac, as_ = abs(c), abs(s)
        # Separating-axis test of a rotated rectangle against axis-aligned squares: they overlap (with
        # positive area) unless their projections separate on one of the four edge normals.
        overlap = (
            (np.abs(offset[:, 0]) < half_cell + ac * length / 2 + as_ * width / 2)
            & (np.abs(offset[:, 1]) < half_cell + as_ * length / 2 + ac * width / 2)
            & (np.abs(offset @ np.array([c, s])) < length / 2 + half_cell * (ac + as_))
            & (np.abs(offset @ np.array([-s, c])) < width / 2 + half_cell * (ac + as_))
        )
        collides[t] = bool(overlap.any())
    return collides


# ---------------------------------------------------------------------------------------------- metrics


class PlanningAccumulator:
    """Dataset-level L2 (m) and collision rate (%) at 1/2/3 s, both protocols.

    Keys: ``L2@{1,2,3}s`` / ``Collision@{1,2,3}s`` and ``L2_avg`` / ``Collision_avg`` (ST-P3/VAD,
    averaged over the horizon), ``UniAD/L2@{t}s`` / ``UniAD/Collision@{t}s`` (at the step). Collision
    keys appear once a sample came with an obstacle map.

    Example::

        acc = PlanningAccumulator()
        acc.update(pred, gt, obstacles)      # [6, 2] or a batch [B, 6, 2]; obstacles [200, 200]
        acc.compute()["L2_avg"]
    """

    def __init__(self, horizons: Sequence[float] = HORIZONS, dt: float = WAYPOINT_DT) -> None:
        self.horizons = tuple(horizons)
        self.dt = dt
        self.l2_sum: np.ndarray | None = None  # [T] summed per-step errors
        self.collision_sum: np.ndarray | None = None  # [T] summed per-step collision flags
        self.num_samples = 0
        self.num_collision_samples = 0

    def update(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        obstacles: np.ndarray | None = None,
        valid: np.ndarray | None = None,
    ) -> None:
        """Add one sample ([T, 2] trajectories, obstacles [200, 200] or [T, 200, 200]) or a batch
        ([B, T, 2], obstacles [B, ...]); ``valid`` bool [B] drops samples without a full future."""
        pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
        single = pred.ndim == 2
        if single:
            pred, gt = pred[None], gt[None]
            obstacles = None if obstacles is None else np.asarray(obstacles)[None]
        if valid is not None:
            keep = np.asarray(valid, dtype=bool)
            pred, gt = pred[keep], gt[keep]
            obstacles = None if obstacles is None else np.asarray(obstacles)[keep]
        errors = l2_per_step(pred, gt)  # [B, T]
        self.l2_sum = errors.sum(axis=0) if self.l2_sum is None else self.l2_sum + errors.sum(axis=0)
        self.num_samples += len(pred)
        if obstacles is not None and len(pred):
            flags = np.stack([collision_flags(p, g, o) for p, g, o in zip(pred, gt, obstacles)])  # [B, T]
            total = flags.sum(axis=0).astype(np.float64)
            self.collision_sum = total if self.collision_sum is None else self.collision_sum + total
            self.num_collision_samples += len(pred)

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.l2_sum is None or not self.num_samples:
            return out
        _horizon_values(out, "L2", self.l2_sum / self.num_samples, self.horizons, self.dt, scale=1.0)
        if self.collision_sum is not None and self.num_collision_samples:
            rate = self.collision_sum / self.num_collision_samples
            _horizon_values(out, "Collision", rate, self.horizons, self.dt, scale=100.0)
        out["num_samples"] = float(self.num_samples)
        return out


def collision_flags(pred: np.ndarray, gt: np.ndarray | None, obstacles: np.ndarray) -> np.ndarray:
    """Per-step collisions bool [T] of a predicted trajectory, not counting steps where the
    ground-truth trajectory (when given) collides too (ST-P3)."""
    flags = box_collisions(pred, obstacles)
    if gt is not None:
        flags &= ~box_collisions(gt, obstacles)
    return flags


def _horizon_values(
    out: dict[str, float], name: str, per_step: np.ndarray, horizons: Sequence[float], dt: float, scale: float
) -> None:
    """Write ``name@{t}s`` (mean up to t), ``UniAD/name@{t}s`` (at t) and their ``_avg`` into ``out``."""
    averaged = []
    for horizon in horizons:
        steps = horizon_steps(horizon, dt)
        if not 1 <= steps <= len(per_step):
            raise ValueError(f"horizon {horizon} s needs {steps} waypoints, trajectories have {len(per_step)}")
        averaged.append(scale * float(per_step[:steps].mean()))
        out[f"{name}@{horizon:g}s"] = averaged[-1]
    out[f"{name}_avg"] = float(np.mean(averaged))
    at_step = [scale * float(per_step[horizon_steps(horizon, dt) - 1]) for horizon in horizons]
    for horizon, value in zip(horizons, at_step):
        out[f"UniAD/{name}@{horizon:g}s"] = value
    out[f"UniAD/{name}_avg"] = float(np.mean(at_step))


def planning_metrics(pred: np.ndarray, gt: np.ndarray, obstacles: np.ndarray | None = None) -> dict[str, float]:
    """L2 and collision metrics of one trajectory [T, 2] or a batch [B, T, 2]; see :class:`PlanningAccumulator`."""
    accumulator = PlanningAccumulator()
    accumulator.update(pred, gt, obstacles)
    return accumulator.compute()
