"""Traffic: agents of every movable OpenOcc class with class-fitting sizes, headings and speeds, placed
where they belong — moving in lanes, parked at the kerb, walking or standing on sidewalks, crossing at
crosswalks, semi-trailers behind their tractors, construction vehicles in road-work zones."""

from __future__ import annotations

import numpy as np

from drivepi.clients.wire import MOVABLE_CLASSES
from drivepi.model.world.config import LABEL, AgentSpec, WorldConfig
from drivepi.model.world.ego import EGO_CENTER_AHEAD, EGO_SIZE, EgoMotion
from drivepi.model.world.geometry import apply_pose
from drivepi.model.world.layout import Lane, RoadLayout
from drivepi.model.world.placement import BoxPlacer
from drivepi.model.world.static import WorkZone

# Per class: mean and spread of (length, width, height) as in nuScenes, moving-speed range (m/s), and
# how often it appears among the agents of a scene.
CLASS_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float], float]] = {
    "car": ((4.6, 1.95, 1.73), (0.35, 0.12, 0.18), (3.0, 14.0), 0.40),
    "truck": ((7.0, 2.5, 2.9), (1.5, 0.25, 0.5), (3.0, 12.0), 0.08),
    "trailer": ((10.0, 2.8, 3.6), (2.0, 0.2, 0.4), (3.0, 11.0), 0.04),
    "bus": ((11.0, 2.9, 3.4), (1.2, 0.1, 0.2), (3.0, 10.0), 0.04),
    "construction_vehicle": ((6.4, 2.8, 3.2), (1.0, 0.3, 0.5), (1.0, 4.0), 0.03),
    "bicycle": ((1.75, 0.6, 1.3), (0.1, 0.08, 0.1), (2.0, 6.0), 0.06),
    "motorcycle": ((2.1, 0.8, 1.45), (0.15, 0.08, 0.1), (4.0, 14.0), 0.05),
    "pedestrian": ((0.7, 0.65, 1.75), (0.1, 0.1, 0.12), (0.8, 1.8), 0.30),
}
# Where each class goes: slot kind → probability.
SLOTS = {
    "car": {"lane": 0.65, "parked": 0.35},
    "truck": {"lane": 0.6, "parked": 0.4},
    "trailer": {"tractor": 0.6, "parked": 0.4},
    "bus": {"lane": 0.7, "parked": 0.3},
    "construction_vehicle": {"lane": 0.3, "parked": 0.7},
    "bicycle": {"kerb_lane": 0.5, "sidewalk_parked": 0.5},
    "motorcycle": {"lane": 0.6, "parked": 0.25, "sidewalk_parked": 0.15},
    "pedestrian": {"walking": 0.55, "standing": 0.3, "crossing": 0.15},
}
Size = tuple[float, float, float]
Proposal = tuple[list[float], tuple[float, float]]
REACH = 60.0  # m along each road around the ego where traffic is placed
ATTEMPTS = 12


def class_size(rng: np.random.Generator | None, name: str) -> Size:
    """A size (length, width, height) for class ``name``: its mean, or a draw around it."""
    mean, spread, _, _ = CLASS_STATS[name]
    if rng is None:
        return mean
    draw = np.asarray(mean) + np.asarray(spread) * rng.normal(size=3)
    return tuple(float(v) for v in np.clip(draw, 0.7 * np.asarray(mean), 1.4 * np.asarray(mean)))


def _lane_row(lane: Lane, along: float, lateral: float, size: Size, yaw_noise: float) -> tuple[list[float], float]:
    heading = (0.0 if lane.direction > 0 else np.pi) if lane.axis == 0 else lane.direction * np.pi / 2
    yaw = heading + yaw_noise
    x, y = (along, lane.offset + lateral) if lane.axis == 0 else (lane.offset + lateral, along)
    return [x, y, size[2] / 2, size[0], size[1], size[2], yaw], yaw


def _kerb_side(lane: Lane) -> int:
    """Sign of the lateral offset (added to the lane's across coordinate) towards its kerb, on the right."""
    return -lane.direction if lane.axis == 0 else lane.direction


def _along(rng: np.random.Generator, lane: Lane, around: np.ndarray) -> float:
    centre = around[lane.axis]
    return float(rng.uniform(max(centre - REACH, lane.low), min(centre + REACH, lane.high)))


