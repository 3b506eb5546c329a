"""RayIoU (SparseOcc), occupancy-flow mAVE and OccScore (OccNet CVPR 2024 Occupancy and Flow challenge).

Sources, read and re-implemented here in numpy (no code copied):

- SparseOcc, ``loaders/ray_metrics.py`` (``generate_lidar_rays``, ``process_one_sample``,
  ``calc_rayiou``, ``main_rayiou``) and its voxel traversal ``lib/dvr/dvr.cu`` (``render_forward``,
  phase "test"): rays leave each LiDAR origin along a fixed pitch × azimuth pattern; each is walked
  voxel by voxel (Amanatides–Woo DDA) and stops at the first non-free voxel; the ray's depth is the
  distance at which it *leaves* that voxel and its class is that voxel's label. A ray that leaves the
  grid without a hit is free, with the depth at which it left. Only rays that hit something in the
  ground truth are scored. Per class c and threshold t, over the whole dataset::

      TP = #(pred class = gt class = c and |depth_pred − depth_gt| < t)
      IoU_c,t = TP / (#(gt class = c) + #(pred class = c) − TP)

  RayIoU@t is the NaN-mean over the 16 non-free classes (a class absent from both the ground truth and
  the prediction is NaN and skipped; one that is only predicted scores 0), RayIoU the NaN-mean over
  classes and thresholds 1, 2, 4 m.
- OccNet challenge, ``tools/ray_iou/ray_casting.py`` and ``tools/ray_iou/metric.py``: flow (vx, vy) is
  read at each ray's hit voxel; AVE_c is the mean L2 flow error over the true-positive rays of movable
  class c at the 2 m threshold, mAVE the NaN-mean over car … pedestrian, and
  OccScore = 0.9·RayIoU + 0.1·max(1 − mAVE, 0). The released ``metric.py`` sums the flow error over
  *all* scored rays whenever a class has a true positive (``gt_flow - pred_flow`` is not masked); we
  implement the stated definition, the true-positive rays only.

Conventions: RayIoU values are reported ×100 (percent, like the papers' tables); mAVE in m/s;
OccScore ×100, computed from RayIoU as a fraction: ``100·(0.9·RayIoU/100 + 0.1·max(1 − mAVE, 0))``.
mAVE (and so OccScore) is NaN when no movable-class ray is a true positive, as in the official script.

Example::

    acc = RayIoUAccumulator()
    for pred, gt in scenes:            # uint8 [200, 200, 16], free = 16
        acc.update(pred.labels, gt.labels, pred_flow=pred.flow, gt_flow=gt.flow)
    acc.compute()                      # {"RayIoU": 41.2, "RayIoU@1": ..., "mAVE": 0.61, "OccScore": ...}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, RANGE_MIN, VOXEL_SIZE

from .common import MOVABLE_IDS, nanmean

THRESHOLDS = (1.0, 2.0, 4.0)
FLOW_THRESHOLD = 2.0
# nuScenes LiDAR position in the ego frame (the value SparseOcc's ray_metrics.py notes for its origin).
LIDAR_ORIGIN = (0.9858, 0.0, 1.8402)
NUM_CLASSES = FREE_LABEL  # the 16 scored (non-free) classes


# ---------------------------------------------------------------------------------------------- rays


def lidar_pitches() -> np.ndarray:
    """SparseOcc's 39 elevation angles (rad): −(π/2 − atan(k)) for k = 1…10, then equal steps to ≥ 0.21 rad.

    Dense near the horizon and sparse downwards like a spinning LiDAR; 0.21 rad is the top of the
    nuScenes LiDAR's field of view.
    """
    pitches = [-(math.pi / 2 - math.atan(k)) for k in range(1, 11)]
    while pitches[-1] < 0.21:
        pitches.append(2 * pitches[-1] - pitches[-2])
    return np.array(pitches)


def lidar_ray_directions(num_azimuths: int = 360) -> np.ndarray:
    """Unit ray directions [39·num_azimuths, 3] (pitch-major), ``num_azimuths`` evenly spaced over 360°.

    The default, 1° steps, is SparseOcc's pattern (14,040 rays per origin).
    """
    if num_azimuths < 1:
        raise ValueError(f"num_azimuths must be ≥ 1, got {num_azimuths}")
    pitch = lidar_pitches()[:, None]  # [P, 1]
    azimuth = np.linspace(0.0, 2 * math.pi, num_azimuths, endpoint=False)[None, :]  # [1, A]
    directions = np.stack(
        np.broadcast_arrays(np.cos(pitch) * np.cos(azimuth), np.cos(pitch) * np.sin(azimuth), np.sin(pitch)),
        axis=-1,
    )  # [P, A, 3]
    return directions.reshape(-1, 3)  # [P·A, 3]


@dataclass(frozen=True)
class RayHits:
    """What each ray met in one grid: ``labels`` uint8 [R] (FREE_LABEL: left the grid), ``depths``
    float64 [R] metres from the origin to where the ray leaves the hit voxel (or the grid), ``voxels``
    int64 [R, 3] the hit voxel (the last voxel inside for free rays)."""

    labels: np.ndarray
    depths: np.ndarray
    voxels: np.ndarray


def cast_rays(grids: Sequence[np.ndarray], origins: np.ndarray, directions: np.ndarray) -> list[RayHits]:
    """March every (origin, direction) ray through each label grid [X, Y, Z] (free = 16) at once.

    ``origins`` [S, 3] and ``directions`` [D, 3] (normalised here) are in ego metres; rays are ordered
    origin-major (R = S·D). The grids share one traversal, since the voxels a ray crosses do not
    depend on the labels; a ray stops once it has hit in every grid or left the grid. Exact DDA in
    voxel units (the voxels are cubes, so a voxel-unit distance times VOXEL_SIZE is metres).
    """
    shape = grids[0].shape
    if any(grid.shape != grids[0].shape for grid in grids):
        raise ValueError(f"all grids must have one shape, got {[g.shape for g in grids]}")
    flat = [np.ascontiguousarray(grid, dtype=np.uint8).reshape(-1) for grid in grids]  # each [X·Y·Z]
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)  # [S, 3]
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)  # [D, 3]
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)  # depths need unit rays
    start = (origins - np.array(RANGE_MIN)) / VOXEL_SIZE  # [S, 3] voxel units
    if ((start < 0) | (start >= np.array(shape))).any():
        raise ValueError(
            f"ray origins {origins.tolist()} must lie inside the grid "
            f"({list(RANGE_MIN)} + {[n * VOXEL_SIZE for n in shape]} m); SparseOcc keeps only such origins"
        )

    num_grids, num_rays = len(grids), len(origins) * len(directions)
    point = np.repeat(start, len(directions), axis=0)  # [R, 3]
    direction = np.tile(directions, (len(origins), 1))  # [R, 3]
    voxel = np.floor(point).astype(np.int64)  # [R, 3]
    step = np.where(direction >= 0, 1, -1)  # [R, 3]
    # Distance to the first boundary crossed on each axis, and between boundaries; an axis the ray is
    # parallel to gets a huge finite value (not inf, so that `False * delta` stays 0 below).
    moving = np.abs(direction) > 1e-12
    safe = np.where(moving, direction, 1.0)
    t_max = np.where(moving, (voxel + (step > 0) - point) / safe, 1e30)  # [R, 3]
    t_delta = np.where(moving, 1.0 / np.abs(safe), 1e30)  # [R, 3]

    # One contiguous 1-D array per coordinate: column views of [R, 3] arrays are 2–3× slower here.
    strides = (shape[1] * shape[2], shape[2], 1)
    vx, vy, vz = (voxel[:, a].copy() for a in range(3))
    ux, uy, uz = (step[:, a].copy() for a in range(3))
    tx, ty, tz = (t_max[:, a].copy() for a in range(3))
    dx, dy, dz = (t_delta[:, a].copy() for a in range(3))
    index = vx * strides[0] + vy * strides[1] + vz  # [A] flat index of the current voxel
    ids = np.arange(num_rays)  # [A] the rays still marching; every state array is compacted with it

    is_hit = np.zeros((num_grids, num_rays), dtype=bool)
    labels = np.full((num_grids, num_rays), FREE_LABEL, dtype=np.uint8)
    depths = np.zeros((num_grids, num_rays))
    found = np.zeros((num_grids, num_rays), dtype=np.int64)  # flat index of the hit (or last) voxel
    while ids.size:
        # The axis whose boundary comes first, ties broken as dvr.cu does (x, then y, then z).
        x_first = tx < ty
        on_x = x_first & (tx < tz)
        on_y = ~x_first & (ty < tz)
        on_z = ~(on_x | on_y)
        exit_t = np.minimum(np.minimum(tx, ty), tz)  # [A] where the ray leaves the current voxel
        done = np.ones(ids.size, dtype=bool)
        for g in range(num_grids):
            label = flat[g][index]
            seen = is_hit[g, ids]
            new = (label != FREE_LABEL) & ~seen
            if new.any():
                rows = ids[new]
                labels[g, rows], depths[g, rows], found[g, rows] = label[new], exit_t[new], index[new]
                is_hit[g, rows] = True
            done &= seen | new

        move_x, move_y, move_z = on_x * ux, on_y * uy, on_z * uz
        vx += move_x
        vy += move_y
        vz += move_z
        previous = index.copy()
        index += move_x * strides[0] + move_y * strides[1] + move_z
        tx += on_x * dx
        ty += on_y * dy
        tz += on_z * dz
        left = (vx < 0) | (vx >= shape[0]) | (vy < 0) | (vy >= shape[1]) | (vz < 0) | (vz >= shape[2])
        if left.any():
            # A ray that leaves the grid unhit is free, with the exit depth and last voxel (as dvr.cu).
            for g in range(num_grids):
                miss = left & ~is_hit[g, ids]
                depths[g, ids[miss]], found[g, ids[miss]] = exit_t[miss], previous[miss]
            done |= left
        if done.any():
            keep = ~done
            vx, vy, vz, ux, uy, uz = vx[keep], vy[keep], vz[keep], ux[keep], uy[keep], uz[keep]
            tx, ty, tz, dx, dy, dz = tx[keep], ty[keep], tz[keep], dx[keep], dy[keep], dz[keep]
            index, ids = index[keep], ids[keep]

    depths *= VOXEL_SIZE
    voxels = np.stack(np.unravel_index(found, shape), axis=-1)  # [G, R, 3]
    return [RayHits(labels[g], depths[g], voxels[g]) for g in range(num_grids)]


def flow_at(flow: np.ndarray, voxels: np.ndarray) -> np.ndarray:
    """Flow [X, Y, Z, 2] read at ray hit voxels [R, 3] → [R, 2]."""
    return np.asarray(flow)[voxels[:, 0], voxels[:, 1], voxels[:, 2]].astype(np.float64)


# ---------------------------------------------------------------------------------------------- scores


def occ_score(ray_iou: float, mave: float) -> float:
    """OccScore ×100 from RayIoU ×100 and mAVE (m/s): 100·(0.9·RayIoU/100 + 0.1·max(1 − mAVE, 0))."""
    if math.isnan(mave):
        return math.nan  # velocity undefined: the official script's max(1 − nan, 0) is nan too
    return 100.0 * (0.9 * ray_iou / 100.0 + 0.1 * max(1.0 - mave, 0.0))


class RayIoUAccumulator:
    """Dataset-level RayIoU@{1,2,4} m, mean RayIoU, mAVE and OccScore, from counts added per scene.

    Example::

        acc = RayIoUAccumulator(num_azimuths=180)
        acc.update(pred_labels, gt_labels, origins=np.array([[0.99, 0.0, 1.84]]))
        acc.compute()["RayIoU"]        # 0…100
    """

    def __init__(
        self,
        thresholds: Sequence[float] = THRESHOLDS,
        flow_threshold: float = FLOW_THRESHOLD,
        num_azimuths: int = 360,
        directions: np.ndarray | None = None,
    ) -> None:
        """``num_azimuths`` sets the density of SparseOcc's ray pattern; ``directions`` [D, 3] (unit)
        replaces the pattern altogether."""
        self.thresholds = tuple(float(t) for t in thresholds)
        self.flow_threshold = float(flow_threshold)
        self.directions = (  # [D, 3]
            lidar_ray_directions(num_azimuths) if directions is None else np.asarray(directions, dtype=np.float64)
        )
        num_labels = len(CLASSES)
        self.gt_count = np.zeros(num_labels, dtype=np.int64)
        self.pred_count = np.zeros(num_labels, dtype=np.int64)
        self.tp_count = np.zeros((len(self.thresholds), num_labels), dtype=np.int64)
        self.flow_error_sum = np.zeros(num_labels)
        self.flow_count = np.zeros(num_labels, dtype=np.int64)
        self.has_flow = False
        self.num_rays = 0

    def update(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        origins: np.ndarray | None = None,
        pred_flow: np.ndarray | None = None,
        gt_flow: np.ndarray | None = None,
    ) -> None:
        """Add one scene: label grids uint8 [200, 200, 16], ray origins [S, 3] ego metres (default: the
        LiDAR), and optionally flow grids [200, 200, 16, 2] m/s (both or neither)."""
        if pred.shape != GRID_SHAPE or gt.shape != GRID_SHAPE:
            raise ValueError(f"pred and gt must have shape {GRID_SHAPE}, got {pred.shape} and {gt.shape}")
        if (pred_flow is None) != (gt_flow is None):
            raise ValueError("pass both pred_flow and gt_flow, or neither")
        origins = np.array([LIDAR_ORIGIN]) if origins is None else np.asarray(origins, dtype=np.float64)
        pred_hits, gt_hits = cast_rays([pred, gt], origins, self.directions)
        pred_ray_flow = gt_ray_flow = None
        if pred_flow is not None and gt_flow is not None:
            pred_ray_flow, gt_ray_flow = flow_at(pred_flow, pred_hits.voxels), flow_at(gt_flow, gt_hits.voxels)
        self.update_rays(pred_hits.labels, pred_hits.depths, gt_hits.labels, gt_hits.depths, pred_ray_flow, gt_ray_flow)

    def update_rays(
        self,
        pred_labels: np.ndarray,
        pred_depths: np.ndarray,
        gt_labels: np.ndarray,
        gt_depths: np.ndarray,
        pred_flow: np.ndarray | None = None,
        gt_flow: np.ndarray | None = None,
    ) -> None:
        """Add already-cast rays [R] (and their flow [R, 2]), e.g. from the challenge's pcd files."""
        gt_labels = np.asarray(gt_labels).astype(np.int64)
        pred_labels = np.asarray(pred_labels).astype(np.int64)
        valid = gt_labels != FREE_LABEL  # only rays that hit something in the ground truth are scored
        gt_labels, pred_labels = gt_labels[valid], pred_labels[valid]
        depth_error = np.abs(np.asarray(pred_depths)[valid] - np.asarray(gt_depths)[valid])  # [V]
        num_labels = len(CLASSES)
        self.gt_count += np.bincount(gt_labels, minlength=num_labels)
        self.pred_count += np.bincount(pred_labels, minlength=num_labels)
        same = pred_labels == gt_labels
        for j, threshold in enumerate(self.thresholds):
            self.tp_count[j] += np.bincount(gt_labels[same & (depth_error < threshold)], minlength=num_labels)
        if pred_flow is not None and gt_flow is not None:
            self.has_flow = True
            tp = same & (depth_error < self.flow_threshold)
            error = np.linalg.norm(np.asarray(pred_flow)[valid][tp] - np.asarray(gt_flow)[valid][tp], axis=1)
            self.flow_error_sum += np.bincount(gt_labels[tp], weights=error, minlength=num_labels)
            self.flow_count += np.bincount(gt_labels[tp], minlength=num_labels)
        self.num_rays += int(valid.sum())

    def class_iou(self) -> np.ndarray:
        """Per-threshold, per-class IoU (fraction) [T, 16]; NaN where a class is in neither gt nor pred."""
        union = (self.gt_count + self.pred_count)[None, :] - self.tp_count  # [T, 17]
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = self.tp_count / union
        return iou[:, :NUM_CLASSES]

    def class_ave(self) -> np.ndarray:
        """Per-class average velocity error (m/s) [16]; NaN for static classes and unmatched ones."""
        ave = np.full(NUM_CLASSES, math.nan)
        ids = np.array(MOVABLE_IDS)
        counted = self.flow_count[ids] > 0
        ave[ids[counted]] = self.flow_error_sum[ids[counted]] / self.flow_count[ids[counted]]
        return ave

    def compute(self) -> dict[str, float]:
        """RayIoU, RayIoU@<t> (×100) and per class ``RayIoU/<class>``; with flow also mAVE,
        ``AVE/<class>`` (m/s) and OccScore (×100); ``num_rays`` scored."""
        iou = self.class_iou()
        out = {"RayIoU": 100.0 * nanmean(iou)}
        for j, threshold in enumerate(self.thresholds):
            out[f"RayIoU@{threshold:g}"] = 100.0 * nanmean(iou[j])
        for c in range(NUM_CLASSES):
            out[f"RayIoU/{CLASSES[c]}"] = 100.0 * nanmean(iou[:, c])
        if self.has_flow:
            ave = self.class_ave()
            out["mAVE"] = nanmean(ave)
            out["OccScore"] = occ_score(out["RayIoU"], out["mAVE"])
            for c in MOVABLE_IDS:
                out[f"AVE/{CLASSES[c]}"] = float(ave[c])
        out["num_rays"] = float(self.num_rays)
        return out


def ray_iou(
    pred: np.ndarray,
    gt: np.ndarray,
    origins: np.ndarray | None = None,
    pred_flow: np.ndarray | None = None,
    gt_flow: np.ndarray | None = None,
    num_azimuths: int = 360,
    directions: np.ndarray | None = None,
) -> dict[str, float]:
    """RayIoU (and mAVE, OccScore with flow) of a single scene; see :class:`RayIoUAccumulator`."""
    accumulator = RayIoUAccumulator(num_azimuths=num_azimuths, directions=directions)
    accumulator.update(pred, gt, origins, pred_flow, gt_flow)
    return accumulator.compute()
