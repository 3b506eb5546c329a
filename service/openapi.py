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
        "description": "msgpack map: scene (bin, a drivepi.scene/1 body), question?, encoding?, flow?, samples?, "
                       "and the sampling fields of an answer with the same limits (max_new_tokens?, temperature?, "
                       "top_p?, seed?, stop?, ignore_eos?)",
    }
}


def msgpack_response(description: str) -> dict:
    return {200: {"description": description, "content": {"application/msgpack": _BINARY}}}


def image_response(description: str, *media_types: str) -> dict:
    return {200: {"description": description, "content": {media: _BINARY for media in media_types}}}


SSE_EVENT_SCHEMA = {
    "type": "object",
    "required": ["data"],
    "properties": {"data": {"type": "string", "contentMediaType": "application/json"}},
}

SSE_RESPONSE = {
    200: {
        "description": "JSON answer, or with `stream: true` a TGI-compatible server-sent event stream",
        # OpenAPI 3.1 reads an event stream's schema as the schema of one event: its data is JSON.
        "content": {"text/event-stream": {"schema": SSE_EVENT_SCHEMA}},
    }
}

ERROR_RESPONSES = {
    status: {"description": description, "content": {"application/json": {"schema": ERROR_SCHEMA}}}
    for status, description in (
        (400, "malformed body"), (401, "missing or wrong API key"), (404, "unknown scene"),
        (408, "body not received within the request deadline"), (413, "body too large"),
        (415, "wrong content type"), (422, "invalid scene or parameters"),
        (429, "overloaded (see Retry-After)"), (503, "not ready or draining"), (504, "deadline passed"),
    )
}