class _Traffic:
    """Slot generators for one scene: ``propose`` returns a box row (x, y, z, l, w, h, yaw) in the map
    frame and a velocity, to be tried against the placer."""

    def __init__(self, rng: np.random.Generator, roads: RoadLayout, around: np.ndarray) -> None:
        self.rng, self.roads, self.around = rng, roads, around
        lanes = roads.lanes()
        self.drive = [lane for lane in lanes if lane.kind == "drive"]
        self.kerb = [lane for lane in self.drive if lane.is_outer]
        self.parking = [lane for lane in lanes if lane.kind == "parking"]

    def _moving(self, lane: Lane, size: Size, speed_range: tuple[float, float], lateral: float = 0.0) -> Proposal:
        rng = self.rng
        row, yaw = _lane_row(lane, _along(rng, lane, self.around), lateral + rng.normal(0, 0.2), size,
                             np.deg2rad(rng.normal(0, 1.5)))
        speed = float(rng.uniform(*speed_range))
        return row, (speed * np.cos(yaw), speed * np.sin(yaw))

    def _parked(self, size: Size) -> Proposal:
        rng = self.rng
        if self.parking:
            lane = self.parking[int(rng.integers(len(self.parking)))]
            lateral = 0.0
        else:  # no parking lane: park against the kerb of the outer lane
            lane = self.kerb[int(rng.integers(len(self.kerb)))]
            lateral = _kerb_side(lane) * (self.roads.lane_width / 2 - size[1] / 2 - 0.2)
        row, _ = _lane_row(lane, _along(rng, lane, self.around), lateral + rng.normal(0, 0.1), size,
                           np.deg2rad(rng.normal(0, 3)))
        return row, (0.0, 0.0)

    def _sidewalk(self, size: Size, speed: float, heading_noise: float) -> Proposal:
        """A spot on a main-road or cross-road sidewalk; moving along it when ``speed`` > 0."""
        rng, roads = self.rng, self.roads
        side = int(rng.choice([-1, 1]))
        offset = float(rng.uniform(0.4, roads.sidewalk - 0.4))
        along_dir = int(rng.choice([-1, 1]))
        if roads.has_cross and rng.random() < 0.35:
            x = roads.cross_x + side * (roads.half_cross + offset)
            sides = roads.cross_sides
            side_y = sides[int(rng.integers(len(sides)))]
            y = side_y * float(rng.uniform(roads.half_main + roads.sidewalk, REACH))
            yaw = along_dir * np.pi / 2
        else:
            x = self.around[0] + float(rng.uniform(-REACH, REACH))
            y = side * (roads.half_main + offset)
            yaw = 0.0 if along_dir > 0 else np.pi
        yaw += heading_noise
        return [x, y, size[2] / 2, size[0], size[1], size[2], yaw], (speed * np.cos(yaw), speed * np.sin(yaw))

    def propose(self, name: str, slot: str, size: Size) -> Proposal:
        rng, roads = self.rng, self.roads
        speeds = CLASS_STATS[name][2]
        if slot in ("lane", "tractor"):
            return self._moving(self.drive[int(rng.integers(len(self.drive)))], size, speeds)
        if slot == "kerb_lane":
            lane = self.kerb[int(rng.integers(len(self.kerb)))]
            return self._moving(lane, size, speeds, _kerb_side(lane) * (roads.lane_width / 2 - 0.7))
        if slot == "parked":
            return self._parked(size)
        if slot == "sidewalk_parked":
            return self._sidewalk(size, 0.0, float(rng.choice([np.pi / 2, 0.0])))
        if slot in ("walking", "standing"):
            speed = float(rng.uniform(*speeds)) if slot == "walking" else 0.0
            return self._sidewalk(size, speed, np.deg2rad(rng.normal(0, 8)) if speed else float(rng.uniform(-np.pi, np.pi)))
        # crossing: on a crosswalk leg of the junction, heading across the road
        if not roads.has_cross:
            return self._sidewalk(size, float(rng.uniform(*speeds)), 0.0)
        speed, sign = float(rng.uniform(*speeds)), int(rng.choice([-1, 1]))
        if rng.random() < 0.5:
            x = roads.cross_x + int(rng.choice([-1, 1])) * (roads.half_cross + float(rng.uniform(1.5, 3.5)))
            y, yaw = float(rng.uniform(-roads.half_main, roads.half_main)), sign * np.pi / 2
        else:
            side_y = roads.cross_sides[int(rng.integers(len(roads.cross_sides)))]
            x = roads.cross_x + float(rng.uniform(-roads.half_cross, roads.half_cross))
            y, yaw = side_y * (roads.half_main + float(rng.uniform(1.5, 3.5))), 0.0 if sign > 0 else np.pi
        return [x, y, size[2] / 2, size[0], size[1], size[2], yaw], (speed * np.cos(yaw), speed * np.sin(yaw))


