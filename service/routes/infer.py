"""One-shot inference for planners: scene inline, every head from one prefix forward, msgpack both ways."""

from __future__ import annotations

import asyncio
import time

import msgpack
from fastapi import APIRouter, Request, Response

from drivepi.clients.wire import Occupancy, Trajectory, WireError, encode_occupancy, unpack
from drivepi.model.generation import SamplingParams

from ..deps import DeadlineDep, EngineDep, RuntimeDep, read_msgpack_body
from ..errors import ApiError
from ..openapi import INFER_BODY, msgpack_response
from .answer import usage
from .scenes import register_scene, scene_command

router = APIRouter(prefix="/v1", tags=["inference"])

INFER_FORMAT = "drivepi.infer/1"
_FIELDS = {"scene", "question", "max_new_tokens", "temperature", "top_p", "seed", "encoding", "flow", "samples"}


def _field(request: dict, name: str, kind: type, default, check=lambda v: True, why: str = ""):
    value = request.get(name, default)
    if value is default:
        return value
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool or not check(value):
        raise ApiError(422, "invalid_parameter", f"{name}: {why or f'must be {kind.__name__}'}")
    return value


@router.post("/infer", openapi_extra=INFER_BODY, responses=msgpack_response("msgpack map `drivepi.infer/1`"))
async def infer(request: Request, runtime: RuntimeDep, engine: EngineDep, deadline: DeadlineDep) -> Response:
    raw = await read_msgpack_body(request, runtime.settings.max_body_bytes)
    body = unpack(raw, max_bytes=len(raw))
    if not isinstance(body, dict):
        raise WireError("body", "must be a msgpack map with a 'scene' field")
    unknown = set(body) - _FIELDS
    if unknown:
        raise ApiError(422, "invalid_parameter", f"{sorted(unknown)[0]}: is not a field of an infer request")
    scene_bytes = body.get("scene")
    if not isinstance(scene_bytes, bytes):
        raise ApiError(422, "invalid_scene", "scene: must be the bytes of a drivepi.scene/1 body")
    question = _field(body, "question", str, None, lambda q: 0 < len(q) <= runtime.settings.max_question_chars,
                      "must be a non-empty string within the length limit")
    encoding = _field(body, "encoding", str, "sparse", lambda e: e in ("sparse", "dense"), "must be 'sparse' or 'dense'")
    include_flow = _field(body, "flow", bool, True)
    samples = _field(body, "samples", int, 1, lambda n: 1 <= n <= 64, "must be an integer in 1…64")
    seed = _field(body, "seed", int, None, lambda n: 0 <= n < 2**63, "must be a non-negative integer")
    plan_seed = 0 if seed is None else seed  # as GET …/trajectory: the same plan every call unless a seed is given
    try:
        params = SamplingParams(
            max_new_tokens=_field(body, "max_new_tokens", int, 64),
            temperature=float(_field(body, "temperature", (int, float), 0.0)),
            top_p=float(_field(body, "top_p", (int, float), 1.0)),
            seed=seed,
        )
    except ValueError as exc:
        raise ApiError(422, "invalid_parameter", str(exc)) from exc

    started = time.perf_counter()
    try:
        sid, _ = await register_scene(scene_bytes, runtime, engine)
    except WireError as exc:
        # The scene is one field of this body: say so, rather than blame the whole body.
        raise WireError("scene" if exc.field == "body" else f"scene.{exc.field}", exc.reason) from exc
    # All heads and the answer start from the same prefix forward (deduplicated by the engine).
    work = [engine.occupancy(sid, deadline), engine.trajectory(sid, samples, plan_seed, deadline)]
    if question is not None:
        work.append(engine.answer(sid, question, params, deadline))
    results = await asyncio.gather(*work)
    request.state.inference_s = time.perf_counter() - started
    (labels, flow), waypoints = results[0], results[1]
    occupancy = await asyncio.to_thread(encode_occupancy, Occupancy(labels, flow, sid), encoding, include_flow)
    out = {
        "format": INFER_FORMAT,
        "scene_id": sid,
        "occupancy": occupancy,
        "trajectory": Trajectory(waypoints=waypoints[0], command=scene_command(engine, sid),
                                 samples=waypoints if samples > 1 else None).to_json(),
    }
    if question is not None:
        result = results[2]
        out["answer"] = {"text": result.text, "finish_reason": result.finish_reason, "usage": usage(result)}
    return Response(msgpack.packb(out, use_bin_type=True), media_type="application/msgpack")
