"""The service's side of the engine core process: :class:`EngineClient` has the :class:`Engine` API the routes
use, and forwards each call over the socket to ``python -m drivepi.service.core``.

The client keeps what the routes read synchronously: a mirror of the core's scene cache (the uploaded
images, point and camera counts stay here, where the upload was decoded; the core sends its entries'
prefix, occupancy and bytes with every change, at most every 50 ms, and with each prefix and occupancy
reply), the core's health and queue depths from its heartbeat, and the observer calls it recorded,
replayed into this process's metrics. Scenes are preprocessed here, off the core's GIL, and sent as
tensors.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import itertools
import json
import logging
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivepi.clients.wire import Scene
from drivepi.model.config import DrivePIConfig
from drivepi.model.generation import GenerationResult, SamplingParams
from drivepi.model.preprocess import preprocess

from .engine import EngineStats, _SafeObserver
from .errors import Draining, EngineError, SceneNotFound
from .ipc import END, TOKEN, Channel, ChannelClosed, pack_batch, unpack_arrays, unpack_error
from .observer import EngineObserver
from .requests import TokenEvent, TokenStream

log = logging.getLogger("drivepi.engine")
READY_TIMEOUT_S = 600.0  # loading a checkpoint onto a device
ADD_TIMEOUT_S = 60.0  # the core stores an upload's tensors at once; longer means it is wedged
STOP_TIMEOUT_S = 10.0


@dataclass
class SceneInfo:
    """A cached scene as the service sees it: what its upload said, and the core's latest word on the rest."""

    num_points: int
    num_cameras: int
    created: float
    command: int
    images: tuple[tuple[str, bytes], ...]
    prefix_tokens: int | None = None
    has_occupancy: bool = False
    nbytes: int = 0
    frame: int = 0  # the frame that confirmed it: a cache summary older than this cannot know it

    def image(self, name: str) -> bytes | None:
        return next((image for camera, image in self.images if camera == name), None)

    def take(self, row: list) -> None:
        """The core's ``SceneEntry.status_row`` for this scene."""
        self.prefix_tokens, self.has_occupancy, self.nbytes = row


class RemoteTokenStream(TokenStream):
    """A token stream fed from the core's step frames; ``cancel()`` tells the core to free the slot."""

    def __init__(self, loop: asyncio.AbstractEventLoop, client: EngineClient, rid: int) -> None:
        super().__init__(loop)
        self._client, self._rid = client, rid
        self._queue_s: float | None = None
        self._done = False

    @property
    def queue_s(self) -> float | None:
        return self._queue_s

    def cancel(self) -> None:
        if not self._done:
            self._done = True
            self._client._cancel(self._rid)


@dataclass
class _Health:
    healthy: bool = True
    stalled_for: float = 0.0
    draining: bool = False
    depths: dict[str, int] = field(default_factory=dict)
    running: int = 0
    cache_bytes: int = 0
    cache_entries: int = 0
    fatal: str | None = None
    received: float = field(default_factory=time.monotonic)


