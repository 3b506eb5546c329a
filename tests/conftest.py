"""Shared fixtures: the tiny default model (loaded once) and hand-built synthetic scenes.

Scenes are built here with numpy and PIL (not the world generator) so that model tests depend on
nothing but the model: a ground plane, a few boxes with motion smeared over the sweeps, and six
surround cameras with nuScenes-like intrinsics and camera→ego transforms.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable

import numpy as np
import pytest

from drivepi.clients.wire import CAMERA_NAMES, Camera, Ego, Scene

# nuScenes CAM_FRONT intrinsics at 1600×900, scaled to the small images the tests send.
_NUSCENES_K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
_NUSCENES_SIZE = (1600, 900)
IMAGE_SIZE = (320, 180)  # (width, height) of the JPEGs in test scenes
# Camera yaw (degrees, ego frame, left positive) and mounting position, roughly as on the nuScenes car.
_RIG = {
    "CAM_FRONT": (0.0, (1.70, 0.00, 1.51)),
    "CAM_FRONT_RIGHT": (-55.0, (1.55, -0.49, 1.50)),
    "CAM_FRONT_LEFT": (55.0, (1.52, 0.49, 1.51)),
    "CAM_BACK": (180.0, (0.03, 0.00, 1.58)),
    "CAM_BACK_LEFT": (110.0, (1.04, 0.48, 1.56)),
    "CAM_BACK_RIGHT": (-110.0, (1.03, -0.48, 1.57)),
}
# Camera axes (x right, y down, z forward) in ego axes (x forward, y left, z up): the columns.
_CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def intrinsics(width: int = IMAGE_SIZE[0], height: int = IMAGE_SIZE[1]) -> np.ndarray:
    k = _NUSCENES_K.copy()
    k[0] *= width / _NUSCENES_SIZE[0]
    k[1] *= height / _NUSCENES_SIZE[1]
    return k


def cam_to_ego(yaw_deg: float, position: tuple[float, float, float]) -> np.ndarray:
    yaw = math.radians(yaw_deg)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    transform = np.eye(4)
    transform[:3, :3] = rz @ _CAM_AXES
    transform[:3, 3] = position
    return transform


def jpeg(rng: np.random.Generator, width: int = IMAGE_SIZE[0], height: int = IMAGE_SIZE[1]) -> bytes:
    """A smooth random picture (sky over road), JPEG-encoded."""
    from PIL import Image

    rows = np.linspace(0.0, 1.0, height)[:, None, None]
    base = np.where(rows < 0.45, [120, 160, 220], [90, 90, 95]).astype(np.float64)  # (H, 1, 3)
    noise = rng.normal(0.0, 25.0, (height // 10 + 1, width // 10 + 1, 3)).repeat(10, 0).repeat(10, 1)
    pixels = np.clip(base + noise[:height, :width], 0, 255).astype(np.uint8)  # (H, W, 3)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="JPEG", quality=85)
    return buffer.getvalue()


def lidar_points(rng: np.random.Generator, num_ground: int = 12_000, num_boxes: int = 6) -> np.ndarray:
    """[P, 5] float32: x, y, z (ego frame), intensity, time lag in 0…0.45 s over ten sweeps."""
    sweeps = np.arange(10) * 0.05
    ground = np.column_stack([
        rng.uniform(-45, 45, num_ground), rng.uniform(-45, 45, num_ground), rng.normal(0.0, 0.03, num_ground),
        rng.uniform(0, 1, num_ground), rng.choice(sweeps, num_ground),
    ])
    boxes = []
    for _ in range(num_boxes):
        centre = rng.uniform(-30, 30, 2)
        velocity = rng.uniform(-8, 8, 2)
        n = 600
        lag = rng.choice(sweeps, n)
        xy = centre + rng.uniform(-2.0, 2.0, (n, 2)) - velocity * lag[:, None]  # older sweeps lag behind
        boxes.append(np.column_stack([xy, rng.uniform(0.0, 1.8, n), rng.uniform(0, 1, n), lag]))
    return np.concatenate([ground, *boxes]).astype(np.float32)


def make_scene(seed: int, lidar: bool = True, cameras: int = 6, ego: bool = True) -> Scene:
    """A synthetic scene; ``cameras`` surround cameras (0 for LiDAR only), ``lidar=False`` for cameras only."""
    rng = np.random.default_rng(seed)
    rig = [
        Camera(name, jpeg(rng), intrinsics(), cam_to_ego(*_RIG[name]))
        for name in CAMERA_NAMES[:cameras]
    ]
    status = None
    if ego:
        command = ("straight", "left", "right")[seed % 3]
        status = Ego(velocity=(float(rng.uniform(2, 12)), 0.1), acceleration=(0.3, 0.0), yaw_rate=0.01, command=command)
    return Scene(lidar_points=lidar_points(rng) if lidar else None, cameras=rig, ego=status, timestamp=float(seed))


@pytest.fixture(scope="session")
def scene_factory() -> Callable[..., Scene]:
    return make_scene


@pytest.fixture(scope="session")
def scenes() -> list[Scene]:
    """Three full scenes (LiDAR + six cameras + ego status), all different."""
    return [make_scene(seed) for seed in (1, 2, 3)]


@pytest.fixture(scope="session")
def model():
    """The embedded default model (tiny preset), fp32 on the CPU. Tests must not modify it."""
    from drivepi.model import load_default

    return load_default()


@pytest.fixture(scope="session")
def prefix(model, scenes):
    """The prefix state of ``scenes[0]`` alone."""
    from drivepi.model.preprocess import preprocess

    return model.encode(preprocess(scenes[:1], model.config))


@pytest.fixture
def make_engine(model):
    """``make_engine(config=None, observer=None)``: a started Engine on the tiny model, stopped when the test ends."""
    from drivepi.service.engine import Engine, EngineConfig

    engines = []

    def make(config=None, observer=None):
        engine = Engine(model, config or EngineConfig(), observer=observer)
        engine.start()
        engines.append(engine)
        return engine

    yield make
    for engine in engines:
        engine.stop()
