"""Scenes: upload (content-addressed), status, delete, occupancy, agents and trajectory (pictures: pictures.py)."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse

from drivepi.clients.wire import (
    CLASSES,
    FREE_LABEL,
    GRID_SHAPE,
    MOVABLE_CLASSES,
    OCCUPANCY_FORMAT,
    RANGE_MIN,
    VOXEL_SIZE,
    Occupancy,
    Trajectory,
    encode_occupancy,
)

from ..deps import DeadlineDep, EngineDep, MsgpackBody, RuntimeDep
from ..errors import ApiError
from ..openapi import MSGPACK_BODY, msgpack_response
from ..scene_store import scene_command, scene_status, store_scene

router = APIRouter(prefix="/v1/scenes", tags=["scenes"])

MAX_JSON_VOXELS = 50_000  # JSON occupancy is for small sparse results; msgpack for everything else


@router.post("", status_code=201, openapi_extra=MSGPACK_BODY,
             responses={200: {"description": "already known (uploads are idempotent)"}})
async def upload_scene(runtime: RuntimeDep, engine: EngineDep, body: MsgpackBody) -> JSONResponse:
    """Upload a `drivepi.scene/1` msgpack body; its id is the SHA-256 of the body."""
    sid, created = await store_scene(body, runtime, engine)
    return JSONResponse(scene_status(engine, sid), status_code=201 if created else 200,
                        headers={"Location": f"/v1/scenes/{sid}"})


@router.get("/{sid}")
async def get_scene(sid: str, engine: EngineDep) -> dict:
    return scene_status(engine, sid)


@router.delete("/{sid}", status_code=204)
async def delete_scene(sid: str, engine: EngineDep) -> Response:
    if not await engine.delete_scene(sid):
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


AGENTS_FORMAT = "drivepi.agents/1"


@router.get("/{sid}/agents")
async def get_agents(
    sid: str, request: Request, runtime: RuntimeDep, engine: EngineDep, deadline: DeadlineDep,
    min_score: Annotated[float | None, Query(ge=0.0, le=1.0, description="the weakest agent score returned; "
                                             "default: the score from which a caption names an agent")] = None,
) -> dict:
    """The object head's agents (boxes in the ego frame, strongest first) and the counts per class a caption states:
    what a caption's "Nearby" and "In the grid" are written from, as structured data."""
    card = (runtime.card or {}).get("objects")
    if card is None:
        raise ApiError(404, "no_object_head", "the served model has no object head: it finds no agents one by one")
    floor = card["velocity_from"]
    score = card["named_from"] if min_score is None else min_score
    if score is None:
        score = floor if floor is not None else 0.0
    if floor is not None and score < floor:
        raise ApiError(422, "invalid_parameter", f"min_score: {score} is below {floor}, the weakest score whose boxes "
                       "carry a velocity")
    started = time.perf_counter()
    agents, counts = await engine.agents(sid, deadline)
    request.state.inference_s = time.perf_counter() - started
    return agents_json(sid, agents, counts, score, with_velocity=floor is not None)


def agents_json(sid: str, agents: np.ndarray, counts: np.ndarray | None, min_score: float, with_velocity: bool) -> dict:
    """The agents route's body: ``agents`` [K, 11] (``heads.AGENT_FIELDS``) scoring ``min_score`` or more."""
    rows = agents[agents[:, 3] >= min_score]
    return {
        "format": AGENTS_FORMAT, "scene_id": sid, "frame": "ego", "min_score": min_score,
        # Unrounded, so a client computes the distances and counts a caption states exactly as it does.
        "agents": [{"label": MOVABLE_CLASSES[int(row[2])], "score": float(row[3]),
                    "center": [float(v) for v in (row[0], row[1], row[4])], "size": [float(v) for v in row[5:8]],
                    "yaw": float(row[8]), "velocity": [float(v) for v in row[9:11]] if with_velocity else None}
                   for row in rows],
        # What "In the grid: …" rounds: the expected agents per class the LiDAR sees (None without calibration).
        "counts": None if counts is None else {name: float(c) for name, c in zip(MOVABLE_CLASSES, counts)},
    }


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

