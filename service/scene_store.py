"""Scenes as the routes store and describe them: decode and register an uploaded body (bounded, shared
between uploaders of the same bytes), a scene's status, and what the cache holds about it.

Example::

    sid, created = await store_scene(body, runtime, engine)
    status = scene_status(engine, sid)
"""

from __future__ import annotations

import asyncio
import logging
import time

from drivepi.clients.wire import COMMANDS, WireError, decode_scene, scene_id

from .engine import Engine, EngineError
from .errors import ApiError
from .runtime import Runtime

log = logging.getLogger("drivepi.service")


def scene_status(engine: Engine, sid: str) -> dict:
    entry = engine.entry(sid)
    return {
        "scene_id": sid,
        "status": "ready" if entry.prefix_tokens is not None else "pending",
        "num_points": entry.num_points,
        "num_cameras": entry.num_cameras,
        "cameras": [name for name, _ in entry.images],
        "prefix_tokens": entry.prefix_tokens,
        "has_occupancy": entry.has_occupancy,
        "bytes": entry.nbytes,
        "created": entry.created,
    }


def scene_command(engine: Engine, sid: str) -> str | None:
    """The driving command the scene was uploaded with (None if it had none)."""
    index = engine.entry(sid).command
    return COMMANDS[index] if 0 <= index < len(COMMANDS) else None


async def register_scene(body: bytes, runtime: Runtime, engine: Engine) -> tuple[str, bool]:
    """Decode, validate and preprocess a scene off the event loop; returns (id, newly added).

    Clients uploading the same body at once share one decode (one gets 201, the others 200).
    """
    sid = scene_id(body)
    if engine.has_scene(sid):
        return sid, False
    pending = runtime.registering.get(sid)
    if pending is not None:
        await asyncio.shield(pending)
        return sid, False
    # Decoding and preprocessing run in the thread pool, outside the engine's queues: bound them here,
    # or a flood of uploads keeps every core busy while answers wait.
    limit = runtime.settings.max_concurrent_uploads
    if len(runtime.registering) >= limit:
        runtime.metrics.on_rejection("uploads_busy")
        raise ApiError(429, "overloaded", f"{limit} scene uploads are being decoded; retry in a second",
                       {"Retry-After": "1"})
    task = runtime.registering[sid] = asyncio.ensure_future(_add_scene(sid, body, runtime, engine))

    def forget(done: asyncio.Future) -> None:
        runtime.registering.pop(sid, None)
        if not done.cancelled():
            done.exception()  # retrieved, so a failure whose uploader left is not logged as "never retrieved"

    task.add_done_callback(forget)
    # Shielded: the uploader going away must not cancel a decode that others are waiting for.
    return sid, await asyncio.shield(task)


async def store_scene(body: bytes, runtime: Runtime, engine: Engine) -> tuple[str, bool]:
    """Register a scene body like an upload; a new scene's prefix is computed right away in the background,
    so the first question finds it cached."""
    sid, created = await register_scene(body, runtime, engine)
    if created:
        task = asyncio.create_task(engine.prefix(sid))
        task.add_done_callback(lambda t: t.cancelled() or t.exception())
    return sid, created


async def _add_scene(sid: str, body: bytes, runtime: Runtime, engine: Engine) -> bool:
    started = time.perf_counter()
    scene = await asyncio.to_thread(decode_scene, body, runtime.settings.scene_limits())
    try:
        created = await asyncio.to_thread(engine.add_scene, sid, scene)
    except (WireError, EngineError):
        raise
    except Exception as exc:
        # Preprocessing decodes the camera images (PIL), whose failures on damaged containers come as more
        # types than it maps to WireError (a damaged PNG chunk raises SyntaxError). The scene's other fields
        # are valid by now, so the images are what failed: the client's input.
        if not scene.cameras:
            raise
        log.warning("scene %s: preprocessing failed on its images: %s: %s", sid[:12], type(exc).__name__, exc)
        raise WireError("cameras", f"an image could not be decoded ({type(exc).__name__})") from exc
    runtime.metrics.preprocess.observe(time.perf_counter() - started)
    return created
