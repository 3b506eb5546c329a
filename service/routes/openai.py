"""OpenAI-compatible chat completions over the native answer path, so OpenAI SDKs and tools can ask questions.

The scene is named by a content part ``{"type": "scene", "scene_id": …}``, an image part whose URL is
``drivepi://scenes/<id>``, or a body field ``scene_id`` (the openai package's ``extra_body``). The
last user message's text is the question: the model answers one question about one scene, so earlier
turns and system messages are not part of its prompt. Sampling maps onto :class:`AnswerRequest` and the
request runs exactly as ``POST /v1/scenes/{id}/answer`` does, so greedy answers are the same text.
Errors keep the service's own shape (``{"error": {"type", "message"}}``, field and reason).

Example::

    client = openai.OpenAI(base_url="http://localhost:8000/v1", api_key="…")
    reply = client.chat.completions.create(model="drivepi-tiny", extra_body={"scene_id": sid},
                                           messages=[{"role": "user", "content": "Describe the driving scene."}])
"""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Request
from fastapi.sse import EventSourceResponse, format_sse_event
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from drivepi.model.generation import FINISH_LENGTH, GenerationResult

from ..answers import AnswerStream, collect_answer, sse, start_answer, usage
from ..deps import DeadlineDep, EngineDep, RuntimeDep
from ..errors import ApiError, field_path, from_exception
from ..schemas import AnswerRequest
from .system import model_card

router = APIRouter(prefix="/v1", tags=["openai"])

SCENE_URL = "drivepi://scenes/"
OWNER = "drivepi"
CHAT_RESPONSES: dict[int | str, dict[str, Any]] = {200: {
    "description": "a `chat.completion`, or with `stream: true` `chat.completion.chunk` server-sent events "
                   "ending in `data: [DONE]`",
    "content": {"text/event-stream": {"schema": {"type": "string"}}},
}}


class TextPart(BaseModel):
    type: Literal["text"]
    text: str


class ScenePart(BaseModel):
    type: Literal["scene"]
    scene_id: str = Field(min_length=1)


class ImageURL(BaseModel):
    url: str
    detail: str | None = None


class ImagePart(BaseModel):
    type: Literal["image_url"]
    image_url: ImageURL


ContentPart = Annotated[TextPart | ScenePart | ImagePart, Field(discriminator="type")]


class ChatMessage(BaseModel):
    model_config = ConfigDict(extra="ignore")  # name, tool_call_id …: nothing the model uses

    role: Literal["system", "developer", "user", "assistant", "tool"]
    content: str | list[ContentPart] | None = None


class StreamOptions(BaseModel):
    include_usage: bool = False


class ChatCompletionRequest(BaseModel):
    """OpenAI's chat completion body, the parts DrivePI can honour (anything else is a 422, not ignored).

    Strict, as the native request is: a field of the wrong JSON type is a 422, never coerced."""

    model_config = ConfigDict(extra="forbid", strict=True)

    model: str | None = Field(None, description="any name: one model is served (GET /v1/models gives its id)")
    messages: list[ChatMessage] = Field(min_length=1)
    scene_id: str | None = Field(None, min_length=1, description="the scene, unless a content part names it")
    max_tokens: int | None = Field(None, description="older name of max_completion_tokens")
    max_completion_tokens: int | None = Field(None, description="longest answer in tokens (default 64, at most 1024)")
    temperature: float | None = Field(None, description="0 (greedy) unless given, unlike OpenAI's 1")
    top_p: float | None = None
    seed: int | None = None
    stop: str | list[str] | None = None
    stream: bool = False
    stream_options: StreamOptions | None = None
    n: int = Field(1, ge=1, le=1, description="one choice per request")
    user: str | None = None


def scene_of(body: ChatCompletionRequest) -> str:
    """The one scene the request names, by a body field, scene parts or drivepi:// image URLs."""
    named: dict[str, str] = {}  # scene id → where it was named
    if body.scene_id is not None:
        named[body.scene_id] = "scene_id"
    for i, message in enumerate(body.messages):
        if not isinstance(message.content, list):
            continue
        for j, part in enumerate(message.content):
            where = f"messages[{i}].content[{j}]"
            if isinstance(part, ScenePart):
                named.setdefault(part.scene_id, f"{where}.scene_id")
            elif isinstance(part, ImagePart):
                url = part.image_url.url
                if not url.startswith(SCENE_URL) or len(url) == len(SCENE_URL):
                    raise ApiError(422, "invalid_parameter", f"{where}.image_url.url: only {SCENE_URL}<id> URLs are "
                                   "understood; upload sensor data as a scene (POST /v1/scenes) and name its id")
                named.setdefault(url.removeprefix(SCENE_URL), f"{where}.image_url.url")
    if not named:
        raise ApiError(422, "invalid_parameter", "scene_id: name the scene, as a body field scene_id, a content part "
                       f'{{"type": "scene", "scene_id": …}} or an image_url {SCENE_URL}<id>')
    if len(named) > 1:
        raise ApiError(422, "invalid_parameter", "scene_id: one scene per request, but "
                       + ", ".join(f"{where} names {sid}" for sid, where in named.items()))
    return next(iter(named))


