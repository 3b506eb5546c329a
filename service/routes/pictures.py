"""Pictures of a stored scene: a bird's-eye view of its predicted occupancy (PNG) and its camera images."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from drivepi.clients.wire import shown
from drivepi.model.world.render import DEFAULT_Z_MIN, Z_MAX, Z_MIN, bev_picture, encode_png, height_levels

from ..deps import DeadlineDep, EngineDep
from ..errors import ApiError
from ..openapi import image_response

router = APIRouter(prefix="/v1/scenes", tags=["pictures"])


def render_bev_png(labels: np.ndarray, flow: np.ndarray, trajectory: np.ndarray, z_min: float, z_max: float) -> bytes:
    return encode_png(bev_picture(labels, flow, trajectory, z_min=z_min, z_max=z_max, title="predicted occupancy"))


@router.get("/{sid}/bev.png", response_class=Response,
            responses=image_response("bird's-eye view of the predicted occupancy", "image/png"))
async def get_bev(
    sid: str, request: Request, engine: EngineDep, deadline: DeadlineDep,
    z_min: Annotated[float, Query(ge=Z_MIN, lt=Z_MAX, description="lowest height shown, metres (ego frame); the "
                                  "default 0.2 starts above the ground layer, -1 adds the ground")] = DEFAULT_Z_MIN,
    z_max: Annotated[float, Query(gt=Z_MIN, le=Z_MAX, description="highest height shown, metres")] = Z_MAX,
    seed: Annotated[int, Query(ge=0, lt=2**63, description="seed of the trajectory sample drawn")] = 0,
) -> Response:
    """Top-most predicted voxel per column within [z_min, z_max) in class colours, with a legend, flow arrows
    for moving voxels, the ego box and the planned trajectory; 790×600 pixels."""
    height_levels(z_min, z_max)  # 422 for an empty band, before any model work
    started = time.perf_counter()
    (labels, flow), waypoints = await asyncio.gather(
        engine.occupancy(sid, deadline), engine.trajectory(sid, 1, seed, deadline))
    request.state.inference_s = time.perf_counter() - started
    png = await asyncio.to_thread(render_bev_png, labels, flow, waypoints[0], z_min, z_max)
    return Response(png, media_type="image/png")


def image_type(image: bytes) -> str:
    # The wire format admits JPEG and PNG only (checked on upload).
    return "image/png" if image.startswith(b"\x89PNG") else "image/jpeg"


@router.get("/{sid}/cameras/{name}", response_class=Response,
            responses=image_response("the camera's image as uploaded", "image/jpeg", "image/png"))
async def get_camera(sid: str, name: str, engine: EngineDep) -> Response:
    """One camera image of a stored scene, by its name (see `cameras` in the scene's status)."""
    entry = engine.entry(sid)
    image = entry.image(name)
    if image is None:
        names = [camera for camera, _ in entry.images]
        raise ApiError(404, "camera_not_found", f"name: scene {sid} has no camera {shown(name)}; it has {names}")
    return Response(image, media_type=image_type(image))
