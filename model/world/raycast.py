"""Ray casting against upright boxes and the ground plane, shared by the LiDAR and the cameras.

The sensors first cull: each box only meets the rays inside its angular (LiDAR) or image (camera)
footprint, so work grows with what is visible rather than rays × boxes. The exact intersections of
those candidate (box, ray) pairs are slab tests in each box's own frame, all in one vectorised pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.model.world.geometry import Boxes

GROUND, MISS = -1, -2  # values of Hits.target that are not box indices


@dataclass
class Hits:
    """Nearest hit per ray: ``distance`` [R] (inf on a miss), ``target`` [R] (box index, GROUND or
    MISS) and the surface ``normal`` [R,3] (ego frame)."""

    distance: np.ndarray
    target: np.ndarray
    normal: np.ndarray


def cast_rays(
    origin: np.ndarray,
    directions: np.ndarray,
    boxes: Boxes,
    box_index: np.ndarray,
    ray_index: np.ndarray,
    max_distance: float,
) -> Hits:
    """Cast unit ``directions`` [R,3] from ``origin`` [3] against candidate pairs (box_index, ray_index)
    and against the ground plane z = 0; hits beyond ``max_distance`` are misses."""
    num_rays = len(directions)
    cos, sin = np.cos(boxes.yaws), np.sin(boxes.yaws)
    dx, dy = origin[0] - boxes.centers[:, 0], origin[1] - boxes.centers[:, 1]
    # Per box: the ray origin in the box's frame. Per pair: the ray direction in it. One 1D array per
    # axis rather than [K,3]: reductions over a length-3 axis are slow in numpy, 1D ufuncs are not.
    # float32 for the pairs halves the memory traffic.
    c, s = cos.astype(np.float32)[box_index], sin.astype(np.float32)[box_index]
    ray_x, ray_y, ray_z = (directions[:, axis].astype(np.float32)[ray_index] for axis in range(3))
    local_dir = (c * ray_x + s * ray_y, c * ray_y - s * ray_x, ray_z)
    local_origin = (cos * dx + sin * dy, cos * dy - sin * dx, origin[2] - boxes.centers[:, 2])
    t_enter, near, far = [], None, None
    for axis in range(3):
        direction = local_dir[axis]
        inverse = 1.0 / np.where(np.abs(direction) < 1e-9, np.float32(1e-9), direction)  # parallel: never enters
        start = local_origin[axis].astype(np.float32)[box_index]
        half = (boxes.sizes[:, axis] / 2).astype(np.float32)[box_index]
        t_low, t_high = (-half - start) * inverse, (half - start) * inverse
        enter, leave = np.minimum(t_low, t_high), np.maximum(t_low, t_high)
        t_enter.append(enter)
        near = enter if near is None else np.maximum(near, enter)
        far = leave if far is None else np.minimum(far, leave)
    hit = (near <= far) & (near > 1e-3) & (near < max_distance)

    distance = np.full(num_rays, np.inf, dtype=np.float32)
    rays, pairs = ray_index[hit], np.flatnonzero(hit)
    np.minimum.at(distance, rays, near[hit])
    winners = pairs[near[pairs] == distance[rays]]
    target = np.full(num_rays, MISS, dtype=np.int64)
    won_rays = ray_index[winners]
    target[won_rays] = box_index[winners]
    # The entry face is on the slab entered last; its outward normal points against the ray.
    entered = np.stack([enter[winners] for enter in t_enter], axis=1)  # [W,3]
    face = entered.argmax(axis=1)
    sign = -np.sign(np.stack([d[winners] for d in local_dir], axis=1)[np.arange(len(winners)), face])
    nx, ny, nz = (np.where(face == axis, sign, 0).astype(np.float32) for axis in range(3))
    cw, sw = c[winners], s[winners]
    normal = np.zeros((num_rays, 3), dtype=np.float32)
    normal[won_rays] = np.stack([cw * nx - sw * ny, sw * nx + cw * ny, nz], axis=1)

    down = directions[:, 2] < -1e-6
    ground = np.full(num_rays, np.inf, dtype=np.float32)
    ground[down] = -origin[2] / directions[down, 2]
    on_ground = (ground < distance) & (ground < max_distance)
    distance[on_ground] = ground[on_ground]
    target[on_ground] = GROUND
    normal[on_ground] = (0.0, 0.0, 1.0)
    return Hits(distance, target, normal)
