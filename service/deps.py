"""Dependencies shared by the routers: the runtime, the engine, the deadline, and msgpack bodies.

The API key is checked before any of these, in :class:`~drivepi.service.auth.ApiKeyMiddleware`.
"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import Depends, Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from drivepi.clients.wire import WireError, unpack

from .engine import Engine
from .errors import ApiError
from .runtime import DRAINING, READY, Runtime
from .schemas import InferRequest

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")


# The cheap dependencies are async: FastAPI runs a plain ``def`` one in its thread pool, and three hops to a
# worker thread per answer request cost more (in the GIL the decode lane needs too) than their own work.


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def get_engine(runtime: RuntimeDep) -> Engine:
    """The engine, or 503 while the server loads, warms up or drains."""
    if runtime.phase == DRAINING:
        raise ApiError(503, "draining", "the server is shutting down; retry on another replica", {"Retry-After": "1"})
    if runtime.engine is not None and not runtime.engine.is_alive and runtime.phase == READY:
        raise ApiError(503, "engine_dead", "the engine worker died; this replica reports /livez 503 and should be "
                       "restarted; retry on another replica", {"Retry-After": "1"})
    if not runtime.is_ready:
        raise ApiError(503, "not_ready", f"the server is {runtime.phase}; retry shortly", {"Retry-After": "2"})
    return runtime.engine


EngineDep = Annotated[Engine, Depends(get_engine)]


async def deadline(runtime: RuntimeDep) -> float:
    """The monotonic time by which this request must be answered."""
    return time.monotonic() + runtime.settings.request_timeout_s


DeadlineDep = Annotated[float, Depends(deadline)]


async def msgpack_body(request: Request, runtime: RuntimeDep) -> bytes:
    """The raw body of a msgpack request, refusing wrong types (415) and oversized bodies (413) early."""
    max_bytes = runtime.settings.max_body_bytes
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type not in MSGPACK_TYPES:
        raise ApiError(415, "unsupported_media_type", f"send the body as application/msgpack, not {content_type or 'nothing'!r}")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise ApiError(413, "body_too_large", f"body of {declared} bytes exceeds the limit of {max_bytes}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise ApiError(413, "body_too_large", f"body exceeds the limit of {max_bytes} bytes")
        chunks.append(chunk)
    if not size:
        raise ApiError(400, "malformed_body", "body: is empty; send a msgpack scene")
    return b"".join(chunks)


MsgpackBody = Annotated[bytes, Depends(msgpack_body)]


def infer_body(raw: MsgpackBody) -> InferRequest:
    """A one-shot infer body: a msgpack map validated by the same request model rules as the JSON routes."""
    body = unpack(raw, max_bytes=len(raw))
    if not isinstance(body, dict):
        raise WireError("body", "must be a msgpack map with a 'scene' field")
    try:
        return InferRequest.model_validate(body)
    except ValidationError as exc:  # reported exactly as a JSON body's field errors are
        errors = exc.errors(include_url=False, include_input=False, include_context=False)
        raise RequestValidationError([{**error, "loc": ("body", *error["loc"])} for error in errors]) from None


InferBody = Annotated[InferRequest, Depends(infer_body)]
