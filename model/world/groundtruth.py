"""Ground truth of a scene: OpenOcc occupancy and flow, the ego's future, the agents' boxes and the
LiDAR origins that RayIoU casts from; its voxelisation from the world, and its npz file format.

Voxel (i, j, k), centred at ``RANGE_MIN + VOXEL_SIZE * (index + 0.5)``, holds a class when it is the
ground layer (k = 2, which holds z = 0) or when a box reaches into it; each box also claims the voxel of
its own centre last, so that no neighbour hides it. Agents are drawn after the static world and carry
their velocity as flow.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from drivepi.clients.wire import FREE_LABEL, GRID_SHAPE, RANGE_MIN, VOXEL_SIZE, Occupancy
from drivepi.model.world.builder import World
from drivepi.model.world.geometry import Boxes, range_pairs

# As in Occ3D, which voxelises accumulated LiDAR returns, a voxel is occupied when an object reaches
# into it: its centre lies within half a voxel of the box. (Centre-inside-box leaves a quarter of the
# surface returns in voxels labelled free.)
COVER = VOXEL_SIZE / 2
GROUND_LEVEL = int(np.floor((0.0 - RANGE_MIN[2]) / VOXEL_SIZE))  # k of the voxels the ground z = 0 lies in


@dataclass
class GroundTruth:
    """Everything known about a generated scene, in the ego frame at t = 0.

    ``labels`` uint8 [200,200,16] (free = 16), ``flow`` float32 [200,200,16,2] (vx, vy m/s),
    ``trajectory`` float32 [6,2] cumulative waypoints at 0.5 s steps, ``command`` (wire.COMMANDS),
    ``action`` (index into prompts.ACTIONS), ``boxes`` float32 [M,9] (x, y, z, l, w, h, yaw, vx, vy) of
    the agents whose centre lies in the grid with ``box_labels`` uint8 [M] and ``box_returns`` uint16 [M] (the
    newest LiDAR sweep's returns on each, as nuScenes annotations' ``num_lidar_pts``), ``static_returns`` uint32
    [len(CLASSES)] (the newest sweep's returns inside the grid on the static structure, by class: the cones and
    barriers a caption tells of are the ones it hits), ``lidar_origins`` float32 [S,3] (newest sweep
    first), ``ego_velocity`` float32 [2] and the road ``layout``.

    Example::

        scene, truth = generate_scene(0)
        truth.occupancy()                       # as a wire Occupancy for the API
        save_ground_truth("scene_00000.npz", truth)
    """

    name: str
    seed: int
    layout: str
    labels: np.ndarray
    flow: np.ndarray
    trajectory: np.ndarray
    command: str
    action: int
    boxes: np.ndarray
    box_labels: np.ndarray
    box_returns: np.ndarray
    static_returns: np.ndarray
    lidar_origins: np.ndarray
    ego_velocity: np.ndarray

    def occupancy(self, scene_id: str | None = None) -> Occupancy:
        return Occupancy(labels=self.labels, flow=self.flow, scene_id=scene_id)


def voxel_centres(axis: int) -> np.ndarray:
    return RANGE_MIN[axis] + VOXEL_SIZE * (np.arange(GRID_SHAPE[axis]) + 0.5)


def _box_voxels(boxes: Boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(box, i, j, k) of every voxel each box claims: centre inside the box grown by ``COVER``, plus the
    voxel of its own centre."""
    boxes = Boxes(boxes.centers, boxes.sizes + 2 * COVER, boxes.yaws, boxes.labels, boxes.velocities, boxes.tints)
    corners = boxes.corners_xy()  # [N,4,2]
    low = np.ceil((corners.min(axis=1) - RANGE_MIN[:2]) / VOXEL_SIZE - 0.5).astype(np.int64)  # [N,2]
    high = np.floor((corners.max(axis=1) - RANGE_MIN[:2]) / VOXEL_SIZE - 0.5).astype(np.int64)
    low, high = np.maximum(low, 0), np.minimum(high, np.array(GRID_SHAPE[:2]) - 1)
    box, i, j = range_pairs(low[:, 0], high[:, 0], low[:, 1], high[:, 1])
    offset = np.stack([voxel_centres(0)[i], voxel_centres(1)[j]], axis=1) - boxes.centers[box, :2]
    cos, sin = np.cos(boxes.yaws[box]), np.sin(boxes.yaws[box])
    inside = (np.abs(cos * offset[:, 0] + sin * offset[:, 1]) <= boxes.sizes[box, 0] / 2) & (
        np.abs(-sin * offset[:, 0] + cos * offset[:, 1]) <= boxes.sizes[box, 1] / 2
    )
    own = np.floor((boxes.centers[:, :2] - RANGE_MIN[:2]) / VOXEL_SIZE).astype(np.int64)  # [N,2]
    in_grid = ((own >= 0) & (own < np.array(GRID_SHAPE[:2]))).all(axis=1)
    box = np.concatenate([box[inside], np.flatnonzero(in_grid)])  # own-centre cells last, so they win
    i = np.concatenate([i[inside], own[in_grid, 0]])
    j = np.concatenate([j[inside], own[in_grid, 1]])

    z_low = np.ceil((boxes.bottoms() - RANGE_MIN[2]) / VOXEL_SIZE - 0.5).astype(np.int64)
    z_high = np.floor((boxes.tops() - RANGE_MIN[2]) / VOXEL_SIZE - 0.5).astype(np.int64)
    thin = z_low > z_high
    z_low[thin] = z_high[thin] = np.floor((boxes.centers[thin, 2] - RANGE_MIN[2]) / VOXEL_SIZE).astype(np.int64)
    z_low, z_high = np.maximum(z_low, 0), np.minimum(z_high, GRID_SHAPE[2] - 1)
    cell, _, k = range_pairs(np.zeros(len(box), np.int64), np.zeros(len(box), np.int64), z_low[box], z_high[box])
    return box[cell], i[cell], j[cell], k


