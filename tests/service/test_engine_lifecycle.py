"""Cancellation and deadlines free their slots; admission refuses before any work; drain finishes what is in flight."""

from __future__ import annotations

import asyncio
import dataclasses
import random
import threading
import time

import numpy as np
import pytest
from support.engine import QUESTIONS, add_scenes, run, settle, wait_running

from drivepi.model.generation import SamplingParams
from drivepi.model.preprocess import preprocess
from drivepi.service.engine import (
    Cancelled,
    DeadlineExceeded,
    Draining,
    EngineConfig,
    Overloaded,
    SceneNotFound,
)
from drivepi.service.engine.scene_cache import SceneEntry


def test_cancel_and_leaving_the_stream_free_their_slots(make_engine, engine_scenes, observer_class):
    observer = observer_class()
    engine = make_engine(EngineConfig(max_running=2), observer)
    add_scenes(engine, engine_scenes)
    endless = SamplingParams(max_new_tokens=1000, ignore_eos=True)

    async def main():
        await engine.prefix("scene-0")
        # stream.cancel() while iterating: the stream ends with Cancelled at the next step.
        stream = await engine.generate("scene-0", QUESTIONS[0], endless)
        seen = 0
        with pytest.raises(Cancelled):
            async for _event in stream:
                seen += 1
                if seen == 3:
                    stream.cancel()
        assert seen < 10
        await settle(engine)

        # Breaking out of `async for`: the iterator's cleanup cancels the sequence.
        stream = await engine.generate("scene-0", QUESTIONS[1], endless)
        async for _event in stream:
            break
        await settle(engine)

        # Cancelled while still queued (both slots taken): it never runs.
        running = [await engine.generate("scene-0", question, endless) for question in QUESTIONS[:2]]
        await wait_running(engine, 2)
        queued = await engine.generate("scene-0", QUESTIONS[2], endless)
        queued.cancel()
        with pytest.raises(Cancelled, match="queued"):
            await queued.collect()
        for stream in running:
            stream.cancel()
        await settle(engine)
        # Both slots are free again.
        results = await asyncio.gather(*(engine.answer("scene-0", q, SamplingParams(max_new_tokens=3)) for q in QUESTIONS[:2]))
        return results, await settle(engine)

    results, stats = run(main())
    assert all(result.finish_reason in ("length", "eos_token") for result in results)
    assert observer.cancels == ["decode"] * 5  # cancel(), break, the queued one, the two running ones
    assert stats.running == 0


def test_deadlines_free_their_slots(make_engine, engine_scenes, observer_class):
    observer = observer_class()
    # Prefills wait 300 ms for company, so a short deadline passes while one is still queued.
    engine = make_engine(EngineConfig(max_running=2, max_batch_wait_ms=300), observer)
    add_scenes(engine, engine_scenes)

    async def main():
        await engine.prefix("scene-0")
        stream = await engine.generate("scene-0", QUESTIONS[0], SamplingParams(max_new_tokens=1000, ignore_eos=True),
                                       deadline=time.monotonic() + 0.5)
        seen = 0
        with pytest.raises(DeadlineExceeded):
            async for _event in stream:
                seen += 1
        assert seen < 1000
        # Already past its deadline: dropped from the queue, never run.
        with pytest.raises(DeadlineExceeded, match="queued"):
            await engine.answer("scene-0", QUESTIONS[1], deadline=time.monotonic() - 1)
        with pytest.raises(DeadlineExceeded, match="queued"):
            await engine.prefix("scene-1", deadline=time.monotonic() - 1)
        # A shared prefill keeps its most patient caller's deadline: the hasty one does not fail the other.
        hasty, patient = await asyncio.gather(engine.prefix("scene-2", deadline=time.monotonic() + 0.1),
                                              engine.prefix("scene-2"))
        assert hasty is patient
        await settle(engine)
        result = await engine.answer("scene-1", QUESTIONS[1], SamplingParams(max_new_tokens=3))
        return result, await settle(engine)

    result, stats = run(main())
    assert result.finish_reason in ("length", "eos_token")
    assert observer.rejections.count("deadline_exceeded") == 3
    assert stats.running == 0


