"""Static structure along the roads: buildings, parks, walls, street trees, light and signal poles,
barrier rows, traffic cones and road-work zones. All boxes, all in the map frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.model.world.config import LABEL
from drivepi.model.world.layout import Lane, RoadLayout
from drivepi.model.world.placement import BoxPlacer

MANMADE, VEGETATION = LABEL["manmade"], LABEL["vegetation"]
BARRIER, CONE = LABEL["barrier"], LABEL["traffic_cone"]
REACH = 85.0  # m around the ego that gets built up (LiDAR range 70 m plus a margin)


@dataclass(frozen=True)
class WorkZone:
    """A coned-off stretch ``low``…``high`` (map x) of ``lane``, where a construction vehicle parks."""

    low: float
    high: float
    lane: Lane


def _row(axis: int, along: float, across: float, length: float, width: float, height: float,
         bottom: float = 0.0, yaw: float = 0.0) -> list[float]:
    """A box row (x, y, z, l, w, h, yaw) for a street along map ``axis`` (0 = x, 1 = y)."""
    if axis == 0:
        return [along, across, bottom + height / 2, length, width, height, yaw]
    return [across, along, bottom + height / 2, length, width, height, np.pi / 2 + yaw]


def _free(along: float, half: float, skips: list[tuple[float, float]]) -> bool:
    return all(along + half < low or along - half > high for low, high in skips)


@dataclass(frozen=True)
class _Street:
    """One side of a road: boxes go at ``centre + side * offset`` across, ``span`` along."""

    axis: int
    centre: float
    side: int
    half_width: float  # kerb offset from the road's centre line
    frontage: float  # offset of the building line
    span: tuple[float, float]
    skips: list[tuple[float, float]]

    def across(self, offset: float) -> float:
        return self.centre + self.side * offset


def _streets(roads: RoadLayout, rng: np.random.Generator, around: np.ndarray) -> list[_Street]:
    streets, sidewalk = [], roads.sidewalk
    junction = roads.half_cross + sidewalk + 2.0
    for side, setback in zip((-1, 1), roads.setbacks):
        skips = [(roads.cross_x - junction, roads.cross_x + junction)] if side in roads.cross_sides else []
        span = (around[0] - REACH, around[0] + REACH)
        streets.append(_Street(0, 0.0, side, roads.half_main, roads.half_main + sidewalk + setback, span, skips))
    start = roads.half_main + sidewalk + 1.0
    for cross_side in roads.cross_sides:
        span = (start, around[1] + REACH) if cross_side > 0 else (around[1] - REACH, -start)
        if roads.cross_side == 0:
            span, skips = (around[1] - REACH, around[1] + REACH), [(-start, start)]
        else:
            skips = []
        for side in (-1, 1):
            frontage = roads.half_cross + sidewalk + float(rng.uniform(0.0, 6.0))
            streets.append(_Street(1, roads.cross_x, side, roads.half_cross, frontage, span, skips))
        if roads.cross_side == 0:
            break  # the four-way cross road is one street with the junction skipped
    return streets


def _tree(rng: np.random.Generator, placer: BoxPlacer, street: _Street, along: float, offset: float) -> None:
    trunk = float(rng.uniform(1.8, 3.2))
    crown, crown_height = float(rng.uniform(2.2, 5.0)), float(rng.uniform(2.5, 5.5))
    yaw = float(rng.uniform(0, np.pi / 2))
    across = street.across(offset)
    if placer.add(_row(street.axis, along, across, 0.35, 0.35, trunk), VEGETATION):
        placer.add(_row(street.axis, along, across, crown, crown, crown_height, bottom=trunk, yaw=yaw), VEGETATION,
                   tint=float(rng.uniform(0.85, 1.15)), check=False)


def _frontage(rng: np.random.Generator, placer: BoxPlacer, street: _Street) -> None:
    """Buildings (most streets), a park, or an open lot behind a wall."""
    style = rng.choice(["buildings", "park", "open"], p=[0.65, 0.2, 0.15])
    along = street.span[0] + float(rng.uniform(0.0, 10.0))
    while along < street.span[1]:
        length = float(rng.uniform(8.0, 35.0))
        middle = along + length / 2
        if not _free(middle, length / 2, street.skips):
            along += 4.0
            continue
        if style == "buildings":
            depth = float(rng.uniform(8.0, 25.0))
            height = float(rng.uniform(4.0, 10.0) if rng.random() < 0.6 else rng.uniform(10.0, 24.0))
            row = _row(street.axis, middle, street.across(street.frontage + depth / 2), length, depth, height)
            placer.add(row, MANMADE, tint=float(rng.uniform(0.75, 1.2)))
            along += length + (float(rng.uniform(1.0, 8.0)) if rng.random() < 0.6 else 0.4)
        elif style == "park":
            for _ in range(int(length // 7) + 1):
                _tree(rng, placer, street, along + float(rng.uniform(0, length)), street.frontage + float(rng.uniform(1, 20)))
            if rng.random() < 0.5:
                hedge = _row(street.axis, middle, street.across(street.frontage + 0.6), length - 1.0, 0.9,
                             float(rng.uniform(0.8, 1.5)))
                placer.add(hedge, VEGETATION)
            along += length
        else:
            wall = _row(street.axis, middle, street.across(street.frontage + 0.15), length - 1.5, 0.25,
                        float(rng.uniform(1.0, 2.2)))
            placer.add(wall, MANMADE, tint=float(rng.uniform(0.8, 1.1)))
            along += length


def _furniture(rng: np.random.Generator, placer: BoxPlacer, street: _Street, sidewalk: float) -> None:
    """Street trees near the back of the sidewalk and light poles at the kerb."""
    if rng.random() < 0.6:
        along = street.span[0] + float(rng.uniform(0, 10))
        while along < street.span[1]:
            if _free(along, 3.0, street.skips):
                _tree(rng, placer, street, along, street.half_width + sidewalk - 0.8)
            along += float(rng.uniform(7.0, 14.0))
    along = street.span[0] + float(rng.uniform(0, 20))
    while along < street.span[1]:
        if _free(along, 1.0, street.skips):
            placer.add(_row(street.axis, along, street.across(street.half_width + 0.45), 0.3, 0.3,
                            float(rng.uniform(6.0, 8.5))), MANMADE)
        along += float(rng.uniform(18.0, 35.0))


def _signals(placer: BoxPlacer, roads: RoadLayout) -> None:
    """A signal pole with its head on the sidewalk at every corner of the junction."""
    inset = (roads.corner_radius - 0.7) / np.sqrt(2)
    for side_y in roads.cross_sides:
        for side_x in (-1, 1):
            x = roads.cross_x + side_x * (roads.half_cross + roads.corner_radius - inset)
            y = side_y * (roads.half_main + roads.corner_radius - inset)
            if placer.add([x, y, 2.25, 0.3, 0.3, 4.5, 0.0], MANMADE):
                placer.add([x, y, 4.95, 0.45, 0.45, 0.9, 0.0], MANMADE, tint=0.6, check=False)


def _barrier_row(rng: np.random.Generator, placer: BoxPlacer, y: float, low: float, high: float) -> None:
    piece = float(rng.uniform(2.0, 2.6))
    height, width = float(rng.uniform(0.8, 1.1)), float(rng.uniform(0.4, 0.6))
    for x in np.arange(low, high, piece + 0.1):
        placer.add([x + piece / 2, y, height / 2, piece, width, height, 0.0], BARRIER, margin=0.02)


def _work_zone(rng: np.random.Generator, placer: BoxPlacer, roads: RoadLayout, around: np.ndarray) -> WorkZone | None:
    """Cones along the inner edge of a kerbside lane and barriers across both ends of the stretch."""
    lanes = [lane for lane in roads.lanes() if lane.axis == 0 and (lane.kind == "parking" or lane.is_outer)]
    lane = lanes[int(rng.integers(len(lanes)))]
    half = (roads.parking if lane.kind == "parking" else roads.lane_width) / 2
    low = around[0] + float(rng.uniform(-45.0, 35.0))
    high = low + float(rng.uniform(10.0, 24.0))
    if roads.has_cross and not _free((low + high) / 2, (high - low) / 2, [(roads.cross_x - roads.half_cross - 6,
                                                                            roads.cross_x + roads.half_cross + 6)]):
        return None
    inner = lane.offset - np.sign(lane.offset) * (half - 0.3)
    cone = float(rng.uniform(0.35, 0.45)), float(rng.uniform(0.7, 1.0))
    rows = [([x, inner, cone[1] / 2, cone[0], cone[0], cone[1], 0.0], CONE)
            for x in np.arange(low, high, float(rng.uniform(2.5, 4.0)))]
    for x in (low - 0.6, high + 0.6):
        rows.append(([x, lane.offset, 0.5, 2 * half - 0.3, 0.5, 1.0, np.pi / 2], BARRIER))
    if any(placer.collides(row) for row, _ in rows):
        return None
    for row, label in rows:
        placer.add(row, label, check=False)
    return WorkZone(low, high, lane)


def build_static(rng: np.random.Generator, roads: RoadLayout, placer: BoxPlacer, around: np.ndarray) -> list[WorkZone]:
    """Place the static world into ``placer`` around map point ``around``; returns the road-work zones."""
    if roads.has_cross:
        _signals(placer, roads)
    streets = _streets(roads, rng, around)
    for street in streets:
        _furniture(rng, placer, street, roads.sidewalk)
    for street in streets:
        _frontage(rng, placer, street)
    zones = [zone for zone in (_work_zone(rng, placer, roads, around) for _ in range(2)) if zone] if rng.random() < 0.6 else []
    if not roads.median and rng.random() < 0.25:
        low = around[0] + float(rng.uniform(-40.0, 0.0))
        high = low + float(rng.uniform(15.0, 40.0))
        if not roads.has_cross or _free((low + high) / 2, (high - low) / 2, [(roads.cross_x - roads.half_cross - 6,
                                                                              roads.cross_x + roads.half_cross + 6)]):
            _barrier_row(rng, placer, 0.0, low, high)
    for _ in range(int(rng.integers(0, 4))):  # stray cones at the kerb
        side = int(rng.choice([-1, 1]))
        x, y = around[0] + float(rng.uniform(-40, 40)), side * (roads.half_main - 0.4)
        placer.add([x, y, 0.4, 0.4, 0.4, 0.8, 0.0], CONE)
    return zones
