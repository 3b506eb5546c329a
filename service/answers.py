"""Answers as the routes serve them: start one on the engine, collect it whole, or stream it as TGI's
server-sent events. The answer, infer and chat routes all go through here, so every answer is checked,
timed and counted the same way.

Example::

    stream = await start_answer(engine, runtime, sid, body.question, body, deadline)
    result = await collect_answer(stream, request, deadline, started)
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator

from fastapi import Request
from fastapi.sse import format_sse_event

from drivepi.model.generation import GenerationResult

from .engine import Cancelled, Engine, TokenEvent, TokenStream
from .errors import ApiError, from_exception
from .metrics import ServiceMetrics
from .runtime import Runtime
from .schemas import Sampling


class AnswerStream:
    """The engine's token stream of one answer; counted in the metrics (prompt tokens, finish reason) when it
    ends, however it is consumed. Iterate it for :class:`TokenEvent` s; ``result`` holds the end."""

    def __init__(self, stream: TokenStream, metrics: ServiceMetrics) -> None:
        self.stream, self.metrics = stream, metrics

    @property
    def result(self) -> GenerationResult | None:
        return self.stream.result

    @property
    def queue_s(self) -> float | None:
        return self.stream.queue_s

    def cancel(self) -> None:
        self.stream.cancel()

    def __aiter__(self) -> AsyncIterator[TokenEvent]:
        return self._events()

    async def _events(self) -> AsyncIterator[TokenEvent]:
        async for event in self.stream:
            yield event
        assert self.stream.result is not None  # set once the stream has ended
        self.metrics.on_answer(self.stream.result.prompt_tokens, self.stream.result.finish_reason)

    async def collect(self) -> GenerationResult:
        async for _ in self:
            pass
        assert self.stream.result is not None
        return self.stream.result


def usage(result: GenerationResult) -> dict:
    return {"prompt_tokens": result.prompt_tokens, "completion_tokens": result.generated_tokens,
            "total_tokens": result.prompt_tokens + result.generated_tokens}


def check_question(runtime: Runtime, question: str) -> None:
    limit = runtime.settings.max_question_chars
    if len(question) > limit:
        raise ApiError(422, "invalid_parameter", f"question: {len(question)} characters exceed the limit of {limit}")


async def start_answer(engine: Engine, runtime: Runtime, sid: str, question: str, sampling: Sampling,
                       deadline: float) -> AnswerStream:
    """Admit one answer (422 for a question past the length limit; the engine's own errors otherwise)."""
    check_question(runtime, question)
    stream = await engine.generate(sid, question, sampling.sampling_params(), deadline)
    return AnswerStream(stream, runtime.metrics)


async def collect_answer(stream: AnswerStream, request: Request, deadline: float, started: float) -> GenerationResult:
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
    request.state.inference_s = time.perf_counter() - started
    if stream.queue_s is not None:
        request.state.queue_s = stream.queue_s
    return result


async def client_gone(request: Request) -> None:
    """Returns once the client closes the connection (the body has been read, so only a disconnect is left)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def tgi_events(stream: AnswerStream, deadline: float) -> AsyncIterator[bytes]:
    """TGI's stream format; the last token's event carries generated_text and details.

    Each token event is held until the next one arrives, so the final one can carry the whole text.
    """
    held: dict | None = None
    try:
        async with asyncio.timeout_at(asyncio.get_running_loop().time() + (deadline - time.monotonic())):
            async for event in stream:
                if held is not None:
                    yield sse(held)
                held = {"index": event.index, "token": {"id": event.token_id, "text": event.text, "special": False},
                        "generated_text": None}
        result = stream.result
        assert result is not None
        final = held or {"index": 0, "token": {"id": -1, "text": "", "special": True}}
        final["generated_text"] = result.text
        final["details"] = {"finish_reason": result.finish_reason, "generated_tokens": result.generated_tokens,
                            "prompt_tokens": result.prompt_tokens}
        yield sse(final)
    except Exception as exc:  # the status line is gone; the error travels in the stream
        error = from_exception(exc)
        yield sse({"error": error.message, "error_type": error.type})
    finally:
        stream.cancel()


def sse(data: dict) -> bytes:
    return format_sse_event(data_str=json.dumps(data, ensure_ascii=False))