class EngineClient:
    """``core_args`` are the core's flags after ``--fd`` (``runtime.engine_client`` builds them from the settings).

    Example::

        engine = runtime.engine_client(Settings(model="runs/x/checkpoint"), metrics)
        engine.start()                      # spawns the core, waits until it has loaded the model
        engine.add_scene(sid, scene)
        stream = await engine.generate(sid, "What is the safe action of the ego car?")
    """

    def __init__(self, core_args: Sequence[str] = (), observer: EngineObserver | None = None,
                 stall_timeout_s: float = 300.0) -> None:
        self.core_args = list(core_args)
        self.observer = _SafeObserver(observer or EngineObserver())  # replayed hooks log their failures
        self.stall_timeout_s = stall_timeout_s
        self.card: dict = {}
        self.config: DrivePIConfig | None = None
        self.process: subprocess.Popen | None = None
        self.channel: Channel | None = None
        self._health = _Health()
        self._draining = False
        self._closed = False
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._adds: dict[int, tuple[str, SceneInfo]] = {}
        self._streams: dict[int, RemoteTokenStream] = {}
        self._scenes: dict[str, SceneInfo] = {}
        self._frames = 0
        self._lock = threading.Lock()  # guards the dicts above (the reader thread writes, callers read)
        self._ids = itertools.count(1)
        self._ready = threading.Event()
        self._reader: threading.Thread | None = None

    # -------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Spawn the core and wait until it has loaded the model (blocking: call it off the event loop)."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        command = [sys.executable, "-m", "drivepi.service.core", "--fd", str(theirs.fileno()), *self.core_args]
        self.process = subprocess.Popen(command, pass_fds=[theirs.fileno()])
        theirs.close()
        self.channel = Channel(ours)
        self._reader = threading.Thread(target=self._read, name="drivepi-engine-client", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not self._ready.wait(0.1):
            if self._closed or time.monotonic() > deadline:
                self.stop()
                status = self.process.poll()
                raise RuntimeError(f"the engine core process did not start (exit status {status}); see its log above")

    @property
    def is_alive(self) -> bool:
        return (not self._closed and self.process is not None and self.process.poll() is None
                and self._health.healthy and not self._silent_for())

    def _silent_for(self) -> bool:
        """True when no heartbeat came for longer than a stalled step may run: the core is wedged."""
        limit = max(self.stall_timeout_s, 10.0) if self.stall_timeout_s else None
        return limit is not None and time.monotonic() - self._health.received > limit

    @property
    def stalled_for(self) -> float:
        health = self._health
        if not health.stalled_for:
            return 0.0
        return health.stalled_for + (time.monotonic() - health.received)

    @property
    def is_draining(self) -> bool:
        return self._draining or self._health.draining

    def stats(self) -> EngineStats:
        health = self._health
        return EngineStats(dict(health.depths), health.running, health.cache_bytes, health.cache_entries, self.is_alive)

    async def drain(self, timeout: float = 30.0) -> bool:
        """As :meth:`Engine.drain`, in the core; then the core stops."""
        self._draining = True
        try:
            idle = await self._call("drain", timeout)
        except EngineError:
            idle = False
        self.stop()
        return bool(idle)

    def stop(self) -> None:
        if self.channel is not None and not self._closed:
            try:
                self.channel.send(["stop"])
            except ChannelClosed:
                pass
        if self.process is not None:
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.error("the engine core did not stop in %.0f s: killed", STOP_TIMEOUT_S)
                self.process.kill()
                self.process.wait()
        if self.channel is not None:
            self.channel.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=STOP_TIMEOUT_S)

    # -------------------------------------------------------------------------------- public API

    def add_scene(self, scene_id: str, scene: Scene) -> bool:
        """As :meth:`Engine.add_scene`: preprocessed here (call it off the event loop), then sent to the core."""
        if self.is_draining:
            raise Draining("the server is shutting down; retry on another replica")
        if self.has_scene(scene_id):
            return False
        assert self.config is not None, "start() first"
        batch = preprocess([scene], self.config)
        num_points = 0 if scene.lidar_points is None else len(scene.lidar_points)
        info = SceneInfo(num_points, len(scene.cameras), time.time(), int(batch.command[0]),
                         tuple((camera.name, camera.image) for camera in scene.cameras))
        meta = {"num_points": num_points, "num_cameras": len(scene.cameras), "created": info.created}
        rid, future = self._submit("add", scene_id, meta, pack_batch(batch), add=(scene_id, info))
        try:
            return bool(future.result(timeout=ADD_TIMEOUT_S)[0])
        except concurrent.futures.TimeoutError:
            self._cancel(rid)
            raise EngineError(f"the engine core did not take the scene within {ADD_TIMEOUT_S:.0f} s") from None

    def has_scene(self, scene_id: str) -> bool:
        return scene_id in self._scenes

    def entry(self, scene_id: str) -> SceneInfo:
        info = self._scenes.get(scene_id)
        self.observer.on_cache("miss" if info is None else "hit")  # as the engine's own lookups count
        if info is None:
            raise SceneNotFound(f"scene {scene_id} is not cached here; upload it again (POST /v1/scenes)")
        return info

    async def delete_scene(self, scene_id: str) -> bool:
        deleted = bool(await self._call("delete", scene_id))
        with self._lock:
            self._scenes.pop(scene_id, None)
        return deleted

    async def prefix(self, scene_id: str, deadline: float | None = None) -> None:
        """The scene's prefix, computed in the core if it is not cached there (it stays there)."""
        self._update(scene_id, await self._call("prefix", scene_id, deadline))

    async def occupancy(self, scene_id: str, deadline: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        blob, scene = await self._call("occupancy", scene_id, deadline)
        self._update(scene_id, scene)
        arrays = unpack_arrays(blob)
        return arrays["labels"], arrays["flow"]

    async def agents(self, scene_id: str, deadline: float | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
        blob, scene = await self._call("agents", scene_id, deadline)
        self._update(scene_id, scene)
        arrays = unpack_arrays(blob)
        return arrays.get("agents"), arrays.get("counts")

    async def trajectory(self, scene_id: str, num_samples: int = 1, seed: int | None = None,
                         deadline: float | None = None) -> np.ndarray:
        if num_samples < 1:
            raise ValueError("samples: must be at least 1")
        return unpack_arrays(await self._call("trajectory", scene_id, num_samples, seed, deadline))["waypoints"]

    async def generate(self, scene_id: str, question: str, params: SamplingParams = SamplingParams(),
                       deadline: float | None = None) -> TokenStream:
        rid = next(self._ids)
        stream = RemoteTokenStream(asyncio.get_running_loop(), self, rid)
        with self._lock:
            self._streams[rid] = stream  # before the request: its first tokens may come before the reply
        args = {"max_new_tokens": params.max_new_tokens, "temperature": params.temperature, "top_p": params.top_p,
                "seed": params.seed, "stop": list(params.stop), "ignore_eos": params.ignore_eos}
        try:
            await self._call_as(rid, "generate", scene_id, question, args, deadline)
        except BaseException:
            with self._lock:
                self._streams.pop(rid, None)
            raise
        return stream

    async def answer(self, scene_id: str, question: str, params: SamplingParams = SamplingParams(),
                     deadline: float | None = None) -> GenerationResult:
        return await (await self.generate(scene_id, question, params, deadline)).collect()

    # -------------------------------------------------------------------------------- requests

    def _submit(self, kind: str, *args: Any, rid: int | None = None,
                add: tuple[str, SceneInfo] | None = None) -> tuple[int, concurrent.futures.Future]:
        rid = next(self._ids) if rid is None else rid
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise EngineError(self._death())
            self._pending[rid] = future
            if add is not None:
                self._adds[rid] = add
        try:
            self.channel.send([kind, rid, *args])
        except ChannelClosed:
            with self._lock:
                self._pending.pop(rid, None)
                self._adds.pop(rid, None)
            raise EngineError(self._death()) from None
        return rid, future

    async def _call(self, kind: str, *args: Any) -> Any:
        return await self._call_as(None, kind, *args)

    async def _call_as(self, rid: int | None, kind: str, *args: Any) -> Any:
        rid, future = self._submit(kind, *args, rid=rid)
        try:
            return await asyncio.wrap_future(future)
        except asyncio.CancelledError:
            self._cancel(rid)
            raise

    def _cancel(self, rid: int) -> None:
        with self._lock:
            self._pending.pop(rid, None)
            self._streams.pop(rid, None)
            closed = self._closed
        if not closed:
            try:
                self.channel.send(["cancel", rid])
            except ChannelClosed:
                pass

    def _update(self, scene_id: str, row: list) -> None:
        info = self._scenes.get(scene_id)
        if info is not None and row[2]:  # no bytes: the core no longer holds it (the next summary drops it)
            info.take(row)

    def _death(self) -> str:
        status = None if self.process is None else self.process.poll()
        reason = self._health.fatal or (f"exit status {status}" if status is not None else "its socket closed")
        return f"the engine worker died: {reason}"

    # -------------------------------------------------------------------------------- the reader

    def _read(self) -> None:
        try:
            while (message := self.channel.receive()) is not None:
                self._frames += 1
                self._handle(message)
        except Exception:  # noqa: BLE001 - a broken frame ends the connection like a closed one
            log.exception("engine client: reading the core's frames failed")
        finally:
            self._close()

    def _handle(self, message: list) -> None:
        kind, *args = message
        if kind == "step":
            events, hooks = args
            self._deliver(events)
            self._replay(hooks)
        elif kind == "beat":
            state, hooks, scenes = args
            self._health = _Health(**state)
            self._replay(hooks)
            if scenes is not None:
                self._reconcile(scenes)
        elif kind in ("ok", "err"):
            rid, value, hooks, state = args
            self._health = _Health(**state)
            self._replay(hooks)
            with self._lock:
                future = self._pending.pop(rid, None)
                add = self._adds.pop(rid, None)
            if kind == "ok" and add is not None and value[0]:
                sid, info = add
                info.frame = self._frames
                info.take(value[1])
                self._scenes[sid] = info
            if future is not None and not future.done():
                if kind == "ok":
                    future.set_result(value)
                else:
                    future.set_exception(unpack_error(*value))
        elif kind == "ready":
            self.card, config = args
            self.config = DrivePIConfig.from_dict(json.loads(config))
            self._ready.set()

    def _deliver(self, events: list) -> None:
        pairs = []
        with self._lock:
            for rid, kind, *rest in events:
                stream = self._streams.get(rid) if kind == TOKEN else self._streams.pop(rid, None)
                if stream is None:
                    continue  # cancelled meanwhile
                if kind == TOKEN:
                    pairs.append((stream, TokenEvent(*rest)))
                elif kind == END:
                    text, token_ids, finish_reason, prompt_tokens, queue_s = rest
                    stream._queue_s, stream._done = queue_s, True
                    pairs.append((stream, GenerationResult(text, token_ids, finish_reason, prompt_tokens)))
                else:
                    stream._done = True
                    pairs.append((stream, unpack_error(*rest)))
        TokenStream.push_all(pairs)

    def _replay(self, hooks: list) -> None:
        for name, *args in hooks:
            getattr(self.observer, name)(*args)

    def _reconcile(self, scenes: dict[str, list]) -> None:
        """The core's cache as of this frame: scenes confirmed before it and absent from it were evicted."""
        frame = self._frames
        with self._lock:
            for sid, info in list(self._scenes.items()):
                row = scenes.get(sid)
                if row is None:
                    if info.frame < frame:
                        del self._scenes[sid]
                else:
                    info.take(row)

    def _close(self) -> None:
        """The core is gone: fail what waits on it."""
        with self._lock:
            self._closed = True
            pending, self._pending = list(self._pending.values()), {}
            streams, self._streams = list(self._streams.values()), {}
            self._adds.clear()
        self._health.healthy = False
        error = EngineError(self._death())
        for future in pending:
            if not future.done():
                future.set_exception(error)
        TokenStream.push_all([(stream, error) for stream in streams])
