"""OpenAPI fragments for what FastAPI cannot infer: msgpack bodies, SSE streams, the error schema."""

from __future__ import annotations

from .errors import ERROR_SCHEMA

_BINARY = {"schema": {"type": "string", "format": "binary"}}

MSGPACK_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/msgpack": _BINARY},
        "description": "a `drivepi.scene/1` msgpack map (see the wire formats in the README)",
    }
}

INFER_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/msgpack": _BINARY},
        "description": "msgpack map: scene (bin, a drivepi.scene/1 body), question?, max_new_tokens?, "
                       "temperature?, top_p?, seed?, encoding?, flow?, samples?",
    }
}


def msgpack_response(description: str) -> dict:
    return {200: {"description": description, "content": {"application/msgpack": _BINARY}}}


SSE_RESPONSE = {
    200: {
        "description": "JSON answer, or with `stream: true` a TGI-compatible server-sent event stream",
        "content": {"text/event-stream": {"schema": {"type": "string"}}},
    }
}

ERROR_RESPONSES = {
    status: {"description": description, "content": {"application/json": {"schema": ERROR_SCHEMA}}}
    for status, description in (
        (400, "malformed body"), (401, "missing or wrong API key"), (404, "unknown scene"),
        (413, "body too large"), (415, "wrong content type"), (422, "invalid scene or parameters"),
        (429, "overloaded (see Retry-After)"), (503, "not ready or draining"), (504, "deadline passed"),
    )
}
