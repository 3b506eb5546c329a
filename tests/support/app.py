"""The app in process, over a runtime that holds an already loaded model: no server process, no lifespan."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import httpx


@contextmanager
def ready_app(model, **settings) -> Iterator[tuple[object, object]]:
    """``(app, runtime)``: the app over a runtime holding ``model`` and an engine of its own, marked ready as
    the lifespan would; the engine is stopped at the end. ``settings`` are Settings fields."""
    from drivepi.service.app import create_app
    from drivepi.service.engine import Engine, EngineConfig
    from drivepi.service.runtime import READY, Runtime
    from drivepi.service.settings import Settings

    config = Settings(**{"warmup": False, "max_batch_wait_ms": 0, **settings})
    runtime = Runtime(config)
    runtime.model = model
    runtime.engine = Engine(model, EngineConfig(max_batch_wait_ms=0), observer=runtime.metrics)
    runtime.engine.start()
    runtime.phase = READY
    try:
        yield create_app(config, runtime), runtime
    finally:
        runtime.engine.stop()


def asgi_client(app) -> httpx.AsyncClient:
    """An httpx client calling the app in process."""
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test", timeout=60)
