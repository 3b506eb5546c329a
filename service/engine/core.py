"""The engine core: an :class:`Engine` served over a :class:`Channel` in a process of its own.

Why a process: in one process the HTTP event loop and the engine's lanes share the GIL, and at 32
streams the loop's ~55 µs of Python per streamed token is time the decode lane waits (measured: the
lane gets 0.81 of a core beside the loop, 0.97 alone; docs/engine.md). Here the decode lane shares its
GIL only with this module's reader thread and a heartbeat, and a step's tokens leave in one frame
written by the decode lane itself. As vLLM's engine core behind its API server.

Messages (msgpack arrays; ``rid`` is the service's request number):

- in: ``add rid sid meta batch``, ``delete rid sid``, ``prefix rid sid deadline``, ``occupancy rid sid
  deadline``, ``agents rid sid deadline``, ``trajectory rid sid samples seed deadline``, ``generate rid sid question params
  deadline``, ``cancel rid``, ``drain rid timeout``, ``stop``;
- out: ``ready card config``, ``ok rid value hooks state``, ``err rid [name message retry_after] hooks state``, ``step events
  hooks`` (a decode step's tokens, ends and errors), ``beat state hooks scenes`` (every 50 ms: health,
  queue depths, the observer's calls since the last frame, and the cache's scenes when they changed).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
from collections.abc import Awaitable, Callable
from typing import Any

from drivepi.model.generation import GenerationResult, SamplingParams

from .engine import Engine
from .errors import EngineError
from .ipc import END, ERROR, TOKEN, Channel, ChannelClosed, pack_arrays, pack_error, unpack_batch
from .observer import EngineObserver
from .requests import TokenEvent

log = logging.getLogger("drivepi.engine")
BEAT_S = 0.05


class RecordingObserver(EngineObserver):
    """Records every hook call, to be replayed by the service process's observer (its Prometheus metrics)."""

    def __init__(self) -> None:
        self._calls: list[list[Any]] = []
        self._lock = threading.Lock()

    def __getattribute__(self, name: str):
        if name.startswith("on_"):
            calls, lock = object.__getattribute__(self, "_calls"), object.__getattribute__(self, "_lock")

            def record(*args: Any) -> None:
                with lock:
                    calls.append([name, *args])
            return record
        return object.__getattribute__(self, name)

    def take(self) -> list[list[Any]]:
        with self._lock:
            calls, self._calls[:] = list(self._calls), []
        return calls


class RemoteStream:
    """What the engine pushes an answer's events into, here: the core's socket, by request number."""

    def __init__(self, rid: int, sink: Callable[[list[tuple[RemoteStream, Any]]], None]) -> None:
        self.rid = rid
        self.sink = sink
        self.sequence = None

    def push(self, event: Any) -> None:
        self.sink([(self, event)])

    def cancel(self) -> None:
        if self.sequence is not None:
            self.sequence.cancelled = True


