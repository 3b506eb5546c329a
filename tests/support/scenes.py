"""Scenes to send a server: small LiDAR-only ones built with numpy, and the real nuScenes keyframe."""

from __future__ import annotations

import os
from pathlib import Path

import httpx
import numpy as np

from drivepi.clients.nuscenes import scene_from_frame
from drivepi.clients.wire import Ego, Scene, encode_scene

MSGPACK = {"content-type": "application/msgpack"}
# The project's real nuScenes keyframe: shared/ sits beside the checkout (DRIVEPI_NUSCENES_SAMPLE overrides).
NUSCENES_SAMPLE = Path(os.environ.get("DRIVEPI_NUSCENES_SAMPLE")
                       or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "nuscenes-sample")


def lidar_scene(seed: int, num_points: int = 2_000) -> Scene:
    """A LiDAR-only scene, small enough for a server with a tight body limit (20 bytes a point)."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([
        rng.uniform(-40, 40, (num_points, 2)), rng.normal(0.0, 1.0, num_points),
        rng.uniform(0, 1, num_points), rng.choice(np.arange(10) * 0.05, num_points),
    ]).astype(np.float32)  # (P, 5): x, y, z, intensity, time lag
    return Scene(lidar_points=points, ego=Ego((5.0, 0.0), (0.0, 0.0), 0.0, "straight"), timestamp=float(seed))


def nuscenes_scene(folder: Path = NUSCENES_SAMPLE) -> Scene | None:
    """The real nuScenes keyframe through the client's adapter: LiDAR in the ego frame, six JPEGs."""
    if not (folder / "frame.json").exists():
        return None
    return scene_from_frame(folder, ego=Ego((5.0, 0.0), (0.0, 0.0), 0.0, "straight"))


def upload(client: httpx.Client, scene: Scene | bytes) -> str:
    body = scene if isinstance(scene, bytes) else encode_scene(scene)
    response = client.post("/v1/scenes", content=body, headers=MSGPACK)
    assert response.status_code in (200, 201), response.text
    return response.json()["scene_id"]
