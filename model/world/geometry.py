"""Geometry shared by the world's parts: yaw-oriented boxes, 2D rigid poses, overlap tests, index ranges.

Every solid thing in the world (buildings, trees, poles, barriers, cones, agents) is a box that stands
upright and turns about z only, so ray casting, rendering and voxelisation all work on one struct of
arrays, :class:`Boxes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Boxes:
    """Upright boxes as a struct of arrays (all float64 except ``labels``).

    ``centers`` [N,3] gravity centres, ``sizes`` [N,3] (length along the heading, width, height),
    ``yaws`` [N] rad about z, ``labels`` [N] uint8 OpenOcc class, ``velocities`` [N,2] m/s,
    ``tints`` [N] brightness factors for the cameras, so that neighbours of one class stay apart.

    Example::

        cars = Boxes.from_rows([[10, 0, 0.87, 4.6, 1.9, 1.73, 0.0]], labels=[0])
        later = cars.at_time(0.5)          # moved along their velocities
    """

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    labels: np.ndarray
    velocities: np.ndarray
    tints: np.ndarray

    @classmethod
    def empty(cls) -> Boxes:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint8), np.zeros((0, 2)), np.ones(0))

    @classmethod
    def from_rows(
        cls,
        rows: list[list[float]] | np.ndarray,
        labels: list[int] | np.ndarray,
        velocities: list[list[float]] | np.ndarray | None = None,
        tints: list[float] | np.ndarray | None = None,
    ) -> Boxes:
        """Boxes from rows ``(x, y, z, length, width, height, yaw)``."""
        table = np.asarray(rows, dtype=np.float64).reshape(-1, 7)  # [N,7]
        count = len(table)
        return cls(
            centers=table[:, :3].copy(),
            sizes=table[:, 3:6].copy(),
            yaws=table[:, 6].copy(),
            labels=np.asarray(labels, dtype=np.uint8).reshape(count),
            velocities=np.zeros((count, 2)) if velocities is None else np.asarray(velocities, float).reshape(count, 2),
            tints=np.ones(count) if tints is None else np.asarray(tints, float).reshape(count),
        )

    def __len__(self) -> int:
        return len(self.labels)

    def select(self, index: np.ndarray) -> Boxes:
        return Boxes(*(getattr(self, name)[index] for name in _FIELDS))

    def at_time(self, dt: float) -> Boxes:
        """The boxes ``dt`` seconds later (negative: earlier), moving at constant velocity."""
        centers = self.centers.copy()
        centers[:, :2] += self.velocities * dt
        return Boxes(centers, self.sizes, self.yaws, self.labels, self.velocities, self.tints)

    def transformed(self, pose: np.ndarray) -> Boxes:
        """The boxes in another frame; ``pose`` [3,3] maps this frame's xy into the other one."""
        rotation = pose[:2, :2]
        centers = self.centers.copy()
        centers[:, :2] = rotate(rotation, self.centers[:, :2]) + pose[:2, 2]
        yaws = self.yaws + np.arctan2(rotation[1, 0], rotation[0, 0])
        return Boxes(centers, self.sizes, wrap_angle(yaws), self.labels, rotate(rotation, self.velocities), self.tints)

    def corners_xy(self) -> np.ndarray:
        """Footprint corners [N,4,2], counter-clockwise."""
        return footprint_corners(self.centers[:, :2], self.sizes[:, :2], self.yaws)

    def bottoms(self) -> np.ndarray:
        return self.centers[:, 2] - self.sizes[:, 2] / 2

    def tops(self) -> np.ndarray:
        return self.centers[:, 2] + self.sizes[:, 2] / 2


_FIELDS = ("centers", "sizes", "yaws", "labels", "velocities", "tints")


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles mapped into [-π, π)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """Homogeneous 2D pose [3,3]: maps a point of the posed frame into its parent frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def apply_pose(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points [...,2] mapped by a [3,3] pose."""
    return rotate(pose[:2, :2], xy) + pose[:2, 2]


def rotate(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``matrix`` [D,D] applied to points [...,D].

    einsum rather than ``@``: for rows this narrow BLAS threads cost more than they save, and they
    fight over a shared CPU (a 67k×3 product took 38 ms threaded, 4 ms in one thread).
    """
    return np.einsum("ij,...j->...i", matrix, points)


def footprint_corners(centers: np.ndarray, lengths_widths: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Rectangle corners [N,4,2] from centres [N,2], (length, width) [N,2] and yaws [N]."""
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) / 2  # [4,2]
    local = signs[None] * lengths_widths[:, None, :]  # [N,4,2]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y], axis=-1) + centers[:, None, :]


def footprints_overlap(corners: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Separating-axis test of one rectangle [4,2] against many [M,4,2]; True where they overlap."""
    if len(others) == 0:
        return np.zeros(0, dtype=bool)
    edges_own = np.diff(corners[[0, 1, 2]], axis=0)  # [2,2]: both edge directions of the one rectangle
    edges_other = np.diff(others[:, [0, 1, 2]], axis=1)  # [M,2,2]
    axes = np.concatenate([np.broadcast_to(edges_own, (len(others), 2, 2)), edges_other], axis=1)  # [M,4,2]
    own = np.einsum("mad,cd->mac", axes, corners)  # [M,4 axes,4 corners]
    other = np.einsum("mad,mcd->mac", axes, others)
    apart = (own.max(-1) < other.min(-1)) | (other.max(-1) < own.min(-1))  # [M,4]
    return ~apart.any(axis=1)


def range_pairs(low_u: np.ndarray, high_u: np.ndarray, low_v: np.ndarray, high_v: np.ndarray):
    """Every (item, u, v) with ``low_u ≤ u ≤ high_u`` and ``low_v ≤ v ≤ high_v`` per item, flattened.

    This one helper turns per-box index rectangles into candidate work lists: LiDAR (column, beam),
    camera (pixel column, row) and voxel (i, j) ranges. Returns three int64 arrays of equal length.
    """
    count_u = np.maximum(high_u - low_u + 1, 0)
    count_v = np.maximum(high_v - low_v + 1, 0)
    counts = count_u * count_v
    item = np.repeat(np.arange(len(counts)), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    u = low_u[item] + offset // count_v[item]
    v = low_v[item] + offset % count_v[item]
    return item, u, v