class EngineCore:
    """Serves ``engine`` over ``channel`` until the service says stop or goes away.

    Example (what ``drivepi.service.core`` runs)::

        core = EngineCore(Engine(model, config, observer), channel, observer)
        core.serve(card, model.config.to_json_string())
    """

    def __init__(self, engine: Engine, channel: Channel, observer: RecordingObserver) -> None:
        self.engine, self.channel, self.observer = engine, channel, observer
        self.loop = asyncio.new_event_loop()
        self.tasks: dict[int, concurrent.futures.Future] = {}
        self.streams: dict[int, RemoteStream] = {}
        self._stopped = threading.Event()
        self._scenes_version = -1

    def serve(self, card: dict, config: str) -> None:
        threading.Thread(target=self.loop.run_forever, name="drivepi-core-loop", daemon=True).start()
        self.engine.start()
        heartbeat = threading.Thread(target=self._beat, name="drivepi-core-beat", daemon=True)
        heartbeat.start()
        try:
            self.channel.send(["ready", card, config])
            while not self._stopped.is_set():
                message = self.channel.receive()
                if message is None:  # the service is gone: nobody is left to answer
                    break
                self._dispatch(message)
        except ChannelClosed:
            pass
        finally:
            self._stopped.set()
            self.engine.stop()
            self.loop.call_soon_threadsafe(self.loop.stop)
            heartbeat.join(timeout=1)

    # ---------------------------------------------------------------------------------------------- in

    def _dispatch(self, message: list) -> None:
        kind, *args = message
        engine = self.engine
        if kind == "stop":
            self._stopped.set()
        elif kind == "cancel":
            (rid,) = args
            stream = self.streams.get(rid)
            if stream is not None:
                stream.cancel()
            task = self.tasks.get(rid)
            if task is not None:
                task.cancel()
        elif kind == "add":
            rid, sid, meta, blob = args
            self._reply(rid, lambda: [engine.add_batch(sid, unpack_batch(blob), meta["num_points"], meta["num_cameras"],
                                                       created=meta["created"]), self._scene(sid)])
        elif kind == "delete":
            rid, sid = args
            self._reply(rid, lambda: engine.cache.delete(sid))
        elif kind == "prefix":
            rid, sid, deadline = args
            self._start(rid, self._prefix(sid, deadline))
        elif kind == "occupancy":
            rid, sid, deadline = args
            self._start(rid, self._occupancy(sid, deadline))
        elif kind == "agents":
            rid, sid, deadline = args
            self._start(rid, self._agents(sid, deadline))
        elif kind == "trajectory":
            rid, sid, samples, seed, deadline = args
            self._start(rid, self._trajectory(sid, samples, seed, deadline))
        elif kind == "generate":
            rid, sid, question, params, deadline = args
            self._start(rid, self._generate(rid, sid, question, params, deadline))
        elif kind == "drain":
            rid, timeout = args
            self._start(rid, engine.drain(timeout))
        else:
            log.error("engine core: unknown message %r", kind)

    def _reply(self, rid: int, call: Callable[[], Any]) -> None:
        try:
            value = call()
        except Exception as exc:  # noqa: BLE001 - the caller gets every failure
            self._send_reply("err", rid, pack_error(exc))
        else:
            self._send_reply("ok", rid, value)

    def _send_reply(self, kind: str, rid: int, value: Any) -> None:
        """A reply, with the observer's calls so far and the engine's state: the metrics a caller reads after it
        count its work."""
        self.channel.send([kind, rid, value, self.observer.take(), self._state()])

    def _start(self, rid: int, work: Awaitable[Any]) -> None:
        task = self.tasks[rid] = asyncio.run_coroutine_threadsafe(self._answer(rid, work), self.loop)
        task.add_done_callback(lambda _t: self.tasks.pop(rid, None))

    async def _answer(self, rid: int, work: Awaitable[Any]) -> None:
        try:
            value = await work
        except asyncio.CancelledError:
            return  # the service stopped waiting
        except Exception as exc:  # noqa: BLE001 - the caller gets every failure
            self._send_reply("err", rid, pack_error(exc))
        else:
            self._send_reply("ok", rid, value)

    # ---------------------------------------------------------------------------------------------- work

    def _scene(self, sid: str) -> list:
        """What the service's mirror of the cache keeps about a scene: prefix tokens, occupancy cached, bytes."""
        entry = self.engine.cache.get(sid, count=False)
        return [None, False, 0] if entry is None else list(entry.status_row)

    async def _prefix(self, sid: str, deadline: float | None) -> list:
        await self.engine.prefix(sid, deadline)
        return self._scene(sid)

    async def _occupancy(self, sid: str, deadline: float | None) -> list:
        labels, flow = await self.engine.occupancy(sid, deadline)
        return [pack_arrays(labels=labels, flow=flow), self._scene(sid)]

    async def _agents(self, sid: str, deadline: float | None) -> list:
        agents, counts = await self.engine.agents(sid, deadline)
        arrays = {name: array for name, array in (("agents", agents), ("counts", counts)) if array is not None}
        return [pack_arrays(**arrays), self._scene(sid)]

    async def _trajectory(self, sid: str, samples: int, seed: int | None, deadline: float | None) -> bytes:
        return pack_arrays(waypoints=await self.engine.trajectory(sid, samples, seed, deadline))

    async def _generate(self, rid: int, sid: str, question: str, params: dict, deadline: float | None) -> None:
        stream = self.streams[rid] = RemoteStream(rid, self._send_events)
        params["stop"] = tuple(params["stop"])
        try:
            await self.engine.generate(sid, question, SamplingParams(**params), deadline, stream=stream)
        except BaseException:
            self.streams.pop(rid, None)
            raise

    # ---------------------------------------------------------------------------------------------- out

    def _send_events(self, pairs: list[tuple[RemoteStream, Any]]) -> None:
        """A step's events for its streams, in one frame, from the lane that made them."""
        events = []
        for stream, event in pairs:
            if isinstance(event, TokenEvent):
                events.append([stream.rid, TOKEN, event.index, event.token_id, event.text])
                continue
            self.streams.pop(stream.rid, None)
            if isinstance(event, GenerationResult):
                sequence = stream.sequence
                queue_s = None if sequence is None or sequence.started is None else sequence.started - sequence.submitted
                events.append([stream.rid, END, event.text, event.token_ids, event.finish_reason, event.prompt_tokens,
                               queue_s])
            else:
                events.append([stream.rid, ERROR, *pack_error(event if isinstance(event, Exception) else EngineError(str(event)))])
        try:
            self.channel.send(["step", events, self.observer.take()])
        except ChannelClosed:
            self._stopped.set()

    def _beat(self) -> None:
        while not self._stopped.wait(BEAT_S):
            try:
                self.channel.send_built(self._beat_message)
            except ChannelClosed:
                self._stopped.set()

    def _state(self) -> dict:
        engine = self.engine
        stats = engine.stats()
        return {"healthy": engine.is_alive, "stalled_for": engine.stalled_for, "draining": engine.is_draining,
                "depths": stats.queue_depths, "running": stats.running, "cache_bytes": stats.cache_bytes,
                "cache_entries": stats.cache_entries, "fatal": None if engine.fatal_error is None else str(engine.fatal_error)}

    def _beat_message(self) -> list:
        engine = self.engine
        state = self._state()
        scenes = None
        if engine.cache.version != self._scenes_version:
            self._scenes_version = engine.cache.version
            scenes = {sid: list(row) for sid, row in engine.cache.summary().items()}
        return ["beat", state, self.observer.take(), scenes]
