"""Health, readiness, metrics and the model card."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from ..deps import RuntimeDep

router = APIRouter(tags=["system"])


@router.get("/livez")
async def livez(runtime: RuntimeDep) -> JSONResponse:
    """Alive unless the engine worker has died or hung in one step past the stall timeout (then an
    orchestrator should restart the process: a hung worker never reports its own death)."""
    engine = runtime.engine
    dead = runtime.phase == "failed" or (engine is not None and not engine.is_alive and runtime.phase != "draining")
    stalled = engine is not None and engine.stalled_for > 0
    status = "dead" if dead else "stalled" if stalled else "alive"
    return JSONResponse({"status": status, "phase": runtime.phase}, status_code=200 if status == "alive" else 503)


@router.get("/readyz")
async def readyz(runtime: RuntimeDep) -> JSONResponse:
    ready = runtime.is_ready
    return JSONResponse({"status": "ready" if ready else runtime.phase}, status_code=200 if ready else 503)


@router.get("/health")
async def health(runtime: RuntimeDep) -> JSONResponse:
    """As vLLM's and TGI's ``/health``: 200 when the model can serve requests, else 503 (same as /readyz)."""
    return await readyz(runtime)


@router.get("/metrics", response_class=Response, responses={
    200: {"description": "Prometheus text format", "content": {"text/plain": {"schema": {"type": "string"}}}}})
async def metrics(runtime: RuntimeDep) -> Response:
    stats = runtime.engine.stats() if runtime.engine is not None else None
    return Response(runtime.metrics.render(stats), media_type=CONTENT_TYPE_LATEST)


def model_card(runtime) -> dict:
    return runtime.card or {"status": runtime.phase}