def test_stress_with_random_cancels_leaves_the_engine_clean(
        make_engine, model, scene_builder, reference_prefixes, observer_class):
    scenes = {f"stress-{seed}": scene_builder(10 + seed) for seed in range(6)}
    grid = model.config.occupancy_grid
    dense_bytes = int(np.prod(grid)) * (1 + 2 * 2)  # uint8 labels + float16 flow (x, y)
    scene_bytes = SceneEntry(preprocess([scenes["stress-0"]], model.config)).scene_bytes
    # (a prefix's size without the head maps a reference answer may have left on it: the cache sheds those)
    entry_bytes = scene_bytes + dataclasses.replace(reference_prefixes["scene-0"], heads=None).nbytes
    # Room for one scene with its dense heads and two more with prefixes: six scenes must evict.
    config = EngineConfig(max_running=8, max_batch_wait_ms=10, cache_bytes=entry_bytes * 3 + dense_bytes)
    observer = observer_class()
    engine = make_engine(config, observer)
    add_scenes(engine, scenes)

    async def client(index: int) -> str:
        rng = random.Random(index)
        await asyncio.sleep(rng.uniform(0, 0.6))
        scene_id = rng.choice(list(scenes))
        action = rng.choice(["finish", "finish", "cancel", "break", "deadline", "occupancy"])
        for _attempt in range(4):
            try:
                if action == "occupancy":
                    labels, _flow = await engine.occupancy(scene_id)
                    assert labels.shape == tuple(grid)
                    return "ok"
                params = SamplingParams(max_new_tokens=rng.randint(3, 16), temperature=rng.choice([0.0, 0.8]), seed=index)
                deadline = time.monotonic() + rng.uniform(0.05, 0.4) if action == "deadline" else None
                stream = await engine.generate(scene_id, rng.choice(QUESTIONS), params, deadline)
                seen = 0
                async for _event in stream:
                    seen += 1
                    if action == "cancel" and seen == 2:
                        stream.cancel()
                    if action == "break" and seen == 2:
                        return "left"
                return "ok"
            except SceneNotFound:
                engine.add_scene(scene_id, scenes[scene_id])  # evicted: upload again, as a client would
            except (Cancelled, DeadlineExceeded) as exc:
                return type(exc).__name__
        return "gave up"

    async def main():
        outcomes = await asyncio.gather(*(client(i) for i in range(30)))
        stats = await settle(engine)
        return outcomes, stats

    outcomes, stats = run(main(), timeout=120)
    assert set(outcomes) <= {"ok", "left", "Cancelled", "DeadlineExceeded"}, outcomes
    assert "Cancelled" in outcomes and "left" in outcomes
    assert stats.running == 0 and stats.queue_depths == {"prefill": 0, "occupancy": 0, "trajectory": 0, "decode": 0}
    assert stats.healthy and engine.is_alive
    assert not engine._inflight  # no shared prefill or heads future left behind
    assert engine.cache.evictions > 0
    assert observer.cache_events.count("eviction") == engine.cache.evictions
    engine.cache.refresh()
    assert engine.cache.nbytes <= engine.cache.max_bytes
    assert stats.cache_bytes <= engine.cache.max_bytes


