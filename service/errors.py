"""The error model of DESIGN §4: every failure is JSON ``{"error": {"type", "message"}}`` with one status."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from drivepi.clients.wire import WireError

from .engine import (
    BatchFailed,
    Cancelled,
    DeadlineExceeded,
    Draining,
    EngineError,
    Overloaded,
    SceneNotFound,
)

log = logging.getLogger("drivepi.service")

ERROR_SCHEMA = {
    "type": "object",
    "required": ["error"],
    "properties": {
        "error": {
            "type": "object",
            "required": ["type", "message"],
            "properties": {"type": {"type": "string"}, "message": {"type": "string"}},
        }
    },
}


class ApiError(Exception):
    """An error with its HTTP status, machine-readable type and a message saying how to fix it."""

    def __init__(self, status: int, type_: str, message: str, headers: dict[str, str] | None = None) -> None:
        message = bounded(message)
        super().__init__(message)
        self.status, self.type, self.message, self.headers = status, type_, message, headers or {}


# Messages name the field and the reason; the input they quote is cut (a client's megabyte-long key or
# value is not sent back to it, nor written to logs).
MAX_MESSAGE_CHARS = 1000
MAX_FIELD_CHARS = 64


def bounded(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    return message if len(message) <= limit else f"{message[:limit]}… ({len(message)} characters)"


def field_path(loc: tuple | list) -> str:
    """A validation error's location as a dotted field name (``stop.0``), each part cut to a sane length."""
    parts = [str(part) for part in loc if part not in ("body", "query", "path")]
    return ".".join(bounded(part, MAX_FIELD_CHARS) for part in parts)


def error_body(type_: str, message: str) -> dict:
    return {"error": {"type": type_, "message": bounded(message)}}


def from_exception(exc: BaseException) -> ApiError:
    """Map any failure to its API error (also used for errors in the middle of a stream)."""
    if isinstance(exc, ApiError):
        return exc
    if isinstance(exc, WireError):
        status = 400 if exc.field == "body" else 422
        return ApiError(status, "invalid_scene" if status == 422 else "malformed_body", str(exc))
    if isinstance(exc, Overloaded):
        return ApiError(429, "overloaded", str(exc), {"Retry-After": str(max(1, round(exc.retry_after)))})
    if isinstance(exc, Draining):
        return ApiError(503, "draining", str(exc), {"Retry-After": "1"})
    if isinstance(exc, SceneNotFound):
        return ApiError(404, "scene_not_found", str(exc))
    if isinstance(exc, DeadlineExceeded | TimeoutError):
        return ApiError(504, "deadline_exceeded", str(exc) or "the request took longer than its deadline")
    if isinstance(exc, Cancelled):
        return ApiError(499, "cancelled", str(exc))
    if isinstance(exc, ClientDisconnect):  # hung up while sending the body: nobody to answer, nothing to log
        return ApiError(499, "cancelled", "the client went away while sending the body")
    if isinstance(exc, BatchFailed | EngineError):
        return ApiError(500, exc.kind, str(exc))
    if isinstance(exc, ValueError):
        return ApiError(422, "invalid_parameter", str(exc))
    log.exception("unexpected error", exc_info=exc)
    return ApiError(500, "internal_error", "an unexpected error occurred; it has been logged")


def _respond(error: ApiError) -> JSONResponse:
    return JSONResponse(error_body(error.type, error.message), status_code=error.status, headers=error.headers)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        is_json = content_type == "application/json" or content_type.endswith("+json")
        if not is_json and any(e["loc"] == ("body",) and e["type"] == "model_attributes_type" for e in exc.errors()):
            # FastAPI reads a JSON body only when it is declared JSON; anything else arrives as bytes.
            return _respond(ApiError(415, "unsupported_media_type",
                                     f"send the body as application/json, not {content_type or 'nothing'!r}"))
        problems = []
        for error in exc.errors():
            if error["type"] == "json_invalid":  # loc is ("body", position): json's offset in characters
                reason = (error.get("ctx") or {}).get("error", "invalid JSON")
                problems.append(f"body: invalid JSON at character offset {error['loc'][-1]}: {reason}")
                continue
            where = field_path(error["loc"])
            problems.append(f"{where or 'body'}: {error['msg']}")
        status, type_ = 422, "invalid_parameter"
        if any(e["type"] in ("json_invalid", "model_attributes_type") for e in exc.errors()):
            status, type_ = 400, "malformed_body"
        return _respond(ApiError(status, type_, "; ".join(problems)))

    @app.exception_handler(StarletteHTTPException)
    async def on_http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        type_ = {400: "malformed_body", 404: "not_found", 405: "method_not_allowed", 408: "body_timeout",
                 413: "body_too_large"}.get(exc.status_code, "http_error")
        # FastAPI's own 400 is a body it could not parse (e.g. JSON nested too deeply): name the field.
        message = f"body: {exc.detail}" if exc.status_code == 400 else str(exc.detail)
        return JSONResponse(error_body(type_, message), status_code=exc.status_code, headers=exc.headers)

    async def on_known(_: Request, exc: Exception) -> JSONResponse:
        return _respond(from_exception(exc))

    # Registered per class: Starlette's catch-all Exception handler re-raises after responding,
    # which would drop the keep-alive connection for a plain 404 or 429.
    for known in (ApiError, WireError, EngineError, ValueError, TimeoutError, ClientDisconnect):
        app.add_exception_handler(known, on_known)
    app.add_exception_handler(Exception, on_known)
