"""Builds one world from a seed: roads → ego manoeuvre → static structure → traffic, then moves it all
into the ego frame at t = 0, which is the frame every sensor and every label uses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepi.model.world.agents import place_agents
from drivepi.model.world.config import WorldConfig
from drivepi.model.world.ego import EgoMotion, plan_ego
from drivepi.model.world.geometry import Boxes
from drivepi.model.world.layout import Ground, RoadLayout, build_roads
from drivepi.model.world.placement import BoxPlacer
from drivepi.model.world.static import build_static


@dataclass(frozen=True)
class World:
    """Everything in one scene, in the ego frame at t = 0 (x forward, y left, z up).

    ``boxes`` holds the static boxes first and the agents from ``num_static`` on; agents move at
    constant velocity, so :meth:`boxes_at` gives the scene at any LiDAR sweep time.

    Example::

        world = build_world(np.random.default_rng(3), WorldConfig())
        world.agents.labels            # OpenOcc class of each agent
        world.boxes_at(-0.45)          # where everything was nine sweeps ago
    """

    roads: RoadLayout
    ego: EgoMotion
    ground: Ground
    boxes: Boxes
    num_static: int
    sun: np.ndarray  # [3] unit vector towards the sun, ego frame

    @property
    def agents(self) -> Boxes:
        return self.boxes.select(slice(self.num_static, None))

    def boxes_at(self, t: float) -> Boxes:
        return self.boxes if t == 0 else self.boxes.at_time(t)


def build_world(rng: np.random.Generator, config: WorldConfig) -> World:
    """Sample a complete world; the same generator state always gives the same world."""
    kind = str(rng.choice(list(config.layouts)))
    roads = build_roads(rng, kind)
    ego = plan_ego(rng, roads)
    map_from_ego = ego.map_from_ego
    corridor = ego.corridor().transformed(map_from_ego)
    placer = BoxPlacer(keep_clear=corridor)
    zones = build_static(rng, roads, placer, map_from_ego[:2, 2])
    num_static = len(placer)
    place_agents(rng, roads, ego, placer, zones, config)
    boxes = placer.boxes().transformed(np.linalg.inv(map_from_ego))
    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(np.deg2rad(25), np.deg2rad(65))
    sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    return World(roads, ego, Ground(roads, map_from_ego), boxes, num_static, sun)