def _place_extra(placer: BoxPlacer, specs: tuple[AgentSpec, ...], map_from_ego: np.ndarray) -> None:
    yaw_ego = np.arctan2(map_from_ego[1, 0], map_from_ego[0, 0])
    for spec in specs:
        size = spec.size or class_size(None, spec.label)
        x, y = apply_pose(map_from_ego, np.array([spec.x, spec.y]))
        yaw = spec.yaw + yaw_ego
        row = [x, y, size[2] / 2, size[0], size[1], size[2], yaw]
        placer.add(row, LABEL[spec.label], (spec.speed * np.cos(yaw), spec.speed * np.sin(yaw)), check=False)


def place_agents(
    rng: np.random.Generator,
    roads: RoadLayout,
    ego: EgoMotion,
    placer: BoxPlacer,
    zones: list[WorkZone],
    config: WorldConfig,
) -> None:
    """Add the scene's agents to ``placer`` (map frame): forced ones first, then sampled traffic."""
    map_from_ego = ego.map_from_ego
    around = map_from_ego[:2, 2]
    _place_extra(placer, config.extra_agents, map_from_ego)
    if ego.lead_gap is not None:  # the stopped ego queues behind a stopped vehicle
        name = str(rng.choice(["car", "truck", "bus"], p=[0.75, 0.15, 0.1]))
        size = class_size(rng, name)
        ahead = EGO_CENTER_AHEAD + EGO_SIZE[0] / 2 + ego.lead_gap + size[0] / 2
        x, y = apply_pose(map_from_ego, np.array([ahead, 0.0]))
        placer.add([x, y, size[2] / 2, *size, float(np.arctan2(map_from_ego[1, 0], map_from_ego[0, 0]))], LABEL[name])
    for zone in zones:
        size = class_size(rng, "construction_vehicle")
        row, _ = _lane_row(zone.lane, (zone.low + zone.high) / 2, 0.0, size, np.deg2rad(rng.normal(0, 4)))
        placer.add(row, LABEL["construction_vehicle"], tint=float(rng.uniform(0.85, 1.15)), margin=0.0)

    traffic = _Traffic(rng, roads, around)
    count = int(rng.integers(config.num_agents[0], config.num_agents[1] + 1))
    weights = np.array([CLASS_STATS[name][3] for name in MOVABLE_CLASSES])
    draws = list(rng.choice(len(MOVABLE_CLASSES), size=count, p=weights / weights.sum()))
    if config.every_class:
        draws = list(range(len(MOVABLE_CLASSES))) + draws[len(MOVABLE_CLASSES):]
    for index in draws:
        name = MOVABLE_CLASSES[index]
        slots = SLOTS[name]
        for _ in range(ATTEMPTS):
            slot = str(rng.choice(list(slots), p=list(slots.values())))
            size = class_size(rng, name)
            if slot == "tractor":  # a semi-trailer: a short truck pulling the trailer
                tractor = (float(rng.uniform(5.5, 7.0)), size[1], float(rng.uniform(2.8, 3.4)))
                row, velocity = traffic.propose("truck", "lane", tractor)
                heading = np.array([np.cos(row[6]), np.sin(row[6])])
                back = np.array(row[:2]) - heading * (tractor[0] / 2 + size[0] / 2 + 0.3)
                trailer = [back[0], back[1], size[2] / 2, *size, row[6]]
                if placer.collides(row, velocity) or placer.collides(trailer, velocity):
                    continue
                placer.add(row, LABEL["truck"], velocity, tint=float(rng.uniform(0.85, 1.15)), check=False)
                placer.add(trailer, LABEL["trailer"], velocity, tint=float(rng.uniform(0.85, 1.15)), check=False)
                break
            row, velocity = traffic.propose(name, slot, size)
            if placer.add(row, LABEL[name], velocity, tint=float(rng.uniform(0.85, 1.15))):
                break
