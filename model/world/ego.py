"""The ego vehicle's manoeuvre: a lane-following path (straight, or a 90° turn at the junction) with a
speed profile, from which come its past poses (LiDAR sweeps), its status, the future trajectory, the
driving command and the action label.

As in nuScenes-based planners, the command is read off the future trajectory (left/right when it ends
more than 2 m to the side) and the action is "stop" when the ego travels less than 2 m in 3 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.clients.wire import COMMANDS, NUM_WAYPOINTS, WAYPOINT_DT
from drivepi.model.world.geometry import Boxes, apply_pose, pose_matrix, wrap_angle
from drivepi.model.world.layout import RoadLayout

EGO_SIZE = (4.084, 1.85, 1.56)  # nuScenes ego (Renault Zoe) length, width, height
EGO_CENTER_AHEAD = 1.3  # the ego box centre sits this far ahead of the rear axle (the ego origin)
COMMAND_LATERAL = 2.0  # m of final sideways offset that makes a turn command
STOP_DISTANCE = 2.0  # m travelled in 3 s below which the safe action is "stop"
STOP_ACTION = 3  # index of "Stop." in prompts.ACTIONS; 0…2 follow wire.COMMANDS


def on_ego_footprint(points: np.ndarray) -> np.ndarray:
    """bool [P]: which of ``points`` [P, ≥2] (ego frame) lie over the ego car's footprint."""
    return (np.abs(points[:, 0] - EGO_CENTER_AHEAD) <= EGO_SIZE[0] / 2) & (np.abs(points[:, 1]) <= EGO_SIZE[1] / 2)


def travelled(t: np.ndarray, speed: float, accel: float) -> np.ndarray:
    """Arc length covered by time ``t`` (negative: before now) with v = max(speed + accel·t, 0)."""
    t = np.asarray(t, dtype=np.float64)
    if accel < 0:
        t = np.minimum(t, -speed / accel)  # stopped for good once v reaches 0
    elif accel > 0:
        t = np.maximum(t, -speed / accel)  # it was standing still before it set off
    return speed * t + accel * t**2 / 2


