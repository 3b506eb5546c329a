"""The engine: worker threads own the model; callers submit work and await futures or token streams.

Two lanes, each a thread looping ``step(lane)``: the **decode** lane takes the sequences that join and
runs one decode step for every running sequence; the **background** lane runs prefill and dense-heads
batches beside it, so a scene upload or a trajectory never stops the running answers for the length
of its forward (torch releases the GIL inside its ops; on CUDA the background lane has its own stream).
With ``EngineConfig(background_lane=False)`` one thread does both, prefill and heads first. An
exception inside a batch fails that batch's requests only; an exception in a loop itself marks the
engine unhealthy (``/livez`` then says so, and the orchestrator restarts the process).

Example::

    engine = Engine(load_default(), EngineConfig(max_running=32))
    engine.start()
    engine.add_scene(scene_id, scene)
    stream = await engine.generate(scene_id, "What is the safe action of the ego car?")
    async for event in stream: print(event.text, end="")
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

from drivepi.clients.wire import Scene
from drivepi.model.drivepi import DrivePI, PrefixState
from drivepi.model.generation import GenerationResult, SamplingParams, SequenceText, TokenSampler
from drivepi.model.grounding import AnswerWriter
from drivepi.model.preprocess import preprocess

from .errors import BatchFailed, DeadlineExceeded, Draining, EngineError, SceneNotFound
from .observer import EngineObserver
from .requests import HeadsItem, PrefillItem, Sequence, TokenEvent, TokenStream, WorkItem
from .runner import DecodeBatch, ModelRunner
from .scene_cache import SceneCache, SceneEntry
from .scheduler import EngineConfig, Scheduler

log = logging.getLogger("drivepi.engine")
LANES = ("decode", "background")


@dataclass
class EngineStats:
    queue_depths: dict[str, int]
    running: int
    cache_bytes: int
    cache_entries: int
    healthy: bool


class _SafeObserver:
    """Calls the observer's hooks, logging (never raising) what a hook throws."""

    def __init__(self, observer: EngineObserver) -> None:
        self._observer = observer

    def __getattr__(self, name: str):
        hook = getattr(self._observer, name)

        def call(*args: object) -> None:
            try:
                hook(*args)
            except Exception:  # a metrics bug must not break serving
                log.exception("observer hook %s failed", name)

        return call


