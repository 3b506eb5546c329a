"""Configuration of the synthetic world: sensors, scene content and hooks to place chosen agents.

Frozen dataclasses checked in ``__post_init__``; nobody edits a config they were handed, so a variant is
made with :func:`dataclasses.replace`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivepi.clients.wire import CLASSES, MOVABLE_CLASSES

LAYOUTS = ("straight", "intersection", "t_junction")


@dataclass(frozen=True)
class LidarConfig:
    """A spinning 32-beam LiDAR like nuScenes' HDL-32E on LIDAR_TOP.

    The newest sweep has ``num_azimuth`` columns (1084 as in nuScenes); the older sweeps are cast with
    ``num_azimuth_old`` columns, which keeps the default frame near 110k points instead of 350k.

    Example::

        LidarConfig(num_sweeps=1)              # a single sweep, no motion history
    """

    num_beams: int = 32
    min_elevation_deg: float = -30.67
    max_elevation_deg: float = 10.67
    num_azimuth: int = 1084
    num_azimuth_old: int = 360
    num_sweeps: int = 10
    sweep_interval: float = 0.05
    max_range: float = 70.0
    origin: tuple[float, float, float] = (0.94, 0.0, 1.84)
    range_noise: float = 0.02
    dropout: float = 0.03

    def __post_init__(self) -> None:
        if self.num_beams < 1 or self.num_azimuth < 8 or self.num_azimuth_old < 8:
            raise ValueError("num_beams must be ≥ 1 and num_azimuth, num_azimuth_old ≥ 8")
        if not self.min_elevation_deg < self.max_elevation_deg:
            raise ValueError("min_elevation_deg must be below max_elevation_deg")
        if self.num_sweeps < 1 or self.sweep_interval <= 0:
            raise ValueError("num_sweeps must be ≥ 1 and sweep_interval > 0 s")
        if self.max_range <= 1 or not 0 <= self.dropout < 1 or self.range_noise < 0:
            raise ValueError("max_range must exceed 1 m, dropout lie in [0, 1) and range_noise be ≥ 0")


@dataclass(frozen=True)
class CameraConfig:
    """Six surround cameras with nuScenes intrinsics scaled to ``width`` × ``height`` pixels.

    Example::

        CameraConfig(width=704, height=384)    # twice the default resolution
    """

    width: int = 352
    height: int = 192
    jpeg_quality: int = 90
    far: float = 120.0

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError("camera width and height must lie in 16…4096 pixels")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must lie in 1…100")


@dataclass(frozen=True)
class AgentSpec:
    """An agent to place at t = 0 in the ego frame, whatever else the scene holds (tests, demos).

    ``speed`` is along ``yaw``; ``size`` (length, width, height) defaults to the class's mean size.

    Example::

        AgentSpec("car", x=10.0, y=0.0)        # a parked car 10 m ahead of the ego
    """

    label: str
    x: float
    y: float
    yaw: float = 0.0
    speed: float = 0.0
    size: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.label not in MOVABLE_CLASSES:
            raise ValueError(f"AgentSpec.label must be a movable class {list(MOVABLE_CLASSES)}, got {self.label!r}")
        if self.size is not None and (len(self.size) != 3 or min(self.size) <= 0):
            raise ValueError("AgentSpec.size must be three positive lengths (length, width, height)")


@dataclass(frozen=True)
class WorldConfig:
    """What one generated scene holds and how it is sensed.

    Example::

        scene, truth = generate_scene(7, WorldConfig(layouts=("intersection",), num_agents=(10, 20)))
    """

    lidar: LidarConfig = field(default_factory=LidarConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    layouts: tuple[str, ...] = LAYOUTS
    num_agents: tuple[int, int] = (30, 50)
    every_class: bool = True
    extra_agents: tuple[AgentSpec, ...] = ()
    with_lidar: bool = True
    with_cameras: bool = True

    def __post_init__(self) -> None:
        if not self.layouts or any(layout not in LAYOUTS for layout in self.layouts):
            raise ValueError(f"layouts must be a non-empty subset of {list(LAYOUTS)}, got {list(self.layouts)}")
        low, high = self.num_agents
        if not 0 <= low <= high <= 500:
            raise ValueError("num_agents must be a (low, high) pair with 0 ≤ low ≤ high ≤ 500")
        if self.every_class and high < len(MOVABLE_CLASSES):
            raise ValueError(f"every_class needs num_agents high ≥ {len(MOVABLE_CLASSES)}")
        if not (self.with_lidar or self.with_cameras):
            raise ValueError("a scene needs LiDAR or cameras (with_lidar or with_cameras)")


# Class indices by name, so that world code reads ``LABEL["car"]`` rather than magic numbers.
LABEL = {name: index for index, name in enumerate(CLASSES)}