def voxelize(world: World) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy labels uint8 [X,Y,Z] and flow float32 [X,Y,Z,2] of the world at t = 0."""
    labels = np.full(GRID_SHAPE, FREE_LABEL, dtype=np.uint8)
    flow = np.zeros((*GRID_SHAPE, 2), dtype=np.float32)
    x, y = np.meshgrid(voxel_centres(0), voxel_centres(1), indexing="ij")  # [X,Y]
    labels[:, :, GROUND_LEVEL] = world.ground.classify(x, y)[0]
    for part in (slice(0, world.num_static), slice(world.num_static, None)):  # agents overwrite statics
        boxes = world.boxes.select(part)
        box, i, j, k = _box_voxels(boxes)
        labels[i, j, k] = boxes.labels[box]
        flow[i, j, k] = boxes.velocities[box]
    return labels, flow


def build_ground_truth(world: World, name: str, seed: int, lidar_origins: np.ndarray, box_hits: np.ndarray,
                       static_hits: np.ndarray) -> GroundTruth:
    """The truth of ``world``; ``box_hits`` [len(world.boxes)] counts the newest sweep's returns on each box, and
    ``static_hits`` [len(CLASSES)] those inside the grid on the static structure by class."""
    labels, flow = voxelize(world)
    agents, agent_hits = world.agents, np.asarray(box_hits)[world.num_static:]
    low, high = np.array(RANGE_MIN), np.array(RANGE_MIN) + VOXEL_SIZE * np.array(GRID_SHAPE)
    in_grid = ((agents.centers >= low) & (agents.centers < high)).all(axis=1)
    agents = agents.select(in_grid)
    table = np.concatenate([agents.centers, agents.sizes, agents.yaws[:, None], agents.velocities], axis=1)
    ego = world.ego
    return GroundTruth(
        name=name,
        seed=int(seed),
        layout=world.roads.kind,
        labels=labels,
        flow=flow,
        trajectory=ego.trajectory,
        command=ego.command,
        action=ego.action,
        boxes=table.astype(np.float32),
        box_labels=agents.labels.astype(np.uint8),
        box_returns=np.minimum(agent_hits[in_grid], np.iinfo(np.uint16).max).astype(np.uint16),
        static_returns=np.asarray(static_hits).astype(np.uint32),
        lidar_origins=np.asarray(lidar_origins, dtype=np.float32).reshape(-1, 3),  # [S,3]
        ego_velocity=np.array([ego.speed, 0.0], dtype=np.float32),
    )


def save_ground_truth(path: str | Path, truth: GroundTruth) -> None:
    """Write ``truth`` as a compressed npz of plain arrays (strings as unicode arrays; no pickle)."""
    arrays = {item.name: np.asarray(getattr(truth, item.name)) for item in fields(GroundTruth)}
    with open(path, "wb") as handle:  # an open file keeps numpy from appending ".npz" to the name
        np.savez_compressed(handle, **arrays)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a file written by :func:`save_ground_truth`; refuses pickled content."""
    with np.load(path, allow_pickle=False) as data:
        missing = [item.name for item in fields(GroundTruth) if item.name not in data]
        if missing:
            raise ValueError(f"{path}: no {', '.join(missing)} (written by an older drivepi: generate the scenes again)")
        values = {item.name: data[item.name] for item in fields(GroundTruth)}
    for key in ("name", "layout", "command"):
        values[key] = str(values[key])
    for key in ("seed", "action"):
        values[key] = int(values[key])
    return GroundTruth(**values)