@dataclass(frozen=True)
class EgoPath:
    """Lane-following path: straight from ``start`` (map pose at arc length 0), a quarter circle of
    ``radius`` turning ``turn`` (+1 left, -1 right, 0 never) starting at arc length 0, then straight."""

    start: tuple[float, float, float]
    turn: int = 0
    radius: float = np.inf

    def local(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose (x, y, yaw) at arc lengths ``s`` in the frame of ``start``."""
        s = np.asarray(s, dtype=np.float64)
        if self.turn == 0:
            return s, np.zeros_like(s), np.zeros_like(s)
        arc = self.radius * np.pi / 2
        theta = np.clip(s, 0.0, arc) / self.radius
        beyond = np.maximum(s - arc, 0.0)
        x = np.minimum(s, 0.0) + self.radius * np.sin(theta)
        y = self.turn * (self.radius * (1 - np.cos(theta)) + beyond)
        return x, y, self.turn * theta

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Map poses (x, y, yaw) [N,3] at arc lengths ``s``."""
        x, y, yaw = self.local(s)
        xy = apply_pose(pose_matrix(*self.start), np.stack([x, y], axis=-1))  # [N,2]
        return np.column_stack([xy, wrap_angle(yaw + self.start[2])])

    def curvature(self, s: float) -> float:
        on_arc = self.turn != 0 and 0.0 <= s <= self.radius * np.pi / 2
        return self.turn / self.radius if on_arc else 0.0


@dataclass(frozen=True)
class EgoMotion:
    """The ego's manoeuvre and everything derived from it.

    Example::

        ego = plan_ego(rng, roads)
        ego.trajectory        # [6,2] cumulative ego-frame waypoints at 0.5 s … 3 s
        ego.poses_at(-0.05)   # where the ego was one LiDAR sweep ago, in the current ego frame
    """

    path: EgoPath
    arc_now: float  # arc length of the ego at t = 0
    speed: float
    accel: float
    manoeuvre: str  # "straight", "left", "right" or "stop"
    lead_gap: float | None = None  # for stops in traffic: free road ahead before a queued vehicle

    @property
    def map_from_ego(self) -> np.ndarray:
        """[3,3] pose of the ego frame (the ego at t = 0) in the map frame."""
        return pose_matrix(*self.path.poses(np.array([self.arc_now]))[0])

    def poses_at(self, times: np.ndarray | float) -> np.ndarray:
        """Ego poses (x, y, yaw) [N,3] at ``times`` (s), in the ego frame at t = 0."""
        arcs = self.arc_now + travelled(np.atleast_1d(times), self.speed, self.accel)
        poses = self.path.poses(np.concatenate([[self.arc_now], arcs]))  # [1+N,3], row 0 is now
        ego_from_map = np.linalg.inv(pose_matrix(*poses[0]))
        return np.column_stack([apply_pose(ego_from_map, poses[1:, :2]), wrap_angle(poses[1:, 2] - poses[0, 2])])

    @property
    def trajectory(self) -> np.ndarray:
        times = WAYPOINT_DT * np.arange(1, NUM_WAYPOINTS + 1)
        return self.poses_at(times)[:, :2].astype(np.float32)

    @property
    def command(self) -> str:
        lateral = float(self.trajectory[-1, 1])
        return "left" if lateral > COMMAND_LATERAL else "right" if lateral < -COMMAND_LATERAL else "straight"

    @property
    def action(self) -> int:
        """Index into ``prompts.ACTIONS``: the command's, or "Stop." for an ego that barely moves."""
        if float(np.linalg.norm(self.trajectory[-1])) < STOP_DISTANCE:
            return STOP_ACTION
        return COMMANDS.index(self.command)

    @property
    def yaw_rate(self) -> float:
        return self.speed * self.path.curvature(self.arc_now)

    @property
    def acceleration(self) -> tuple[float, float]:
        """Longitudinal and centripetal acceleration (m/s²) in the ego frame."""
        return self.accel, self.speed**2 * self.path.curvature(self.arc_now)

    def corridor(self, start: float = -0.5, end: float = 3.0, step: float = 0.25) -> Boxes:
        """Ego-frame boxes swept by the ego (with a margin) from ``start`` to ``end`` s: kept clear."""
        poses = self.poses_at(np.arange(start, end + 1e-9, step))
        length, width, height = EGO_SIZE
        centres = poses[:, :2] + EGO_CENTER_AHEAD * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
        rows = [[x, y, height / 2, length + 1.0, width + 0.8, height, yaw] for (x, y), yaw in zip(centres, poses[:, 2])]
        return Boxes.from_rows(rows, labels=np.zeros(len(rows)))


def plan_ego(rng: np.random.Generator, roads: RoadLayout) -> EgoMotion:
    """A manoeuvre that fits the road: turns only where the cross road leaves to that side."""
    options = {"straight": 0.45, "stop": 0.15}
    if roads.has_cross and roads.cross_side in (0, 1):
        options["left"] = 0.2
    if roads.has_cross and roads.cross_side in (0, -1):
        options["right"] = 0.2
    names = list(options)
    weights = np.array([options[name] for name in names])
    manoeuvre = str(rng.choice(names, p=weights / weights.sum()))
    jitter = float(rng.normal(0.0, 0.15))  # drivers do not hold the lane centre exactly
    junction_entry = roads.cross_x - roads.half_cross

    if manoeuvre == "straight":
        lane = int(rng.integers(roads.lanes_main))
        x = float(rng.uniform(junction_entry - 45, roads.cross_x + 10)) if roads.has_cross else 0.0
        path = EgoPath((x, roads.main_lane_offset(1, lane) + jitter, 0.0))
        return EgoMotion(path, 0.0, float(rng.uniform(2.5, 13.0)), float(rng.uniform(-1.0, 1.0)), manoeuvre)

    if manoeuvre == "stop":
        speed = 0.0 if rng.random() < 0.4 else float(rng.uniform(0.5, 2.0))
        distance = float(rng.uniform(max(speed**2 / 8, 0.2), 1.5))  # braking at most 4 m/s²
        accel = -(speed**2) / (2 * distance) if speed else 0.0
        lane = int(rng.integers(roads.lanes_main))
        at_junction = roads.has_cross and rng.random() < 0.6
        # At a junction the ego waits behind the stop line; elsewhere it queues behind a stopped car.
        x = junction_entry - 9.5 - float(rng.uniform(0, 6)) if at_junction else 0.0
        lead_gap = None if at_junction else distance + float(rng.uniform(1.5, 4.0))
        path = EgoPath((x, roads.main_lane_offset(1, lane) + jitter, 0.0))
        return EgoMotion(path, 0.0, speed, accel, manoeuvre, lead_gap)

    turn = 1 if manoeuvre == "left" else -1
    lane = 0 if turn > 0 else roads.lanes_main - 1  # turn from the lane nearest that side
    lane_y = roads.main_lane_offset(1, lane) + jitter
    # Target lane on the cross road: innermost for a left turn, kerbside for a right turn.
    target_x = roads.cross_lane_offset(1, 0) if turn > 0 else roads.cross_lane_offset(-1, roads.lanes_cross - 1)
    clearance = roads.half_main - turn * lane_y  # sideways distance to beyond the main road's far edge
    radius = max(clearance + 1.0, float(rng.uniform(8.0, 12.0) if turn > 0 else rng.uniform(5.5, 8.5)))
    speed = float(rng.uniform(3.0, 7.0))
    path = EgoPath((target_x - radius, lane_y, 0.0), turn, radius)
    arc_now = float(rng.uniform(-0.8 * speed * 3.0, 0.4 * radius * np.pi / 2))
    return EgoMotion(path, arc_now, speed, float(rng.uniform(-0.5, 0.8)), manoeuvre)
