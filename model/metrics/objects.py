"""Agents on a frame with annotated boxes — the real nuScenes frame's or a world scene's: which of them the
predicted occupancy finds and names, and which agents it draws where none is annotated.

- **found**: of the agent boxes (the eight movable classes) with their centre in the grid and at least
  ``min_returns`` returns of the newest LiDAR sweep inside, the share holding a predicted occupied voxel
  (its centre inside the box grown by half a voxel);
- **named**: of the boxes found, the share whose most common predicted agent class inside is the box's;
- **phantoms**: of the predicted agents (the caption's groups, ``describe_occupancy``; those touching the
  grid's edge are left out, their box may stand beyond it), the share with no cell within
  ``PHANTOM_MARGIN`` of any agent box — traffic drawn where nothing is.

Example::

    boxes, names = boxes_from_frame("frame.json")
    agent_check(labels, boxes, names, scene.lidar_points)   # the sample frame: {"found": 83.3, "named": 20.0, "phantoms": 76.5, ...}
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, MOVABLE_CLASSES, RANGE_MIN, VOXEL_SIZE

from ..world.dataengine import stated_counts
from .consistency import voxel_index

PHANTOM_MARGIN = 1.0  # m around a box within which a predicted agent counts as that box's
MIN_GROUP_CELLS = 3  # as describe_occupancy: smaller groups are not stated as agents
AGENT_COUNTS = ("boxes", "found_boxes", "named_boxes", "agents_drawn", "phantom_agents")  # what adds up over scenes
# The ground: a box standing on it holds its surface's voxels, which say nothing about the object.
GROUND_LABELS = [CLASSES.index(name) for name in ("driveable_surface", "other_flat", "sidewalk", "terrain")]


def in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0, bev: bool = False) -> np.ndarray:
    """bool [M, P]: which of ``points`` [P, 3] lie inside each of ``boxes`` [M, 7] grown by ``margin``."""
    offset = points[None, :, :3] - boxes[:, None, :3]
    cos, sin = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    along, across = offset[..., 0] * cos + offset[..., 1] * sin, -offset[..., 0] * sin + offset[..., 1] * cos
    inside = (np.abs(along) <= boxes[:, 3:4] / 2 + margin) & (np.abs(across) <= boxes[:, 4:5] / 2 + margin)
    return inside if bev else inside & (np.abs(offset[..., 2]) <= boxes[:, 5:6] / 2 + margin)


def _centres(index: np.ndarray) -> np.ndarray:
    """Metres of voxel (or, with two columns, bird's-eye cell) indices [N, 3 or 2]."""
    return np.asarray(RANGE_MIN)[: index.shape[1]] + VOXEL_SIZE * (index + 0.5)


def agent_check(labels: np.ndarray, boxes: np.ndarray, names: Sequence[str], points: np.ndarray,
                min_returns: int = 5) -> dict[str, float]:
    """found / named / phantoms (%) of predicted ``labels`` [X, Y, Z] against ``boxes`` [M, ≥7] (ego frame:
    centre, length, width, height, yaw) of classes ``names``, with LiDAR ``points`` [P, 5] (column 4: time lag)."""
    agents = np.array([name in MOVABLE_CLASSES for name in names], dtype=bool)
    boxes, names = np.asarray(boxes, dtype=np.float64)[agents, :7], [n for n, a in zip(names, agents) if a]
    newest = points[points[:, 4] <= points[:, 4].min() + 1e-6, :3] if len(points) else np.zeros((0, 3))
    returns = in_boxes(newest, boxes).sum(axis=1) if len(boxes) else np.zeros(0, dtype=int)
    _, in_grid = voxel_index(boxes[:, :3])
    occupied = np.argwhere(~np.isin(labels, [*GROUND_LABELS, FREE_LABEL]))
    found, named = [], []
    checked = np.flatnonzero((returns >= min_returns) & in_grid)
    for box, name in zip(boxes[checked], [names[i] for i in checked]):
        near = occupied[np.abs(_centres(occupied[:, :2]) - box[:2]).max(axis=1) <= np.hypot(box[3], box[4]) / 2 + VOXEL_SIZE]
        inside = near[in_boxes(_centres(near), box[None], VOXEL_SIZE / 2)[0]] if len(near) else near
        found.append(len(inside) > 0)
        if len(inside):
            classes = labels[tuple(inside.T)]
            classes = classes[classes < len(MOVABLE_CLASSES)]
            named.append(bool(len(classes)) and MOVABLE_CLASSES[int(np.bincount(classes).argmax())] == name)
    groups, count = ndimage.label((labels < len(MOVABLE_CLASSES)).any(axis=2), structure=np.ones((3, 3)))
    phantoms, drawn = 0, 0
    for group in range(1, count + 1):
        cells = np.argwhere(groups == group)
        at_edge = (cells == 0).any() or (cells == np.asarray(GRID_SHAPE[:2]) - 1).any()
        if len(cells) < MIN_GROUP_CELLS or at_edge:  # at the edge: its box may stand outside the grid
            continue
        drawn += 1
        xy = np.pad(_centres(cells), ((0, 0), (0, 1)))  # z is not compared (bev)
        phantoms += not (len(boxes) and in_boxes(xy, boxes, PHANTOM_MARGIN, bev=True).any())

    counts = {"boxes": len(found), "found_boxes": sum(found), "named_boxes": sum(named), "agents_drawn": drawn,
              "phantom_agents": phantoms}
    return {**agent_percentages(counts), **{key: float(value) for key, value in counts.items()}}


def agent_percentages(counts: dict[str, float]) -> dict[str, float]:
    """found / named / phantoms (%) from :func:`agent_check`'s counts (summed over scenes for a dataset)."""
    def share(part: str, whole: str) -> float:
        return float(counts.get(part, 0)) / counts[whole] * 100 if counts.get(whole) else float("nan")

    return {"found": share("found_boxes", "boxes"), "named": share("named_boxes", "found_boxes"),
            "phantoms": share("phantom_agents", "agents_drawn")}


OBJECT_MATCH_DISTANCE = 2.0  # m between a found centre and its box's, as a caption's stated distance may be off
OBJECT_COUNTS = ("object_boxes", "objects_found", "objects_matched", "count_classes", "counts_right")


def matched_centres(objects: np.ndarray, boxes: np.ndarray, box_labels: np.ndarray,
                    max_distance: float = OBJECT_MATCH_DISTANCE) -> np.ndarray:
    """bool [K]: which of the centres ``objects`` [K, ≥4] (x, y, class, score, …) stand on an agent box [M, ≥2] of
    their class ``box_labels`` [M]: each, strongest first, takes the nearest box of its class not yet taken
    within ``max_distance`` (CenterPoint-style matching by centre distance)."""
    matched = np.zeros(len(objects), dtype=bool)
    free = np.ones(len(boxes), dtype=bool)
    for index in np.argsort(-objects[:, 3], kind="stable"):
        x, y, label = objects[index, :3]
        distance = np.hypot(boxes[:, 0] - x, boxes[:, 1] - y) if len(boxes) else np.zeros(0)
        candidates = np.flatnonzero(free & (box_labels == int(label)) & (distance <= max_distance))
        if len(candidates):
            free[candidates[np.argmin(distance[candidates])]] = False
            matched[index] = True
    return matched


def object_matches(objects: np.ndarray, boxes: np.ndarray, box_labels: np.ndarray, threshold: float,
                   max_distance: float = OBJECT_MATCH_DISTANCE, counts: np.ndarray | None = None) -> dict[str, float]:
    """How an object head's centres ``objects`` [K, ≥4] (x, y, class, score, …; those scoring ``threshold`` or more)
    stand against the agent boxes [M, ≥2] of classes ``box_labels`` [M] (:func:`matched_centres`).

    Returns the counts (boxes, centres found, matched, classes present in either, classes counted right by the
    captions' estimate, ``dataengine.stated_counts``: ``counts`` [C] when given, as ``DrivePI.agent_counts``, else
    from every centre), which add up over scenes; :func:`object_percentages` gives recall, precision
    and counts right (%).
    """
    found = objects[objects[:, 3] >= threshold]
    matched = int(matched_centres(found, boxes, box_labels, max_distance).sum())
    stated = stated_counts(objects, counts)
    true = np.bincount(np.asarray(box_labels, dtype=int), minlength=len(MOVABLE_CLASSES))
    present = (stated > 0) | (true > 0)
    return {"object_boxes": float(len(boxes)), "objects_found": float(len(found)), "objects_matched": float(matched),
            "count_classes": float(present.sum()), "counts_right": float((stated == true)[present].sum())}


def object_percentages(counts: dict[str, float]) -> dict[str, float]:
    """recall / precision / counts (%) from :func:`object_matches`' counts (summed over scenes for a dataset)."""
    def share(part: str, whole: str) -> float:
        return float(counts.get(part, 0)) / counts[whole] * 100 if counts.get(whole) else float("nan")

    return {"recall": share("objects_matched", "object_boxes"), "precision": share("objects_matched", "objects_found"),
            "counts": share("counts_right", "count_classes")}
