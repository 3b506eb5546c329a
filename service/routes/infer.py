"""One-shot inference for planners: scene inline, every head from one prefix forward, msgpack both ways."""

from __future__ import annotations

import asyncio
import time

import msgpack
from fastapi import APIRouter, Request, Response

from drivepi.clients.wire import Occupancy, Trajectory, WireError, encode_occupancy

from ..answers import check_question, start_answer, usage
from ..deps import DeadlineDep, EngineDep, InferBody, RuntimeDep
from ..openapi import INFER_BODY, msgpack_response
from ..scene_store import register_scene, scene_command

router = APIRouter(prefix="/v1", tags=["inference"])

INFER_FORMAT = "drivepi.infer/1"


@router.post("/infer", openapi_extra=INFER_BODY, responses=msgpack_response("msgpack map `drivepi.infer/1`"))
async def infer(request: Request, runtime: RuntimeDep, engine: EngineDep, deadline: DeadlineDep,
                body: InferBody) -> Response:
    if body.question is not None:
        check_question(runtime, body.question)  # before any decoding
    plan_seed = 0 if body.seed is None else body.seed  # as GET …/trajectory: the same plan every call unless a seed is given
    started = time.perf_counter()
    try:
        sid, _ = await register_scene(body.scene, runtime, engine)
    except WireError as exc:
        # The scene is one field of this body: say so, rather than blame the whole body.
        raise WireError("scene" if exc.field == "body" else f"scene.{exc.field}", exc.reason) from exc
    # All heads and the answer start from the same prefix forward (deduplicated by the engine).
    async def answered():
        if body.question is None:
            return None
        return await (await start_answer(engine, runtime, sid, body.question, body, deadline)).collect()

    (labels, flow), waypoints, answer = await asyncio.gather(
        engine.occupancy(sid, deadline), engine.trajectory(sid, body.samples, plan_seed, deadline), answered())
    request.state.inference_s = time.perf_counter() - started
    occupancy = await asyncio.to_thread(encode_occupancy, Occupancy(labels, flow, sid), body.encoding, body.flow)
    out = {
        "format": INFER_FORMAT,
        "scene_id": sid,
        "occupancy": occupancy,
        "trajectory": Trajectory(waypoints=waypoints[0], command=scene_command(engine, sid),
                                 samples=waypoints if body.samples > 1 else None).to_json(),
    }
    if answer is not None:
        out["answer"] = {"text": answer.text, "finish_reason": answer.finish_reason, "usage": usage(answer)}
    return Response(msgpack.packb(out, use_bin_type=True), media_type="application/msgpack")
