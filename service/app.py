"""The FastAPI app, built in a factory whose lifespan loads the model (nothing heavy at import).

Example::

    app = create_app(Settings(port=8000))
    uvicorn.run(app)
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .auth import ApiKeyMiddleware
from .deps import RuntimeDep
from .errors import ApiError, install_error_handlers
from .openapi import ERROR_RESPONSES
from .routes import answer, infer, openai, pictures, scenes, system, world
from .routes.viewer import install_viewer
from .runtime import FAILED, READY, WARMING, Runtime
from .settings import Settings

log = logging.getLogger("drivepi.service")
access_log = logging.getLogger("drivepi.access")


class RequestContextMiddleware:
    """Request id, timing headers, in-flight count, request metrics, a structured access log, and the
    body bounds every route shares (413 past ``max_body_bytes``, 408 for a body slower than the deadline).

    Pure ASGI (not BaseHTTPMiddleware) so streamed responses pass through untouched.
    """

    def __init__(self, app: ASGIApp, runtime: Runtime) -> None:
        self.app, self.runtime = app, runtime

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        headers = dict(scope.get("headers") or [])
        request_id = headers.get(b"x-request-id", b"").decode("latin-1")[:128] or uuid.uuid4().hex
        state = scope.setdefault("state", {})
        status = 500

        async def send_with_headers(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                extra = [(b"x-request-id", request_id.encode("latin-1")),
                         (b"x-total-time-ms", f"{(time.perf_counter() - started) * 1000:.2f}".encode())]
                for key, header in (("queue_s", b"x-queue-time-ms"), ("inference_s", b"x-inference-time-ms")):
                    if key in state:
                        extra.append((header, f"{state[key] * 1000:.2f}".encode()))
                message["headers"] = list(message.get("headers", [])) + extra
            await send(message)

        self.runtime.inflight += 1
        try:
            declared = headers.get(b"content-length", b"")
            await self.app(scope, self._bounded_body(receive, int(declared) if declared.isdigit() else 0),
                           send_with_headers)
        finally:
            self.runtime.inflight -= 1
            elapsed = time.perf_counter() - started
            # The route's template, never the path: a client's made-up paths and methods are not label values.
            self.runtime.metrics.on_request(scope["method"], getattr(scope.get("route"), "path", None), status, elapsed)
            access_log.info(json.dumps({
                "request_id": request_id, "method": scope["method"], "path": scope["path"], "status": status,
                "duration_ms": round(elapsed * 1000, 2), "client": (scope.get("client") or ["-"])[0],
            }))

    def _bounded_body(self, receive: Receive, declared: int) -> Receive:
        """``receive`` that counts the body (JSON routes too, not only msgpack ones) and gives it until the
        request deadline to arrive, so a client sending a byte at a time cannot hold a handler forever.

        A declared Content-Length past the limit is a 413 at the first read, before any byte is taken in;
        only then, so that a request without the API key gets its 401 first (the key is checked inside).
        """
        settings = self.runtime.settings
        deadline = time.monotonic() + settings.request_timeout_s
        size, complete = 0, False

        async def bounded() -> Message:
            nonlocal size, complete
            if complete:  # the body is in: what is left is waiting for a disconnect, which has no deadline
                return await receive()
            if declared > settings.max_body_bytes:
                raise StarletteHTTPException(413, f"body of {declared} bytes exceeds the limit of {settings.max_body_bytes}")
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise StarletteHTTPException(408, f"body: not received within {settings.request_timeout_s:g} s") from None
            if message["type"] != "http.request":
                complete = True
                return message
            size += len(message.get("body", b""))
            if size > settings.max_body_bytes:
                raise StarletteHTTPException(413, f"body exceeds the limit of {settings.max_body_bytes} bytes")
            complete = not message.get("more_body", False)
            return message

        return bounded


def create_app(settings: Settings | None = None, runtime: Runtime | None = None) -> FastAPI:
    settings = settings or Settings()
    runtime = runtime or Runtime(settings)

    async def start() -> None:
        try:
            await asyncio.to_thread(runtime.load)
            runtime.phase = WARMING
            if settings.warmup:
                await runtime.warm_up()
            runtime.phase = READY
            log.info("ready: DrivePI %s on %s", runtime.card["preset"], runtime.card["device"])
        except Exception:
            runtime.phase = FAILED  # /livez turns 503, so an orchestrator restarts the process
            log.exception("model failed to load")

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Load in the background so /livez and /readyz answer (503 "loading") while the model loads.
        startup = asyncio.create_task(start())
        yield
        startup.cancel()
        await runtime.drain()
        if runtime.engine is not None:
            runtime.engine.stop()

    # /docs and /redoc with Swagger UI and ReDoc from the fastapi-offline package, not from a CDN.
    app = FastAPIOffline(
        title="DrivePI Serve",
        version="1.0.0",
        description="Driving questions, 3D occupancy, occupancy flow and planned trajectories from one forward pass.",
        lifespan=lifespan,
        responses=ERROR_RESPONSES,
    )
    app.state.runtime = runtime
    install_error_handlers(app)

    v1 = APIRouter()  # the API key is checked before routing, in ApiKeyMiddleware
    v1.include_router(scenes.router)
    v1.include_router(answer.router)
    v1.include_router(infer.router)
    v1.include_router(pictures.router)
    v1.include_router(world.router)
    v1.include_router(openai.router)

    @v1.get("/v1/models", tags=["system"])
    async def models(runtime: RuntimeDep) -> dict:
        """The model card in OpenAI's list shape: id, object, created, owned_by, then preset, sizes, classes,
        grid, dtype, device, trained or not."""
        if runtime.card is None:  # no card to show while loading, or after a failed load
            raise ApiError(503, "not_ready", f"the server is {runtime.phase}; retry shortly", {"Retry-After": "2"})
        return {"object": "list", "data": [openai.model_entry(runtime)]}

    app.include_router(v1)
    app.include_router(system.router)
    install_viewer(app)
    # Innermost of the three: CORS answers a browser's preflight (which carries no key) before it, and the
    # request context (ids, metrics, the access log) sees the 401s too.
    app.add_middleware(ApiKeyMiddleware, key=settings.api_key)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["*"])
    app.add_middleware(RequestContextMiddleware, runtime=runtime)
    return app
