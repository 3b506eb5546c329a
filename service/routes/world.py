"""Synthetic scenes from the built-in driving world, stored exactly as an upload of their msgpack body."""

from __future__ import annotations

import asyncio
import threading

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from drivepi.clients.wire import encode_scene
from drivepi.model.world import generate_scene

from ..deps import EngineDep, RuntimeDep
from ..errors import ApiError
from ..scene_store import scene_status, store_scene

router = APIRouter(prefix="/v1/world", tags=["world"])


class WorldSceneRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    seed: int = Field(ge=0, lt=2**63, description="the same seed always gives the same scene (and so the same id)")


def generated_body(seed: int, slot: threading.Semaphore) -> bytes:
    """The scene's msgpack body; releases ``slot`` when done (even if the requester left meanwhile)."""
    try:
        scene, _truth = generate_scene(seed)
        return encode_scene(scene)
    finally:
        slot.release()


@router.post("/scenes", status_code=201, responses={200: {"description": "already known (the seed was generated before)"}})
async def generate_world_scene(body: WorldSceneRequest, runtime: RuntimeDep, engine: EngineDep) -> JSONResponse:
    """Generate a synthetic frame (six cameras, multi-sweep LiDAR, ego status) from a seed and store it."""
    # One at a time: a scene costs ~0.5 s of a CPU core, and more at once would starve the engine.
    if not runtime.world_slot.acquire(blocking=False):
        runtime.metrics.on_rejection("world_busy")
        raise ApiError(429, "overloaded", "another world scene is being generated; retry in a second",
                       {"Retry-After": "1"})
    scene_body = await asyncio.to_thread(generated_body, body.seed, runtime.world_slot)
    sid, created = await store_scene(scene_body, runtime, engine)
    return JSONResponse({**scene_status(engine, sid), "seed": body.seed}, status_code=201 if created else 200,
                        headers={"Location": f"/v1/scenes/{sid}"})