class Engine:
    def __init__(self, model: DrivePI, config: EngineConfig = EngineConfig(), observer: EngineObserver | None = None) -> None:
        self.model = model
        self.config = config
        self.observer = _SafeObserver(observer or EngineObserver())
        self.cache = SceneCache(config.cache_bytes, on_event=self.observer.on_cache)
        self.scheduler = Scheduler(config)
        self.runner = ModelRunner(model)
        self.batch = DecodeBatch()
        self.healthy = True
        self.fatal_error: BaseException | None = None
        self._inflight: dict[tuple[str, str], WorkItem] = {}  # shared prefill / dense heads work by key
        self.lanes: tuple[str | None, ...] = LANES if config.background_lane else (None,)
        # What each lane's step took from the queues (failed too if a loop dies), and when its step began.
        self._taken: dict[str | None, list[WorkItem]] = {lane: [] for lane in self.lanes}
        self._step_started: dict[str | None, float | None] = dict.fromkeys(self.lanes)
        self._lock = threading.Lock()  # guards the scheduler's queues and _inflight
        self._wake = threading.Condition(self._lock)
        self._stopping = False
        self._threads: list[threading.Thread] = []

    # -------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self._threads = [threading.Thread(target=self._loop, args=(lane,), name=f"drivepi-engine-{lane or 'all'}",
                                          daemon=True) for lane in self.lanes]
        for thread in self._threads:
            thread.start()

    @property
    def is_alive(self) -> bool:
        return self.healthy and bool(self._threads) and all(thread.is_alive() for thread in self._threads)

    @property
    def stalled_for(self) -> float:
        """Seconds the longest step in progress has run past ``stall_timeout_s`` (0 when none has)."""
        limit = self.config.stall_timeout_s
        started = [t for t in self._step_started.values() if t is not None]
        if not started or not limit:
            return 0.0
        return max(0.0, time.monotonic() - min(started) - limit)

    @property
    def is_draining(self) -> bool:
        return self.scheduler.is_draining

    def stats(self) -> EngineStats:
        with self._lock:
            depths = self.scheduler.depths()
        return EngineStats(depths, len(self.batch), self.cache.nbytes, len(self.cache), self.is_alive)

    async def drain(self, timeout: float = 30.0) -> bool:
        """Stop admitting, let queued and running work finish (up to ``timeout``), then stop the worker."""
        with self._wake:
            self.scheduler.is_draining = True
            self._wake.notify_all()
        deadline = time.monotonic() + timeout
        while True:  # checked at least once, so a zero timeout still reports correctly
            with self._lock:
                # What a step has taken out of the queues is in neither: a joiner between its queue and
                # the batch would otherwise look idle, and the worker would stop under it.
                busy = self.is_alive and (self.scheduler.has_work(len(self.batch)) or any(self._taken.values()))
            if not busy or time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.01)
        self.stop()
        return not busy

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=10)

    # -------------------------------------------------------------------------------- public API

    def add_scene(self, scene_id: str, scene: Scene) -> bool:
        """Register a decoded scene, preprocessing it in the calling thread (call it off the event loop).

        Returns False if the scene was already known (uploads are idempotent). Raises WireError for an
        image that does not decode.
        """
        if self.scheduler.is_draining:
            raise Draining("the server is shutting down; retry on another replica")
        if self.cache.get(scene_id, count=False) is not None:
            return False
        num_points = 0 if scene.lidar_points is None else len(scene.lidar_points)
        entry = SceneEntry(preprocess([scene], self.model.config), num_points, len(scene.cameras), time.time(),
                           images=tuple((camera.name, camera.image) for camera in scene.cameras))
        self.cache.put(scene_id, entry)
        return True

    def entry(self, scene_id: str) -> SceneEntry:
        entry = self.cache.get(scene_id)
        if entry is None:
            raise SceneNotFound(f"scene {scene_id} is not cached here; upload it again (POST /v1/scenes)")
        return entry

    async def prefix(self, scene_id: str, deadline: float | None = None) -> PrefixState:
        """The scene's prefix state, computing it (once, however many ask) if it is not cached."""
        entry = self.entry(scene_id)
        if entry.prefix is not None:
            return entry.prefix
        item = PrefillItem(scene_id=scene_id, batch=entry.batch, deadline=deadline)
        return await self._shared(("prefill", scene_id), item)

    async def occupancy(self, scene_id: str, deadline: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(labels uint8 [X,Y,Z], flow float16 [X,Y,Z,2]), cached with the scene after the first call."""
        prefix = await self.prefix(scene_id, deadline)
        entry = self.entry(scene_id)
        if entry.occupancy is not None:
            return entry.occupancy, entry.flow
        item = HeadsItem(scene_id=scene_id, prefix=prefix, deadline=deadline)
        return await self._shared(("heads", scene_id), item)

    async def trajectory(self, scene_id: str, num_samples: int = 1, seed: int | None = None,
                         deadline: float | None = None) -> np.ndarray:
        """Trajectory samples [S, 6, 2], cumulative ego-frame metres."""
        if num_samples < 1:
            raise ValueError("samples: must be at least 1")
        prefix = await self.prefix(scene_id, deadline)
        item = HeadsItem(scene_id=scene_id, prefix=prefix, num_samples=num_samples, seed=seed, deadline=deadline)
        self._submit(item)
        return await asyncio.wrap_future(item.future)

    async def generate(self, scene_id: str, question: str, params: SamplingParams = SamplingParams(),
                       deadline: float | None = None) -> TokenStream:
        """Start an answer; iterate the returned stream for tokens (its ``result`` holds the end)."""
        question_ids = self.model.layout.question_ids(question)
        limit = self.model.config.text_config.max_position_embeddings
        submitted = time.monotonic()
        prefix = await self.prefix(scene_id, deadline)
        if prefix.length + len(question_ids) + params.max_new_tokens > limit:
            raise ValueError(f"question: {len(question_ids)} tokens plus max_new_tokens exceed the {limit}-token context")
        stream = TokenStream(asyncio.get_running_loop())
        sequence = Sequence(scene_id=scene_id, prefix=prefix, question_ids=question_ids, params=params,
                            stream=stream, deadline=deadline, submitted=submitted)
        stream.sequence = sequence
        self._submit(sequence)
        return stream

    async def answer(self, scene_id: str, question: str, params: SamplingParams = SamplingParams(),
                     deadline: float | None = None) -> GenerationResult:
        return await (await self.generate(scene_id, question, params, deadline)).collect()

    # -------------------------------------------------------------------------------- submission

    def _submit(self, item: WorkItem) -> None:
        with self._wake:
            self._submit_locked(item)

    async def _shared(self, key: tuple[str, str], item: WorkItem):
        """Submit ``item`` unless identical work is already in flight; everyone awaits one future."""
        with self._lock:
            shared = self._inflight.get(key)
            if shared is None:
                self._submit_locked(item)
                shared = self._inflight[key] = item
                item.future.add_done_callback(lambda _f: self._forget(key))
            elif shared.deadline is not None:
                # Shared work keeps its most patient caller's deadline: a short one must not fail the others.
                shared.deadline = None if item.deadline is None else max(shared.deadline, item.deadline)
        # Shielded: one caller going away must not cancel work that others (and the cache) want.
        return await asyncio.shield(asyncio.wrap_future(shared.future))

    def _submit_locked(self, item: WorkItem) -> None:
        """Admit ``item`` (the caller holds the lock) or raise at once, before any expensive work."""
        if not self.is_alive:
            raise EngineError("the engine worker is not running")
        try:
            self.scheduler.admit(item)
        except EngineError as exc:
            self.observer.on_rejection(exc.kind)
            raise
        self._wake.notify_all()

    def _forget(self, key: tuple[str, str]) -> None:
        with self._lock:
            self._inflight.pop(key, None)

    # -------------------------------------------------------------------------------- worker

    def _has_work(self, lane: str | None) -> bool:
        scheduler = self.scheduler
        background = bool(scheduler.prefill or scheduler.heads)
        decode = bool(scheduler.waiting or len(self.batch))
        return {"background": background, "decode": decode}.get(lane, background or decode)

    def _loop(self, lane: str | None) -> None:
        # The background lane queues its kernels on a stream of its own, beside the decode lane's.
        stream = torch.cuda.Stream(self.model.device) if lane == "background" and self.model.device.type == "cuda" else None
        try:
            with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
                while True:
                    with self._wake:
                        while not self._stopping and not self._has_work(lane):
                            self._wake.wait()
                        if self._stopping:
                            break
                        due = self.scheduler.prefill_due_in(time.monotonic())
                        only_waiting_prefill = (due is not None and due > 0 and not self.scheduler.heads
                                                and (lane == "background" or not self._has_work("decode")))
                        if only_waiting_prefill:
                            self._wake.wait(timeout=due)
                    self.step(lane)
        except BaseException as exc:  # noqa: BLE001 - the worker must report any death
            log.exception("engine worker died")
            self.fatal_error = exc
            self.healthy = False
            with self._wake:
                self._stopping = True  # the other lane stops too: a half-dead engine must be restarted
                self._wake.notify_all()
            self._fail_everything(EngineError(f"the engine worker died: {exc}"))

    def step(self, lane: str | None = None) -> None:
        """One scheduling round of ``lane``: background — a prefill batch and a heads batch; decode — the
        joiners and one decode step; None — all of it, in that order."""
        now = self._step_started[lane] = time.monotonic()
        background, decode = lane in (None, "background"), lane in (None, "decode")
        with self._lock:
            prefills = self.scheduler.next_prefill(now) if background else []
            heads = self.scheduler.next_heads(now) if background else []
            joiners = self.scheduler.next_joiners(len(self.batch), now) if decode else []
            dropped = self.scheduler.drain_dropped()
            self._taken[lane] = [*prefills, *heads, *joiners]
        for item, error in dropped:
            if isinstance(error, DeadlineExceeded):
                self.observer.on_rejection(error.kind)
            else:
                self.observer.on_cancel(self.scheduler.kind_of(item))
            item.fail(error)
        if prefills:
            self._run_prefill(prefills)
        if heads:
            self._run_heads(heads)
        for sequence in joiners:
            self._join(sequence)
        if decode and len(self.batch):
            self._decode_step()
        with self._lock:
            self._taken[lane] = []
        self._step_started[lane] = None

    def _run_prefill(self, items: list[PrefillItem]) -> None:
        started = time.monotonic()
        for item in items:
            item.started = started
            self.observer.on_queue_time("prefill", started - item.submitted)
        try:
            states = self.runner.prefill(items)
        except Exception as exc:
            log.exception("prefill batch failed")
            for item in items:
                item.fail(BatchFailed(f"prefill failed: {exc}"))
            return
        self.observer.on_batch("prefill", len(items), time.monotonic() - started)
        for item, state in zip(items, states):
            entry = self.cache.get(item.scene_id, count=False)
            if entry is not None:
                entry.prefix = state
            item.resolve(state)
        self.cache.refresh()

    def _run_heads(self, items: list[HeadsItem]) -> None:
        started = time.monotonic()
        for item in items:
            item.started = started
            self.observer.on_queue_time("heads", started - item.submitted)
        dense = [item for item in items if item.num_samples == 0]
        try:
            if dense:
                for item, (labels, flow) in zip(dense, self.runner.dense_heads(dense)):
                    entry = self.cache.get(item.scene_id, count=False)
                    if entry is not None:
                        entry.occupancy, entry.flow = labels, flow
                    item.resolve((labels, flow))
        except Exception as exc:
            log.exception("heads batch failed")
            for item in dense:
                item.fail(BatchFailed(f"occupancy heads failed: {exc}"))
        for item in items:
            if item.num_samples:
                try:
                    item.resolve(self.runner.plan(item))
                except Exception as exc:
                    log.exception("planning failed")
                    item.fail(BatchFailed(f"trajectory head failed: {exc}"))
        self.observer.on_batch("heads", len(items), time.monotonic() - started)
        self.cache.refresh()

    def _join(self, sequence: Sequence) -> None:
        started = sequence.started = time.monotonic()
        self.observer.on_queue_time("decode", started - sequence.submitted)
        try:
            cache, logits, facts = self.runner.start(sequence)
            sequence.sampler = TokenSampler(sequence.params)
            sequence.text = SequenceText(self.model.tokenizer, sequence.params, self.model.layout.stop_ids)
            prefix = sequence.prefix
            sequence.writer = AnswerWriter(self.model.tokenizer, facts,
                                           describe=lambda: self.model.describe_surroundings(prefix))
            self.batch.add(sequence, cache)
        except Exception as exc:
            log.exception("question prefill failed")
            sequence.fail(BatchFailed(f"question prefill failed: {exc}"))
            return
        self.observer.on_batch("prefill_question", 1, time.monotonic() - started)
        # The first token comes from the question forward itself.
        self.observer.on_tokens(1)
        if not self._accept(sequence, logits, time.monotonic()):
            self.batch.keep([i for i, s in enumerate(self.batch.sequences) if s is not sequence])

    def _accept(self, sequence: Sequence, logits, now: float) -> bool:
        """Sample and emit one token; False once the sequence is finished (result or error sent)."""
        text = sequence.text
        try:
            token = sequence.writer.next(sequence.sampler, logits)
            index = len(text.token_ids)
            piece = text.add(token)
            sequence.writer.observe(text.text)
        except Exception as exc:  # e.g. NaN logits under top-p: this sequence fails, not the worker
            log.exception("sampling failed")
            sequence.fail(BatchFailed(f"sampling failed: {exc}"))
            return False
        if text.finish_reason != "eos_token":
            sequence.emit(TokenEvent(index, token, piece))
            if index == 0:
                self.observer.on_first_token(now - sequence.submitted)
            else:
                self.observer.on_inter_token(now - sequence.last_token_time)
        sequence.last_token, sequence.last_token_time = token, now
        if text.finish_reason is None:
            return True
        prompt_tokens = sequence.prefix.length + len(sequence.question_ids)
        sequence.emit(GenerationResult(text.text, text.token_ids, text.finish_reason, prompt_tokens))
        return False

    def _decode_step(self) -> None:
        now = time.monotonic()
        live = []
        for i, sequence in enumerate(self.batch.sequences):
            if sequence.cancelled:
                self.observer.on_cancel("decode")
                sequence.fail(sequence.cancel_error())  # a caller still iterating gets an end, not a hang
            elif sequence.is_expired(now):
                self.observer.on_rejection("deadline_exceeded")
                sequence.fail(DeadlineExceeded("the request deadline passed during generation"))
            else:
                live.append(i)
        if len(live) < len(self.batch):
            self.batch.keep(live)
        if not len(self.batch):
            return
        started = time.monotonic()
        try:
            logits = self.runner.decode(self.batch)
        except Exception as exc:
            log.exception("decode step failed")
            for sequence in self.batch.sequences:
                sequence.fail(BatchFailed(f"decode step failed: {exc}"))
            self.batch.clear()
            return
        finished = time.monotonic()
        self.observer.on_batch("decode", len(self.batch), finished - started)
        self.observer.on_tokens(len(self.batch))
        keep = [i for i, sequence in enumerate(self.batch.sequences) if self._accept(sequence, logits[i], finished)]
        if len(keep) < len(self.batch):
            self.batch.keep(keep)

    def _fail_everything(self, error: EngineError) -> None:
        with self._lock:
            queued = [*self.scheduler.prefill, *self.scheduler.heads, *self.scheduler.waiting]
            self.scheduler.prefill.clear()
            self.scheduler.heads.clear()
            self.scheduler.waiting.clear()
            # Taken by the step that died, or shared work whose item is out of every queue: fail them too,
            # or their callers wait until their deadline (an await on a prefix has none).
            taken = [*(item for items in self._taken.values() for item in items), *self._inflight.values()]
        for item in [*queued, *taken, *self.batch.sequences]:
            item.fail(error)
        self.batch.clear()