def question_of(body: ChatCompletionRequest) -> str:
    """The text of the last user message (its text parts, one per line)."""
    for i in range(len(body.messages) - 1, -1, -1):
        message = body.messages[i]
        if message.role != "user":
            continue
        content = message.content
        text = content if isinstance(content, str) else "\n".join(
            part.text for part in content or [] if isinstance(part, TextPart))
        if not text.strip():
            raise ApiError(422, "invalid_parameter", f"messages[{i}].content: the last user message holds no question text")
        return text
    raise ApiError(422, "invalid_parameter", "messages: no user message; the last user message is the question")


def answer_request(body: ChatCompletionRequest) -> AnswerRequest:
    """The native request this chat completion stands for; its limits are the native ones."""
    if body.max_tokens is not None and body.max_completion_tokens is not None \
            and body.max_tokens != body.max_completion_tokens:
        raise ApiError(422, "invalid_parameter", "max_tokens: disagrees with max_completion_tokens; send one")
    fields: dict[str, Any] = {
        "question": question_of(body),
        "max_new_tokens": body.max_completion_tokens if body.max_completion_tokens is not None else body.max_tokens,
        "temperature": body.temperature, "top_p": body.top_p, "seed": body.seed,
        "stop": [body.stop] if isinstance(body.stop, str) else body.stop,
    }
    try:
        return AnswerRequest(**{key: value for key, value in fields.items() if value is not None})
    except ValidationError as exc:
        # Named as the caller sent them, not as the native request calls them.
        names = {"question": "messages",
                 "max_new_tokens": "max_tokens" if body.max_completion_tokens is None else "max_completion_tokens"}
        problems = [f"{names.get(field_path(e['loc'][:1]), field_path(e['loc']))}: {e['msg']}" for e in exc.errors()]
        raise ApiError(422, "invalid_parameter", "; ".join(problems)) from None


def model_entry(runtime) -> dict:
    """The model card as an entry of OpenAI's model list (``client.models.list()`` reads it)."""
    return {"object": "model", "created": int(runtime.started), "owned_by": OWNER, **model_card(runtime)}


def served_model(runtime, requested: str | None) -> str:
    """The served model's id. One model is served, so any name asks for it, as vLLM does with one model
    (Hugging Face's InferenceClient sends "dummy"); the answer names the model that answered."""
    return model_card(runtime)["id"]


def finish_reason(result: GenerationResult) -> str:
    # OpenAI says "stop" for both an end-of-sequence token and a stop string.
    return "length" if result.finish_reason == FINISH_LENGTH else "stop"


@router.post("/chat/completions", responses=CHAT_RESPONSES)
async def chat_completions(body: ChatCompletionRequest, request: Request, runtime: RuntimeDep, engine: EngineDep,
                           deadline: DeadlineDep):
    """OpenAI's chat completion: a `chat.completion`, or with `stream: true` `chat.completion.chunk` events and
    `data: [DONE]`."""
    started = time.perf_counter()
    model = served_model(runtime, body.model)
    sid = scene_of(body)
    native = answer_request(body)
    stream = await start_answer(engine, runtime, sid, native.question, native, deadline)
    completion = {"id": f"chatcmpl-{uuid.uuid4().hex}", "created": int(time.time()), "model": model}
    if body.stream:
        include_usage = body.stream_options is not None and body.stream_options.include_usage
        return EventSourceResponse(chunk_events(stream, deadline, completion, include_usage, native.stop),
                                   headers={"Cache-Control": "no-cache"})
    result = await collect_answer(stream, request, deadline, started)
    return {
        **completion, "object": "chat.completion",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": result.text},
                     "logprobs": None, "finish_reason": finish_reason(result)}],
        "usage": usage(result),
    }


async def chunk_events(stream: AnswerStream, deadline: float, completion: dict, include_usage: bool,
                       stop: list[str]) -> AsyncIterator[bytes]:
    """OpenAI's stream: the role, the text as it comes, the finish reason, usage if asked for, ``[DONE]``.

    With stop strings, text goes out one token late and less the last ``len(longest) - 1`` characters: a
    token may complete a stop string, which is not part of the answer, so the deltas add up to the
    non-streamed content.
    """

    def chunk(delta: dict, finish: str | None = None) -> bytes:
        return sse({**completion, "object": "chat.completion.chunk",
                     "choices": [{"index": 0, "delta": delta, "logprobs": None, "finish_reason": finish}]})

    hold = max((len(s) for s in stop), default=1) - 1
    received, sent = "", 0
    try:
        yield chunk({"role": "assistant", "content": ""})
        async with asyncio.timeout_at(asyncio.get_running_loop().time() + (deadline - time.monotonic())):
            async for event in stream:
                # The text before this token completed no stop string (the answer would have ended).
                safe = len(received) - hold if stop else len(received) + len(event.text)
                received += event.text
                if safe > sent:
                    yield chunk({"content": received[sent:safe]})
                    sent = safe
        result = stream.result
        assert result is not None  # set once the stream has ended
        if len(result.text) > sent:
            yield chunk({"content": result.text[sent:]})
        yield chunk({}, finish_reason(result))
        if include_usage:
            yield sse({**completion, "object": "chat.completion.chunk", "choices": [], "usage": usage(result)})
        yield format_sse_event(data_str="[DONE]")
    except Exception as exc:  # the status line is gone; the error travels in the stream, in the error shape
        error = from_exception(exc)
        yield sse({"error": {"type": error.type, "message": error.message}})
    finally:
        stream.cancel()

