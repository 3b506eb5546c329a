"""Collision-free placement of boxes: each new box is kept only where it overlaps nothing placed so far
(in 3D, so a pedestrian may stand under a tree crown) and stays out of the ego's swept corridor."""

from __future__ import annotations

import numpy as np

from drivepi.model.world.geometry import Boxes, footprint_corners, footprints_overlap


class BoxPlacer:
    """Accumulates boxes, refusing those that collide.

    A moving box is tested along its path over ``sweep`` seconds (it is stretched along its velocity),
    so that agents do not drive through each other during the LiDAR sweeps.

    Example::

        placer = BoxPlacer(keep_clear=corridor)
        placer.add([12.0, -1.8, 0.87, 4.6, 1.9, 1.73, 0.0], label=0, velocity=(8.0, 0.0))
        boxes = placer.boxes()
    """

    def __init__(self, keep_clear: Boxes | None = None, sweep: tuple[float, float] = (-0.5, 0.5)) -> None:
        self._rows: list[list[float]] = []
        self._labels: list[int] = []
        self._velocities: list[tuple[float, float]] = []
        self._tints: list[float] = []
        self._corners = np.zeros((0, 4, 2))
        self._circles = np.zeros((0, 3))  # bounding circle (x, y, radius) of each placed footprint
        self._bottoms = np.zeros(0)
        self._tops = np.zeros(0)
        self._sweep = sweep
        clear = keep_clear if keep_clear is not None else Boxes.empty()
        self._clear_corners = clear.corners_xy()
        self._clear_circles = _circles(self._clear_corners)
        self._clear_tops = clear.tops()

    def __len__(self) -> int:
        return len(self._rows)

    def _swept(self, row: list[float], velocity: tuple[float, float]) -> np.ndarray:
        x, y, _, length, width, _, yaw = row
        vx, vy = velocity
        start, end = self._sweep
        middle = (start + end) / 2
        stretch = float(np.hypot(vx, vy)) * (end - start)
        centre = np.array([[x + vx * middle, y + vy * middle]])
        return footprint_corners(centre, np.array([[length + stretch, width]]), np.array([yaw]))[0]

    def collides(self, row: list[float], velocity: tuple[float, float] = (0.0, 0.0), margin: float = 0.15) -> bool:
        """Whether a box (x, y, z, length, width, height, yaw) would hit a placed box or the corridor."""
        grown = list(row)
        grown[3] += 2 * margin
        grown[4] += 2 * margin
        corners = self._swept(grown, velocity)
        bottom, top = row[2] - row[5] / 2, row[2] + row[5] / 2
        circle = _circles(corners[None])[0]
        placed = _near(circle, self._circles) & (bottom < self._tops) & (self._bottoms < top)
        if footprints_overlap(corners, self._corners[placed]).any():
            return True
        corridor = _near(circle, self._clear_circles) & (bottom < self._clear_tops)
        return bool(footprints_overlap(corners, self._clear_corners[corridor]).any())

    def add(
        self,
        row: list[float],
        label: int,
        velocity: tuple[float, float] = (0.0, 0.0),
        tint: float = 1.0,
        check: bool = True,
        margin: float = 0.15,
    ) -> bool:
        """Place the box unless it collides (``check=False`` forces it in); True when placed."""
        row = [float(value) for value in row]
        if check and self.collides(row, velocity, margin):
            return False
        self._rows.append(row)
        self._labels.append(int(label))
        self._velocities.append((float(velocity[0]), float(velocity[1])))
        self._tints.append(float(tint))
        swept = self._swept(row, velocity)[None]
        self._corners = np.concatenate([self._corners, swept])
        self._circles = np.concatenate([self._circles, _circles(swept)])
        self._bottoms = np.append(self._bottoms, row[2] - row[5] / 2)
        self._tops = np.append(self._tops, row[2] + row[5] / 2)
        return True

    def boxes(self, start: int = 0) -> Boxes:
        """Everything placed (from index ``start`` on) as :class:`Boxes`."""
        if len(self._rows) <= start:
            return Boxes.empty()
        return Boxes.from_rows(self._rows[start:], self._labels[start:], self._velocities[start:], self._tints[start:])


def _circles(corners: np.ndarray) -> np.ndarray:
    """Bounding circles (x, y, radius) [M,3] of footprints [M,4,2]."""
    centres = corners.mean(axis=1)
    return np.column_stack([centres, np.linalg.norm(corners - centres[:, None], axis=-1).max(axis=1)])


def _near(circle: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Cheap pre-test before the separating-axis one: which bounding circles meet ``circle``."""
    return np.hypot(circles[:, 0] - circle[0], circles[:, 1] - circle[1]) <= circle[2] + circles[:, 2]
