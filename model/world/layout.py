"""Road layouts — straight roads, four-way intersections, T-junctions — and the ground they lay out.

Everything here lives in the *map frame*: the main road runs along x centred on y = 0, traffic keeps to
the right, and a cross road (if any) runs along y through x = ``cross_x``. The ground is analytic: any
point can be classified (driveable surface, sidewalk, other_flat, terrain) and checked for paint, so
LiDAR, cameras and the occupancy grid agree exactly with no raster in between.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.model.world.config import LABEL
from drivepi.model.world.geometry import apply_pose

DRIVE, SIDEWALK, OTHER_FLAT, TERRAIN = LABEL["driveable_surface"], LABEL["sidewalk"], LABEL["other_flat"], LABEL["terrain"]
PAINT_HALF_WIDTH = 0.08  # lane lines are ~15 cm wide


@dataclass(frozen=True)
class Lane:
    """One lane: runs along map ``axis`` (0 = x, 1 = y) at ``offset`` on the other axis, traffic going
    ``direction`` (±1), between ``low`` and ``high`` along the axis. ``kind`` is "drive" or "parking"."""

    axis: int
    offset: float
    direction: int
    kind: str
    low: float = -np.inf
    high: float = np.inf
    is_outer: bool = False


@dataclass(frozen=True)
class RoadLayout:
    """The road network around the ego, in the map frame.

    Example::

        roads = build_roads(np.random.default_rng(0), "intersection")
        labels, paint = roads.classify(np.array([0.0]), np.array([-1.7]))   # on the road
    """

    kind: str
    lane_width: float
    lanes_main: int
    median: float
    parking: float
    sidewalk: float
    setbacks: tuple[float, float]  # terrain strip behind the sidewalk on the right (y < 0) and left side
    lanes_cross: int = 0
    cross_x: float = 0.0
    cross_side: int = 0  # T-junctions: +1 the cross road leaves to the left (y > 0), -1 to the right
    corner_radius: float = 5.0
    patches: tuple[tuple[float, float, float, float], ...] = ()  # other_flat rectangles (x0, x1, y0, y1)

    @property
    def has_cross(self) -> bool:
        return self.kind != "straight"

    @property
    def half_main(self) -> float:
        return self.median / 2 + self.lanes_main * self.lane_width + self.parking

    @property
    def half_cross(self) -> float:
        return self.lanes_cross * self.lane_width

    @property
    def cross_sides(self) -> tuple[int, ...]:
        """Sides of the main road (sign of y) that the cross road leaves to."""
        if not self.has_cross:
            return ()
        return (-1, 1) if self.cross_side == 0 else (self.cross_side,)

    def main_lane_offset(self, direction: int, index: int) -> float:
        """Signed y of lane ``index`` (0 = innermost) of the main road, for traffic going ``direction``."""
        return -direction * (self.median / 2 + (index + 0.5) * self.lane_width)

    def cross_lane_offset(self, direction: int, index: int) -> float:
        """Map x of lane ``index`` of the cross road for traffic going ``direction`` along y."""
        return self.cross_x + direction * (index + 0.5) * self.lane_width

    def lanes(self) -> list[Lane]:
        lanes = []
        for direction in (1, -1):
            for index in range(self.lanes_main):
                offset = self.main_lane_offset(direction, index)
                lanes.append(Lane(0, offset, direction, "drive", is_outer=index == self.lanes_main - 1))
            if self.parking:
                offset = -direction * (self.half_main - self.parking / 2)
                lanes.append(Lane(0, offset, direction, "parking"))
        if self.has_cross:
            # A four-way cross road is one straight line of lanes; a T's stops at the main road.
            low, high = {0: (-np.inf, np.inf), 1: (self.half_main, np.inf), -1: (-np.inf, -self.half_main)}[self.cross_side]
            for direction in (1, -1):
                for index in range(self.lanes_cross):
                    offset = self.cross_lane_offset(direction, index)
                    lanes.append(Lane(1, offset, direction, "drive", low, high, index == self.lanes_cross - 1))
        return lanes

    def _beyond_main(self, y: np.ndarray, margin: float) -> np.ndarray:
        """Points on a side the cross road leaves to, at least ``margin`` past the main road's centre."""
        mask = np.zeros(y.shape, dtype=bool)
        for side in self.cross_sides:
            mask |= side * y >= margin
        return mask

    def classify(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground class (uint8) and lane paint (bool) at map points; later rules win, as on a map."""
        labels = np.full(x.shape, TERRAIN, dtype=np.uint8)
        for x0, x1, y0, y1 in self.patches:
            labels[(x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = OTHER_FLAT
        abs_y, half_main = np.abs(y), self.half_main
        labels[abs_y < half_main + self.sidewalk] = SIDEWALK
        dx = np.abs(x - self.cross_x)
        if self.has_cross:
            labels[(dx < self.half_cross + self.sidewalk) & self._beyond_main(y, half_main)] = SIDEWALK
        labels[abs_y < half_main] = DRIVE
        if self.has_cross:
            half_cross, radius = self.half_cross, self.corner_radius
            labels[(dx < half_cross) & self._beyond_main(y, -half_main)] = DRIVE
            # Rounded kerbs: the corner square between both roads is road outside the kerb circle.
            for side_y in self.cross_sides:
                for side_x in (-1, 1):
                    along, across = side_x * (x - self.cross_x), side_y * y
                    square = (along >= half_cross) & (along < half_cross + radius)
                    square &= (across >= half_main) & (across < half_main + radius)
                    outside = (along - half_cross - radius) ** 2 + (across - half_main - radius) ** 2 > radius**2
                    labels[square & outside] = DRIVE
        if self.median:
            island = abs_y < self.median / 2
            if self.has_cross:
                island &= dx >= self.half_cross + 5.0  # the median stops short of the crosswalks
            labels[island] = OTHER_FLAT
        return labels, self._paint(x, y, labels == DRIVE)

    def _paint(self, x: np.ndarray, y: np.ndarray, on_road: np.ndarray) -> np.ndarray:
        abs_y, width = np.abs(y), self.lane_width
        dx = np.abs(x - self.cross_x)
        dashed = np.mod(x, 9.0) < 3.0
        paint = np.zeros(x.shape, dtype=bool)
        if not self.median:
            paint |= abs_y < PAINT_HALF_WIDTH
        for index in range(1, self.lanes_main):
            paint |= (np.abs(abs_y - self.median / 2 - index * width) < PAINT_HALF_WIDTH) & dashed
        if self.parking:
            paint |= np.abs(abs_y - self.half_main + self.parking) < PAINT_HALF_WIDTH
        if self.has_cross:
            half_cross, half_main = self.half_cross, self.half_main
            paint &= dx >= half_cross  # no lane lines inside the junction box
            cross = self._beyond_main(y, half_main + 5.0)
            paint |= cross & (dx < PAINT_HALF_WIDTH)
            for index in range(1, self.lanes_cross):
                paint |= cross & (np.abs(dx - index * width) < PAINT_HALF_WIDTH) & (np.mod(y, 9.0) < 3.0)
            stripes_main = (dx > half_cross + 1.0) & (dx < half_cross + 4.0) & (abs_y < half_main)
            paint |= stripes_main & (np.mod(y, 1.2) < 0.6)
            stripes_cross = self._beyond_main(y, half_main + 1.0) & ~self._beyond_main(y, half_main + 4.0)
            paint |= stripes_cross & (dx < half_cross) & (np.mod(x, 1.2) < 0.6)
            # Stop lines across the lanes that approach the junction (right-hand traffic).
            approaching = np.sign(self.cross_x - x) == -np.sign(y)
            paint |= (dx > half_cross + 4.5) & (dx < half_cross + 5.0) & (abs_y < half_main) & approaching
        return paint & on_road


def build_roads(rng: np.random.Generator, kind: str) -> RoadLayout:
    """A random road layout of ``kind`` ("straight", "intersection" or "t_junction")."""
    lane_width = float(rng.uniform(3.2, 3.7))
    lanes_main = int(rng.choice([1, 2], p=[0.55, 0.45]))
    median = float(rng.uniform(1.2, 3.0)) if lanes_main == 2 and rng.random() < 0.5 else 0.0
    parking = 2.4 if rng.random() < 0.5 else 0.0
    sidewalk = float(rng.uniform(2.0, 4.5))
    setbacks = (float(rng.uniform(0.0, 8.0)), float(rng.uniform(0.0, 8.0)))
    half_main = median / 2 + lanes_main * lane_width + parking
    patches = []
    for _ in range(rng.integers(0, 3)):
        side = rng.choice([-1, 1])
        x0 = float(rng.uniform(-70, 60))
        near = half_main + sidewalk
        far = near + float(rng.uniform(4.0, 12.0))
        y0, y1 = (near, far) if side > 0 else (-far, -near)
        patches.append((x0, x0 + float(rng.uniform(8.0, 25.0)), y0, y1))
    common = dict(lane_width=lane_width, lanes_main=lanes_main, median=median, parking=parking,
                  sidewalk=sidewalk, setbacks=setbacks, patches=tuple(patches))
    if kind == "straight":
        return RoadLayout(kind=kind, **common)
    cross_side = 0 if kind == "intersection" else int(rng.choice([-1, 1]))
    return RoadLayout(kind=kind, lanes_cross=int(rng.choice([1, 2])), cross_x=0.0, cross_side=cross_side,
                      corner_radius=float(rng.uniform(3.0, 7.0)), **common)


@dataclass(frozen=True)
class Ground:
    """The ground seen from the ego frame: a road layout plus the ego→map pose.

    Example::

        labels, paint = ground.classify(points[:, 0], points[:, 1])   # ego-frame xy
    """

    roads: RoadLayout
    map_from_ego: np.ndarray  # [3,3]

    def classify(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = apply_pose(self.map_from_ego, np.stack([x, y], axis=-1))  # [...,2] map frame
        return self.roads.classify(xy[..., 0], xy[..., 1])
