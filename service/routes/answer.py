"""Questions about a scene: a JSON answer, or a TGI-compatible server-sent event stream."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.sse import EventSourceResponse

from ..answers import collect_answer, start_answer, tgi_events, usage
from ..deps import DeadlineDep, EngineDep, RuntimeDep
from ..openapi import SSE_RESPONSE
from ..schemas import AnswerRequest

router = APIRouter(prefix="/v1/scenes", tags=["answers"])


@router.post("/{sid}/answer", responses=SSE_RESPONSE)
async def answer(sid: str, body: AnswerRequest, request: Request, runtime: RuntimeDep, engine: EngineDep,
                 deadline: DeadlineDep):
    started = time.perf_counter()
    stream = await start_answer(engine, runtime, sid, body.question, body, deadline)
    if body.stream:
        return EventSourceResponse(tgi_events(stream, deadline), headers={"Cache-Control": "no-cache"})
    result = await collect_answer(stream, request, deadline, started)
    return {
        "text": result.text,
        "finish_reason": result.finish_reason,
        "usage": usage(result),
        "timings": {"total_ms": round((time.perf_counter() - started) * 1000, 2)},
    }
