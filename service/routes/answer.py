"""Questions about a scene: a JSON answer, or a TGI-compatible server-sent event stream."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request
from fastapi.sse import EventSourceResponse, format_sse_event
from pydantic import BaseModel, ConfigDict, Field

from drivepi.model.generation import GenerationResult, SamplingParams

from ..deps import DeadlineDep, EngineDep, RuntimeDep
from ..engine import Cancelled, TokenStream
from ..errors import ApiError, from_exception
from ..openapi import SSE_RESPONSE

router = APIRouter(prefix="/v1/scenes", tags=["answers"])


class AnswerRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    question: str = Field(min_length=1, description="the question, e.g. 'What is the safe action of the ego car?'")
    max_new_tokens: int = Field(64, ge=1, le=1024)
    temperature: float = Field(0.0, ge=0.0, le=2.0, description="0 is greedy")
    top_p: float = Field(1.0, gt=0.0, le=1.0)
    seed: int | None = Field(None, ge=0, lt=2**63, description="makes sampling reproducible")
    stop: list[str] = Field(default_factory=list, max_length=8, description="strings that end the answer")
    stream: bool = Field(False, description="stream tokens as server-sent events")
    ignore_eos: bool = Field(False, description="generate all max_new_tokens, past the end of the answer (as vLLM's)")

    def sampling(self) -> SamplingParams:
        try:
            return SamplingParams(self.max_new_tokens, self.temperature, self.top_p, self.seed, tuple(self.stop),
                                  self.ignore_eos)
        except ValueError as exc:
            raise ApiError(422, "invalid_parameter", str(exc)) from exc


def usage(result) -> dict:
    return {"prompt_tokens": result.prompt_tokens, "completion_tokens": result.generated_tokens,
            "total_tokens": result.prompt_tokens + result.generated_tokens}


async def start_answer(engine, runtime, sid: str, body: AnswerRequest, deadline: float) -> TokenStream:
    if len(body.question) > runtime.settings.max_question_chars:
        raise ApiError(422, "invalid_parameter",
                       f"question: {len(body.question)} characters exceed the limit of {runtime.settings.max_question_chars}")
    return await engine.generate(sid, body.question, body.sampling(), deadline)


@router.post("/{sid}/answer", responses=SSE_RESPONSE)
async def answer(sid: str, body: AnswerRequest, request: Request, runtime: RuntimeDep, engine: EngineDep,
                 deadline: DeadlineDep):
    started = time.perf_counter()
    stream = await start_answer(engine, runtime, sid, body, deadline)
    if body.stream:
        return EventSourceResponse(tgi_events(stream, deadline), headers={"Cache-Control": "no-cache"})
    result = await collect_answer(stream, request, deadline, started)
    return {
        "text": result.text,
        "finish_reason": result.finish_reason,
        "usage": usage(result),
        "timings": {"total_ms": round((time.perf_counter() - started) * 1000, 2)},
    }


async def collect_answer(stream: TokenStream, request: Request, deadline: float, started: float) -> GenerationResult:
    """The whole answer of a started stream (Cancelled if the client leaves first, TimeoutError past the
    deadline); records the queue and inference times for the response headers."""
    collecting = asyncio.ensure_future(stream.collect())
    gone = asyncio.ensure_future(client_gone(request))
    try:
        async with asyncio.timeout_at(asyncio.get_running_loop().time() + (deadline - time.monotonic())):
            await asyncio.wait((collecting, gone), return_when=asyncio.FIRST_COMPLETED)
        if not collecting.done():
            raise Cancelled("the client went away")
        result = collecting.result()
    finally:
        gone.cancel()
        collecting.cancel()
        stream.cancel()  # no-op once finished; frees the decode slot if the client went away or time ran out
    sequence = stream.sequence
    request.state.inference_s = time.perf_counter() - started
    if sequence is not None and sequence.started is not None:
        request.state.queue_s = sequence.started - sequence.submitted
    return result


async def client_gone(request: Request) -> None:
    """Returns once the client closes the connection (the body has been read, so only a disconnect is left)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def tgi_events(stream: TokenStream, deadline: float) -> AsyncIterator[bytes]:
    """TGI's stream format; the last token's event carries generated_text and details.

    Each token event is held until the next one arrives, so the final one can carry the whole text.
    """
    held: dict | None = None
    try:
        async with asyncio.timeout_at(asyncio.get_running_loop().time() + (deadline - time.monotonic())):
            async for event in stream:
                if held is not None:
                    yield _sse(held)
                held = {"index": event.index, "token": {"id": event.token_id, "text": event.text, "special": False},
                        "generated_text": None}
        result = stream.result
        final = held or {"index": 0, "token": {"id": -1, "text": "", "special": True}}
        final["generated_text"] = result.text
        final["details"] = {"finish_reason": result.finish_reason, "generated_tokens": result.generated_tokens,
                            "prompt_tokens": result.prompt_tokens}
        yield _sse(final)
    except Exception as exc:  # the status line is gone; the error travels in the stream
        error = from_exception(exc)
        yield _sse({"error": error.message, "error_type": error.type})
    finally:
        stream.cancel()


def _sse(data: dict) -> bytes:
    return format_sse_event(data_str=json.dumps(data, ensure_ascii=False))
