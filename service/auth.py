"""The API key, checked before anything else happens to a ``/v1`` request.

A pure ASGI middleware rather than a router dependency: FastAPI reads and parses a JSON body before it
solves a route's dependencies, so a dependency would let an anonymous client make the server read,
hold and parse a body of up to ``--max-body-bytes`` (or wait for one that never comes). Here a request
without the key costs its headers: the 401 goes out before the body is read, and uvicorn discards a body
that still arrives (the connection's header deadline bounds how long).

Example::

    app.add_middleware(ApiKeyMiddleware, key=settings.api_key)
"""

from __future__ import annotations

import hmac

from pydantic import SecretStr
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from .errors import error_body

PROTECTED_PREFIX = "/v1"


def is_authorised(authorization: bytes, key: SecretStr) -> bool:
    """``Authorization: Bearer <key>``, compared in constant time (timing does not leak how much of a guess was right)."""
    scheme, _, token = authorization.partition(b" ")
    return scheme.lower() == b"bearer" and hmac.compare_digest(token, key.get_secret_value().encode())


class ApiKeyMiddleware:
    """401 for a ``/v1`` request without the key, before routing, dependencies or the body."""

    def __init__(self, app: ASGIApp, key: SecretStr | None) -> None:
        self.app, self.key = app, key

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.key is None or scope["type"] != "http" or not _is_protected(scope):
            await self.app(scope, receive, send)
            return
        authorization = next((value for name, value in scope["headers"] if name == b"authorization"), b"")
        if is_authorised(authorization, self.key):
            await self.app(scope, receive, send)
            return
        refused = JSONResponse(error_body("unauthorized", "missing or wrong API key: send 'Authorization: Bearer <key>'"),
                               status_code=401, headers={"WWW-Authenticate": "Bearer"})
        await refused(scope, receive, send)


def _is_protected(scope: Scope) -> bool:
    path, root = scope["path"], scope.get("root_path", "")
    if root and path.startswith(root):  # the path the routes match (as Starlette's router computes it)
        path = path[len(root):]
    return path == PROTECTED_PREFIX or path.startswith(PROTECTED_PREFIX + "/")
