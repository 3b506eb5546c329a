"""Helpers of the engine's tests (tests/service/test_engine_*.py)."""

from __future__ import annotations

import asyncio
import time

from drivepi.clients.wire import Scene

QUESTIONS = (
    "What is the safe action of the ego car?",
    "Is the position <OCC>(83, 99, 5)</OCC> occupied?",
    "Describe the driving scene.",
    "Predict the future 6-frame trajectory of the ego car in the last.",
)


def run(coroutine, timeout: float = 60.0):
    """Run one test coroutine on a fresh event loop; a hang fails the test instead of stalling the suite."""
    return asyncio.run(asyncio.wait_for(coroutine, timeout))


def add_scenes(engine, scenes: dict[str, Scene]) -> None:
    for scene_id, scene in scenes.items():
        engine.add_scene(scene_id, scene)


async def settle(engine, timeout: float = 10.0):
    """Wait until nothing is queued, running or in flight (a cancel is noticed at the worker's next step; a
    caption's speculative occupancy run may still be on the background lane)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        stats = engine.stats()
        if stats.running == 0 and not any(stats.queue_depths.values()) and not engine._inflight:
            return stats
        await asyncio.sleep(0.01)
    raise AssertionError(f"the engine did not settle: {engine.stats()}")


async def eventually(condition, timeout: float = 10.0) -> None:
    """Wait for ``condition()``: the worker reports some events just after resolving a request."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition never held"
        await asyncio.sleep(0.005)


async def wait_running(engine, count: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while engine.stats().running < count:
        assert time.monotonic() < deadline, f"{count} sequences never ran together: {engine.stats()}"
        await asyncio.sleep(0.005)