def test_overload_is_refused_at_once_before_any_work(make_engine, engine_scenes, scene_builder, observer_class):
    observer = observer_class()
    # One worker for everything, so holding its prefill holds the decode queue too.
    engine = make_engine(EngineConfig(max_queue=2, max_batch_size=1, max_batch_wait_ms=0, max_running=1,
                                      background_lane=False), observer)
    add_scenes(engine, engine_scenes)
    engine.add_scene("scene-extra", scene_builder(99))
    gate, entered = threading.Event(), threading.Event()
    prefilled: list[str] = []
    prefill = engine.runner.prefill

    def gated_prefill(items):
        prefilled.extend(item.scene_id for item in items)
        entered.set()
        gate.wait(timeout=30)
        return prefill(items)

    async def main():
        await engine.prefix("scene-3")  # cached before the worker is held up
        prefilled.clear()
        engine.runner.prefill = gated_prefill
        try:
            first = asyncio.ensure_future(engine.prefix("scene-0"))
            assert await asyncio.to_thread(entered.wait, 10)  # the worker is busy with scene-0
            queued = [asyncio.ensure_future(engine.prefix(scene_id)) for scene_id in ("scene-1", "scene-2")]
            await asyncio.sleep(0)  # both reach the prefill queue, which is now full
            streams = [await engine.generate("scene-3", question) for question in QUESTIONS[:2]]
            assert engine.stats().queue_depths == {"prefill": 2, "occupancy": 0, "trajectory": 0, "decode": 2}

            with pytest.raises(Overloaded, match="prefill queue is full") as refused:
                await engine.prefix("scene-extra")
            with pytest.raises(Overloaded, match="decode queue is full"):
                await engine.generate("scene-3", QUESTIONS[2])
            # Refused while the worker was still held up: at once, not after the work ahead of them.
            assert not gate.is_set()
        finally:
            gate.set()
        await asyncio.gather(first, *queued)
        results = await asyncio.gather(*(stream.collect() for stream in streams))
        return refused.value, results

    refused, results = run(main())
    # Refused while the worker was still held up, so nothing was computed for them (no wall-clock bound:
    # on a shared CPU that would test the machine, not the engine).
    assert refused.retry_after > 0
    assert prefilled == ["scene-0", "scene-1", "scene-2"]
    assert observer.rejections == ["overloaded", "overloaded"]
    assert len(results) == 2
    assert engine.is_alive


def test_unknown_scenes_and_repeated_uploads(make_engine, engine_scenes):
    engine = make_engine()
    assert engine.add_scene("scene-0", engine_scenes["scene-0"]) is True
    assert engine.add_scene("scene-0", engine_scenes["scene-0"]) is False
    with pytest.raises(SceneNotFound, match="upload it again"):
        run(engine.prefix("no-such-scene"))
    with pytest.raises(SceneNotFound):
        run(engine.answer("no-such-scene", QUESTIONS[0]))


def test_drain_refuses_new_work_and_finishes_what_is_in_flight(
        make_engine, engine_scenes, reference_answer, observer_class):
    observer = observer_class()
    engine = make_engine(EngineConfig(max_running=2, max_batch_wait_ms=0), observer)
    add_scenes(engine, engine_scenes)
    params = [SamplingParams(max_new_tokens=n) for n in (12, 8, 10)]

    async def main():
        await engine.prefix("scene-1")
        streams = [await engine.generate("scene-1", QUESTIONS[i], p) for i, p in enumerate(params)]
        await wait_running(engine, 2)  # the third waits for a slot
        pending_prefix = asyncio.ensure_future(engine.prefix("scene-2"))
        await asyncio.sleep(0)
        drain = asyncio.ensure_future(engine.drain(timeout=60))
        await asyncio.sleep(0)  # drain() has stopped admission
        assert engine.is_draining
        with pytest.raises(Draining):
            await engine.generate("scene-1", QUESTIONS[3])
        with pytest.raises(Draining):
            await engine.prefix("scene-3")
        with pytest.raises(Draining):
            engine.add_scene("scene-new", engine_scenes["scene-0"])
        results = await asyncio.gather(*(stream.collect() for stream in streams))
        prefix = await pending_prefix
        return results, prefix, await drain

    results, prefix, drained = run(main())
    for i, (result, p) in enumerate(zip(results, params)):
        assert result.token_ids == reference_answer("scene-1", QUESTIONS[i], p).token_ids
    assert prefix.length > 0
    assert drained is True
    assert not engine.is_alive
    assert observer.rejections.count("draining") == 2  # the two refused submissions (add_scene refuses directly)


def test_head_maps_a_question_leaves_on_its_prefix_are_counted_in_the_cache(make_engine, engine_scenes):
    """A question (or a plan) leaves its scene's head maps on the prefix after the cache counted the entry
    (DrivePI.head_inputs): the engine recounts after joins and plans, so its bound and its figure hold."""
    engine = make_engine()
    engine.add_scene("s", engine_scenes["scene-1"])
    run(engine.answer("s", QUESTIONS[0], SamplingParams(max_new_tokens=2)))
    entry = engine.entry("s")
    assert entry.prefix.heads is not None  # the question's maps stay with the scene…
    assert engine.stats().cache_bytes == entry.nbytes  # …and are counted
