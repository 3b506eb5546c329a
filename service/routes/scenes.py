"""Scenes: upload (content-addressed), status, delete, occupancy and trajectory (pictures: pictures.py)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse

from drivepi.clients.wire import (
    CLASSES,
    COMMANDS,
    FREE_LABEL,
    GRID_SHAPE,
    OCCUPANCY_FORMAT,
    RANGE_MIN,
    VOXEL_SIZE,
    Occupancy,
    Trajectory,
    decode_scene,
    encode_occupancy,
    scene_id,
)

from ..deps import DeadlineDep, EngineDep, RuntimeDep, read_msgpack_body
from ..errors import ApiError
from ..openapi import MSGPACK_BODY, msgpack_response

log = logging.getLogger("drivepi.service")
router = APIRouter(prefix="/v1/scenes", tags=["scenes"])

MAX_JSON_VOXELS = 50_000  # JSON occupancy is for small sparse results; msgpack for everything else


def scene_status(engine, sid: str) -> dict:
    entry = engine.entry(sid)
    return {
        "scene_id": sid,
        "status": "ready" if entry.prefix is not None else "pending",
        "num_points": entry.num_points,
        "num_cameras": entry.num_cameras,
        "cameras": [name for name, _ in entry.images],
        "prefix_tokens": entry.prefix.length if entry.prefix is not None else None,
        "has_occupancy": entry.occupancy is not None,
        "bytes": entry.nbytes,
        "created": entry.created,
    }


async def register_scene(body: bytes, runtime, engine) -> tuple[str, bool]:
    """Decode, validate and preprocess a scene off the event loop; returns (id, newly added).

    Clients uploading the same body at once share one decode (one gets 201, the others 200).
    """
    sid = scene_id(body)
    if sid in engine.cache:
        return sid, False
    pending = runtime.registering.get(sid)
    if pending is not None:
        await asyncio.shield(pending)
        return sid, False
    # Decoding and preprocessing run in the thread pool, outside the engine's queues: bound them here,
    # or a flood of uploads keeps every core busy while answers wait.
    limit = runtime.settings.max_concurrent_uploads
    if len(runtime.registering) >= limit:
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


async def store_scene(body: bytes, runtime, engine) -> tuple[str, bool]:
    """Register a scene body like an upload; a new scene's prefix is computed right away in the background,
    so the first question finds it cached."""
    sid, created = await register_scene(body, runtime, engine)
    if created:
        task = asyncio.create_task(engine.prefix(sid))
        task.add_done_callback(lambda t: t.cancelled() or t.exception())
    return sid, created


async def _add_scene(sid: str, body: bytes, runtime, engine) -> bool:
    started = time.perf_counter()
    scene = await asyncio.to_thread(decode_scene, body, runtime.settings.scene_limits())
    created = await asyncio.to_thread(engine.add_scene, sid, scene)
    runtime.metrics.preprocess.observe(time.perf_counter() - started)
    return created


@router.post("", status_code=201, openapi_extra=MSGPACK_BODY,
             responses={200: {"description": "already known (uploads are idempotent)"}})
async def upload_scene(request: Request, runtime: RuntimeDep, engine: EngineDep) -> JSONResponse:
    """Upload a `drivepi.scene/1` msgpack body; its id is the SHA-256 of the body."""
    body = await read_msgpack_body(request, runtime.settings.max_body_bytes)
    sid, created = await store_scene(body, runtime, engine)
    return JSONResponse(scene_status(engine, sid), status_code=201 if created else 200,
                        headers={"Location": f"/v1/scenes/{sid}"})


@router.get("/{sid}")
async def get_scene(sid: str, engine: EngineDep) -> dict:
    return scene_status(engine, sid)


@router.delete("/{sid}", status_code=204)
async def delete_scene(sid: str, engine: EngineDep) -> Response:
    if not engine.cache.delete(sid):
        raise ApiError(404, "scene_not_found", f"scene {sid} is not cached here")
    return Response(status_code=204)


def occupancy_json(occupancy: Occupancy, include_flow: bool) -> dict:
    indices = occupancy.occupied_indices()
    if len(indices) > MAX_JSON_VOXELS:
        raise ApiError(406, "too_large_for_json", f"{len(indices)} occupied voxels; JSON is limited to "
                       f"{MAX_JSON_VOXELS}, ask for application/msgpack")
    body = {
        "format": OCCUPANCY_FORMAT, "scene_id": occupancy.scene_id,
        "grid": {"shape": list(GRID_SHAPE), "voxel_size": VOXEL_SIZE, "range_min": list(RANGE_MIN), "frame": "ego"},
        "classes": list(CLASSES), "free_label": FREE_LABEL, "encoding": "sparse",
        "indices": indices.tolist(), "labels": occupancy.labels[tuple(indices.T)].tolist(),
    }
    if include_flow and occupancy.flow is not None:
        body["flow"] = np.round(occupancy.flow[tuple(indices.T)].astype(float), 3).tolist()
    return body


@router.get("/{sid}/occupancy", responses=msgpack_response("`drivepi.occupancy/1` voxel arrays"))
async def get_occupancy(
    sid: str, request: Request, engine: EngineDep, deadline: DeadlineDep,
    encoding: Annotated[Literal["sparse", "dense"], Query(description="dense grid or non-free voxels only")] = "sparse",
    flow: Annotated[bool, Query(description="include per-voxel (vx, vy)")] = True,
) -> Response:
    started = time.perf_counter()
    labels, flow_grid = await engine.occupancy(sid, deadline)
    request.state.inference_s = time.perf_counter() - started
    occupancy = Occupancy(labels=labels, flow=flow_grid, scene_id=sid)
    if "application/json" in request.headers.get("accept", "") and encoding == "sparse":
        return JSONResponse(occupancy_json(occupancy, flow))
    payload = await asyncio.to_thread(encode_occupancy, occupancy, encoding, flow)
    return Response(payload, media_type="application/msgpack")


@router.get("/{sid}/trajectory")
async def get_trajectory(
    sid: str, request: Request, engine: EngineDep, deadline: DeadlineDep,
    samples: Annotated[int, Query(ge=1, le=64, description="trajectory samples to draw")] = 1,
    seed: Annotated[int, Query(ge=0, lt=2**63, description="seed of the samples: 0, the default, is the plan "
                                                           "bev.png draws; another seed gives alternatives")] = 0,
) -> dict:
    started = time.perf_counter()
    waypoints = await engine.trajectory(sid, samples, seed, deadline)
    request.state.inference_s = time.perf_counter() - started
    trajectory = Trajectory(waypoints=waypoints[0], command=scene_command(engine, sid),
                            samples=waypoints if samples > 1 else None)
    return trajectory.to_json()


def scene_command(engine, sid: str) -> str | None:
    """The navigation command the scene was uploaded with (None when it had no ego status)."""
    command_index = int(engine.entry(sid).batch.command[0])
    return COMMANDS[command_index] if command_index < len(COMMANDS) else None
