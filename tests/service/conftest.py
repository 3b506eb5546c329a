"""Engine fixtures: LiDAR-only scenes built with numpy (quick to encode), their reference prefixes and
answers, a recording observer, and engines that are always stopped at the end of a test.

The ``model`` fixture (the tiny default model on the CPU) comes from ``tests/conftest.py``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from drivepi.clients.wire import Ego, Scene
from drivepi.service.engine import EngineObserver


def lidar_scene(seed: int, num_points: int = 6_000) -> Scene:
    """A LiDAR-only scene: points [P, 5] (x, y, z, intensity, time lag in 0…0.45 s) and an ego status."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([
        rng.uniform(-45, 45, (num_points, 2)), rng.normal(0.0, 1.0, num_points),
        rng.uniform(0, 1, num_points), rng.choice(np.arange(10) * 0.05, num_points),
    ]).astype(np.float32)  # (P, 5)
    command = ("straight", "left", "right")[seed % 3]
    return Scene(lidar_points=points, ego=Ego((float(seed % 7) + 2.0, 0.0), (0.2, 0.0), 0.01, command))


class RecordingObserver(EngineObserver):
    """An observer that keeps every event, for tests to assert on."""

    def __init__(self) -> None:
        self.queue_times: dict[str, list[float]] = defaultdict(list)
        self.batches: dict[str, list[int]] = defaultdict(list)
        self.batch_seconds: dict[str, list[float]] = defaultdict(list)
        self.first_tokens: list[float] = []
        self.inter_tokens: list[float] = []
        self.tokens: list[int] = []
        self.rejections: list[str] = []
        self.cancels: list[str] = []
        self.cache_events: list[str] = []

    def on_queue_time(self, kind: str, seconds: float) -> None:
        self.queue_times[kind].append(seconds)

    def on_batch(self, kind: str, size: int, seconds: float) -> None:
        self.batches[kind].append(size)
        self.batch_seconds[kind].append(seconds)

    def on_first_token(self, seconds: float) -> None:
        self.first_tokens.append(seconds)

    def on_inter_token(self, seconds: float) -> None:
        self.inter_tokens.append(seconds)

    def on_tokens(self, count: int) -> None:
        self.tokens.append(count)

    def on_rejection(self, reason: str) -> None:
        self.rejections.append(reason)

    def on_cancel(self, kind: str) -> None:
        self.cancels.append(kind)

    def on_cache(self, event: str) -> None:
        self.cache_events.append(event)


@pytest.fixture(scope="session")
def observer_class() -> type[RecordingObserver]:
    return RecordingObserver


@pytest.fixture(scope="session")
def scene_builder() -> Callable[..., Scene]:
    """``scene_builder(seed, num_points=6000)``: a fresh LiDAR-only scene."""
    return lidar_scene


@pytest.fixture(scope="session")
def engine_scenes() -> dict[str, Scene]:
    """Four distinct LiDAR-only scenes by id."""
    return {f"scene-{seed}": lidar_scene(seed) for seed in range(4)}


@pytest.fixture(scope="session")
def reference_prefixes(model, engine_scenes):
    """Each scene's prefix state from a single-scene ``model.encode`` (the reference path)."""
    from drivepi.model.preprocess import preprocess

    return {scene_id: model.encode(preprocess([scene], model.config)) for scene_id, scene in engine_scenes.items()}


@pytest.fixture(scope="session")
def reference_answer(model, reference_prefixes) -> Callable[..., Any]:
    """``reference_answer(scene_id, question, params)``: ``model.generate``'s result, memoised."""
    memo: dict[tuple, Any] = {}

    def answer(scene_id: str, question: str, params):
        key = (scene_id, question, params)
        if key not in memo:
            memo[key] = model.generate(reference_prefixes[scene_id], question, params)
        return memo[key]

    return answer
