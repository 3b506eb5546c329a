"""Reliability fixtures: engines that are always stopped, and an in-process app whose runtime a test can
break. Real server processes come from tests/service/conftest_server.py (put on the path here).

Modules that start servers mark themselves ``reliability`` (deselected by default: ``make
test-reliability`` runs them); the wire fuzzing and the source scans are quick and stay in the default run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from drivepi.service.app import create_app
from drivepi.service.engine import Engine, EngineConfig
from drivepi.service.runtime import READY, Runtime
from drivepi.service.settings import Settings

# The server helpers live with the HTTP tests; they are a module, not a conftest, so put them on the path.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "service"))


@pytest.fixture
def app_runtime(model):
    """``(app, runtime)``: an in-process app over a runtime holding the shared tiny model and an engine of
    its own, marked ready as the lifespan would, so a test can break or hold the engine underneath it."""
    settings = Settings(warmup=False, max_batch_wait_ms=0)
    runtime = Runtime(settings)
    runtime.model = model
    runtime.engine = Engine(model, EngineConfig(max_batch_wait_ms=0), observer=runtime.metrics)
    runtime.engine.start()
    runtime.phase = READY
    yield create_app(settings, runtime), runtime
    runtime.engine.stop()


