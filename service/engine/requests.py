"""Work items the engine queues and runs, and the token stream that carries an answer back to asyncio."""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
import weakref
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from drivepi.model.drivepi import PrefixState
from drivepi.model.generation import GenerationResult, SamplingParams, SequenceText, TokenSampler
from drivepi.model.grounding import AnswerWriter
from drivepi.model.preprocess import SceneBatch

from .errors import EngineError


@dataclass(eq=False)
class WorkItem:
    """Something waiting for the worker: a future for its result, a deadline, a cancel flag."""

    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    submitted: float = field(default_factory=time.monotonic)
    started: float | None = None  # when the worker took it: queue time = started - submitted
    deadline: float | None = None
    cancelled: bool = False  # set from another thread; a plain bool store is atomic in CPython

    def is_expired(self, now: float) -> bool:
        return self.deadline is not None and now > self.deadline

    def fail(self, error: BaseException) -> None:
        if not self.future.done():
            self.future.set_exception(error)

    def resolve(self, value: Any) -> None:
        if not self.future.done():
            self.future.set_result(value)


@dataclass(eq=False)
class PrefillItem(WorkItem):
    scene_id: str = ""
    batch: SceneBatch | None = None


@dataclass(eq=False)
class OccupancyItem(WorkItem):
    """The occupancy and flow heads for one scene (batched with other scenes')."""

    scene_id: str = ""
    prefix: PrefixState | None = None


@dataclass(eq=False)
class TrajectoryItem(WorkItem):
    """A trajectory of ``num_samples`` samples for one scene, from its own ``seed`` (so never batched)."""

    scene_id: str = ""
    prefix: PrefixState | None = None
    num_samples: int = 1
    seed: int | None = None


@dataclass
class TokenEvent:
    index: int
    token_id: int
    text: str


class TokenStream:
    """An async iterator of :class:`TokenEvent`; after it ends, ``result`` holds the whole answer.

    The worker thread pushes into it through the owning event loop, so it is safe across threads.
    ``cancel()`` frees the sequence's decode slot at the next step.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._queue: asyncio.Queue[TokenEvent | GenerationResult | BaseException] = asyncio.Queue()
        self.result: GenerationResult | None = None
        self.sequence: Sequence | None = None
        self.sink: EventSink = _loop_sink(loop)

    @property
    def queue_s(self) -> float | None:
        """Seconds the answer waited before it joined the decode batch (None until it has)."""
        sequence = self.sequence
        return None if sequence is None or sequence.started is None else sequence.started - sequence.submitted

    def push(self, event: TokenEvent | GenerationResult | BaseException) -> None:
        self.sink([(self, event)])

    def deliver(self, event: TokenEvent | GenerationResult | BaseException) -> None:
        """Put ``event`` in the queue (in the owning loop's thread)."""
        self._queue.put_nowait(event)

    @staticmethod
    def push_all(events: list[tuple[TokenStream, TokenEvent | GenerationResult | BaseException]]) -> None:
        """Deliver a decode step's events with one call per sink (one hop per event loop, not one per token)."""
        by_sink: dict[EventSink, list] = {}
        for stream, event in events:
            by_sink.setdefault(stream.sink, []).append((stream, event))
        for sink, pairs in by_sink.items():
            sink(pairs)

    def cancel(self) -> None:
        if self.sequence is not None:
            self.sequence.cancelled = True

    def __aiter__(self) -> AsyncIterator[TokenEvent]:
        return self._events()

    async def _events(self) -> AsyncIterator[TokenEvent]:
        try:
            while True:
                event = await self._queue.get()
                if isinstance(event, BaseException):
                    raise event
                if isinstance(event, GenerationResult):
                    self.result = event
                    return
                yield event
        finally:
            if self.result is None:
                self.cancel()  # the consumer stopped early: free the slot

    async def collect(self) -> GenerationResult:
        async for _ in self:
            pass
        assert self.result is not None
        return self.result


# Where a stream's events go: a callable taking a step's (stream, event) pairs for streams that share it.
EventSink = Callable[[list[tuple[Any, Any]]], None]
_LOOP_SINKS: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, EventSink] = weakref.WeakKeyDictionary()


def _loop_sink(loop: asyncio.AbstractEventLoop) -> EventSink:
    """One sink per event loop, so a step's events for its streams take one cross-thread call."""
    sink = _LOOP_SINKS.get(loop)
    if sink is None:
        def sink(pairs: list[tuple[TokenStream, Any]]) -> None:
            try:
                loop.call_soon_threadsafe(_deliver_all, pairs)
            except RuntimeError:  # the loop is closed: nobody is listening any more
                pass
        _LOOP_SINKS[loop] = sink
    return sink


def _deliver_all(pairs: list[tuple[TokenStream, Any]]) -> None:
    for stream, event in pairs:
        stream.deliver(event)


@dataclass(eq=False)
class Sequence(WorkItem):
    """One answer being generated: waiting to join, then running in the decode batch."""

    scene_id: str = ""
    prefix: PrefixState | None = None
    question_ids: list[int] = field(default_factory=list)
    params: SamplingParams = field(default_factory=SamplingParams)
    stream: TokenStream | None = None
    sampler: TokenSampler | None = None
    text: SequenceText | None = None
    writer: AnswerWriter | None = None
    context: torch.Tensor | None = None  # [C_l], the answer's context for its decode steps
    last_token: int = -1
    last_token_time: float = 0.0

    def emit(self, event: TokenEvent | GenerationResult | BaseException,
             outbox: list[tuple[TokenStream, object]] | None = None) -> None:
        """Send ``event`` to the stream now, or put it in ``outbox`` for :meth:`TokenStream.push_all`."""
        if self.stream is None:
            return
        if outbox is None:
            self.stream.push(event)
        else:
            outbox.append((self.stream, event))

    def fail(self, error: BaseException) -> None:
        self.emit(error if isinstance(error, EngineError) else EngineError(str(error)))
