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
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

from drivepi.clients.wire import Scene
from drivepi.model.drivepi import DrivePI, PrefixState
from drivepi.model.generation import GenerationResult, SamplingParams, SequenceText, TokenSampler, sample_rows
from drivepi.model.grounding import AnswerWriter, RowFacts, SceneAccount
from drivepi.model.preprocess import SceneBatch, preprocess
from drivepi.model.prompts import CAPTION_QUESTION

from .config import EngineConfig
from .errors import BatchFailed, DeadlineExceeded, Draining, EngineError, SceneNotFound
from .observer import EngineObserver
from .requests import OccupancyItem, PrefillItem, Sequence, TokenEvent, TokenStream, TrajectoryItem, WorkItem
from .runner import ModelRunner
from .scene_cache import SceneCache, SceneEntry, SceneMaps
from .scheduler import Scheduler, StepPlan

log = logging.getLogger("drivepi.engine")
LANES = ("decode", "background")
GIL_SWITCH_INTERVAL_S = 0.0005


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

        setattr(self, name, call)  # kept: hooks run per token, so the wrapper is built once per hook
        return call


class Engine:
    def __init__(self, model: DrivePI, config: EngineConfig = EngineConfig(), observer: EngineObserver | None = None) -> None:
        self.model = model
        self.config = config
        self.observer = _SafeObserver(observer or EngineObserver())
        self.cache = SceneCache(config.cache_bytes, on_event=self.observer.on_cache)
        self.scheduler = Scheduler(config)
        self.runner = ModelRunner(model)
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
        # The lanes and the server's event loop share the GIL, and a decode step drops it in each of its ~1600
        # torch ops: with Python's 5 ms switch interval, a thread that takes it meanwhile may keep it that long
        # (a third of a step). Measured through HTTP at 32 concurrent: 0.5 ms gives +7 % tokens/s.
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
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
            running = len(self.scheduler.running)
        return EngineStats(depths, running, self.cache.nbytes, len(self.cache), self.is_alive)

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
                busy = self.is_alive and (self.scheduler.has_work() or any(self._taken.values()))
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
        if self.has_scene(scene_id):
            return False
        num_points = 0 if scene.lidar_points is None else len(scene.lidar_points)
        return self.add_batch(scene_id, preprocess([scene], self.model.config), num_points, len(scene.cameras),
                              images=tuple((camera.name, camera.image) for camera in scene.cameras))

    def add_batch(self, scene_id: str, batch: SceneBatch, num_points: int, num_cameras: int,
                  images: tuple[tuple[str, bytes], ...] = (), created: float | None = None) -> bool:
        """Register an already preprocessed scene; False if it was known."""
        if self.scheduler.is_draining:
            raise Draining("the server is shutting down; retry on another replica")
        if self.has_scene(scene_id):
            return False
        entry = SceneEntry(batch, num_points, num_cameras, time.time() if created is None else created, images=images)
        self.cache.put(scene_id, entry)
        return True

    def has_scene(self, scene_id: str) -> bool:
        return self.cache.get(scene_id, count=False) is not None

    async def delete_scene(self, scene_id: str) -> bool:
        """Forget a scene; False if it was not cached."""
        return self.cache.delete(scene_id)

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
        maps = await self._maps(scene_id, deadline)
        return maps.labels, maps.flow

    async def agents(self, scene_id: str, deadline: float | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The object head's agents float32 [K, 11] (``heads.AGENT_FIELDS``, strongest first) and its calibrated
        counts per class float32 [C], as the scene's captions state them (None without them); drawn with the
        occupancy on the background lane and cached with it."""
        maps = await self._maps(scene_id, deadline)
        return maps.agents, maps.counts

    async def _maps(self, scene_id: str, deadline: float | None) -> SceneMaps:
        prefix = await self.prefix(scene_id, deadline)
        entry = self.entry(scene_id)
        if entry.maps is not None:
            return entry.maps
        item = OccupancyItem(scene_id=scene_id, prefix=prefix, deadline=deadline)
        return await self._shared(("occupancy", scene_id), item)

    async def trajectory(self, scene_id: str, num_samples: int = 1, seed: int | None = None,
                         deadline: float | None = None) -> np.ndarray:
        """Trajectory samples [S, 6, 2], cumulative ego-frame metres."""
        if num_samples < 1:
            raise ValueError("samples: must be at least 1")
        prefix = await self.prefix(scene_id, deadline)
        item = TrajectoryItem(scene_id=scene_id, prefix=prefix, num_samples=num_samples, seed=seed, deadline=deadline)
        self._submit(item)
        return await asyncio.wrap_future(item.future)

    async def generate(self, scene_id: str, question: str, params: SamplingParams = SamplingParams(),
                       deadline: float | None = None, stream: TokenStream | None = None) -> TokenStream:
        """Start an answer; iterate the returned stream for tokens (its ``result`` holds the end). ``stream``: where
        the events go instead of a new stream on the running loop (the engine core process's, to its socket)."""
        question_ids = self.model.layout.question_ids(question)
        limit = self.model.config.text_config.max_position_embeddings
        submitted = time.monotonic()
        prefix = await self.prefix(scene_id, deadline)
        if prefix.length + len(question_ids) + params.max_new_tokens > limit:
            raise ValueError(f"question: {len(question_ids)} tokens plus max_new_tokens exceed the {limit}-token context")
        stream = stream or TokenStream(asyncio.get_running_loop())
        sequence = Sequence(scene_id=scene_id, prefix=prefix, question_ids=question_ids, params=params,
                            stream=stream, deadline=deadline, submitted=submitted)
        stream.sequence = sequence
        self._submit(sequence)
        if question.strip() == CAPTION_QUESTION and self.config.background_lane:
            # A caption writes the dense heads' account of the surroundings: run them on the background lane
            # now, or the decode lane computes the whole map mid-answer and every stream waits for it.
            self._speculate(self.occupancy(scene_id, deadline))
        return stream

    @staticmethod
    def _speculate(work) -> None:
        task = asyncio.ensure_future(work)
        task.add_done_callback(lambda t: t.cancelled() or t.exception())  # its failure is the caption's to meet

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

    def _loop(self, lane: str | None) -> None:
        # The background lane queues its kernels on a stream of its own, beside the decode lane's.
        stream = torch.cuda.Stream(self.model.device) if lane == "background" and self.model.device.type == "cuda" else None
        scheduler = self.scheduler
        try:
            with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
                while True:
                    with self._wake:
                        while not self._stopping and not scheduler.has_work(lane):
                            self._wake.wait()
                        if self._stopping:
                            break
                        due = scheduler.prefill_due_in(time.monotonic())
                        only_waiting_prefill = (due is not None and due > 0 and not scheduler.queues["occupancy"]
                                                and not scheduler.queues["trajectory"]
                                                and (lane == "background" or not scheduler.has_work("decode")))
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
        """One step of ``lane`` (decode, background; None: both): the scheduler plans it, the runner runs it,
        :meth:`_postprocess` samples, emits and writes back."""
        now = self._step_started[lane] = time.monotonic()
        with self._lock:
            plan = self.scheduler.schedule(lane, now)
            self._taken[lane] = plan.taken
        self._report_dropped(plan)
        if plan.prefills:
            self._run_prefill(plan.prefills)
        if plan.occupancy:
            self._run_occupancy(plan.occupancy)
        if plan.trajectories:
            self._run_trajectories(plan.trajectories)
        if plan.joiners:
            self._join(plan.joiners)
        if plan.decode and self.runner.rows:
            self._decode_step()
        with self._lock:
            self._taken[lane] = []
        self._step_started[lane] = None

    def _report_dropped(self, plan: StepPlan) -> None:
        for item, error in plan.dropped:
            if isinstance(error, DeadlineExceeded):
                self.observer.on_rejection(error.kind)
            else:
                self.observer.on_cancel(self.scheduler.kind_of(item))
            item.fail(error)
        running = [item for item, _ in plan.dropped if isinstance(item, Sequence)]
        if running:
            self.runner.release(running)

    def _started(self, kind: str, items: list[WorkItem]) -> float:
        started = time.monotonic()
        for item in items:
            item.started = started
            self.observer.on_queue_time(kind, started - item.submitted)
        return started

    def _run_prefill(self, items: list[PrefillItem]) -> None:
        started = self._started("prefill", items)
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

    def _run_occupancy(self, items: list[OccupancyItem]) -> None:
        started = self._started("occupancy", items)
        try:
            results = self.runner.occupancy(items)
        except Exception as exc:
            log.exception("occupancy batch failed")
            for item in items:
                item.fail(BatchFailed(f"occupancy heads failed: {exc}"))
            return
        self.observer.on_batch("occupancy", len(items), time.monotonic() - started)
        for item, maps in zip(items, results):
            entry = self.cache.get(item.scene_id, count=False)
            if entry is not None:
                entry.maps = maps
        self.cache.refresh()
        for item, maps in zip(items, results):
            item.resolve(maps)

    def _run_trajectories(self, items: list[TrajectoryItem]) -> None:
        started = self._started("trajectory", items)
        plans: list[np.ndarray | Exception] = []
        for item in items:
            try:
                plans.append(self.runner.plan(item))
            except Exception as exc:
                log.exception("planning failed")
                plans.append(exc)
        self.cache.refresh()  # the plans left their scenes' head maps on the prefixes: counted before answering
        self.observer.on_batch("trajectory", len(items), time.monotonic() - started)
        for item, plan in zip(items, plans):
            if isinstance(plan, Exception):
                item.fail(BatchFailed(f"trajectory head failed: {plan}"))
            else:
                item.resolve(plan)

    def _join(self, joiners: list[Sequence]) -> None:
        self._join_batch(joiners, self._started("decode", joiners))

    def _join_batch(self, joiners: list[Sequence], started: float) -> None:
        """The joiners' questions in one batch; if it fails, each alone, so only a bad one fails."""
        try:
            logits, facts = self.runner.join(joiners)
        except Exception as exc:
            if len(joiners) > 1:
                for sequence in joiners:
                    self._join_batch([sequence], started)
                return
            log.exception("question prefill failed")
            joiners[0].fail(BatchFailed(f"question prefill failed: {exc}"))
            with self._lock:
                self.scheduler.finish(joiners)
            return
        self.cache.refresh()  # the questions left their scenes' head maps on the prefixes
        for sequence, row_facts in zip(joiners, facts):
            self._prepare(sequence, row_facts)
        self.observer.on_batch("prefill_question", len(joiners), time.monotonic() - started)
        # The first tokens come from the question forward itself.
        self.observer.on_tokens(len(joiners))
        self._postprocess(joiners, logits)

    def _prepare(self, sequence: Sequence, facts: RowFacts) -> None:
        model = self.model
        sequence.sampler = TokenSampler(sequence.params)
        sequence.text = SequenceText(model.tokenizer, sequence.params, model.layout.stop_ids)
        sequence.writer = AnswerWriter(model.tokenizer, facts, describe=lambda: self._account(sequence))

    def _account(self, sequence: Sequence) -> SceneAccount:
        """A caption's account of the scene for the decode lane: what the background lane's occupancy run left with the
        scene (a caption asks for it when submitted, so it is usually there), waiting for that run if it is
        under way, else the dense heads here (the whole map: ~0.3 s on the tiny preset's CPU)."""
        entry = self.cache.get(sequence.scene_id, count=False)
        if entry is None or entry.maps is None:
            with self._lock:
                running = self._inflight.get(("occupancy", sequence.scene_id))
            if running is not None and self.config.background_lane:
                with contextlib.suppress(Exception):  # a failed run: compute it here instead
                    running.future.result(timeout=self.config.stall_timeout_s or None)
                entry = self.cache.get(sequence.scene_id, count=False)
        if entry is not None and entry.maps is not None:
            return entry.maps.account
        return self.model.describe_scene(sequence.prefix)

    def _decode_step(self) -> None:
        sequences = list(self.runner.rows)
        started = time.monotonic()
        try:
            logits = self.runner.decode()
        except Exception as exc:
            log.exception("decode step failed")
            for sequence in sequences:
                sequence.fail(BatchFailed(f"decode step failed: {exc}"))
            with self._lock:
                self.scheduler.finish(sequences)
            self.runner.clear()
            return
        self.observer.on_batch("decode", len(sequences), time.monotonic() - started)
        self.observer.on_tokens(len(sequences))
        self._postprocess(sequences, logits)

    def _postprocess(self, sequences: list[Sequence], logits: torch.Tensor) -> None:
        """Pick each sequence's token (the heads' written ones, else sampled in one batch), emit the step's
        events with one hop to the event loop, and write back: ended sequences leave the running set and
        free their rows."""
        now = time.monotonic()
        tokens = self._pick_tokens(sequences, logits)
        outbox: list = []
        ended = [s for s, token in zip(sequences, tokens) if not self._accept(s, token, now, outbox)]
        TokenStream.push_all(outbox)
        if ended:
            with self._lock:
                self.scheduler.finish(ended)
            self.runner.release(ended)

    def _pick_tokens(self, sequences: list[Sequence], logits: torch.Tensor) -> list[int | BaseException]:
        tokens: list[int | BaseException | None] = [s.writer.forced() for s in sequences]
        rows = [i for i, token in enumerate(tokens) if token is None]
        if not rows:
            return tokens
        constrained = [sequences[i].writer.constrain(logits[i]) for i in rows]
        picked = torch.stack(constrained) if any(c is not logits[i] for c, i in zip(constrained, rows)) else logits[rows]
        samplers = [sequences[i].sampler for i in rows]
        try:
            chosen = sample_rows(samplers, picked)
        except Exception:  # e.g. NaN logits under top-p: find the row at fault, the others still get their token
            chosen = []
            for sampler, row_logits in zip(samplers, picked):
                try:
                    chosen.append(sampler.sample(row_logits))
                except Exception as exc:
                    log.exception("sampling failed")
                    chosen.append(exc)
        for i, token in zip(rows, chosen):
            tokens[i] = token
        return tokens

    def _accept(self, sequence: Sequence, token: int | BaseException, now: float, outbox: list) -> bool:
        """Take one token; False once the sequence is finished (result or error sent)."""
        text = sequence.text
        try:
            if isinstance(token, BaseException):
                raise token
            index = len(text.token_ids)
            piece = text.add(token)
            sequence.writer.observe(text.text)
        except Exception as exc:
            log.exception("sampling failed")
            sequence.emit(BatchFailed(f"sampling failed: {exc}"), outbox)
            return False
        if text.finish_reason != "eos_token":
            sequence.emit(TokenEvent(index, token, piece), outbox)
            if index == 0:
                self.observer.on_first_token(now - sequence.submitted)
            else:
                self.observer.on_inter_token(now - sequence.last_token_time)
        sequence.last_token, sequence.last_token_time = token, now
        if text.finish_reason is None:
            return True
        prompt_tokens = sequence.prefix.length + len(sequence.question_ids)
        sequence.emit(GenerationResult(text.text, text.token_ids, text.finish_reason, prompt_tokens), outbox)
        return False

    def _fail_everything(self, error: EngineError) -> None:
        with self._lock:
            queued = self.scheduler.take_everything()
            # Taken by the step that died, or shared work whose item is out of every queue: fail them too,
            # or their callers wait until their deadline (an await on a prefix has none).
            taken = [*(item for items in self._taken.values() for item in items), *self._inflight.values()]
        for item in [*queued, *taken]:
            item.fail(error)
        self.runner.clear()
