"""The serving engine on the tiny preset (CPU).

Continuous batching gives the reference generator's tokens; seeded sampling ignores what else is in the
batch; cancellation and deadlines free their slots; admission refuses before any work; one failing
batch fails only its requests; a dead worker says so; drain finishes what is in flight; the observer
sees every event. The scheduler and the scene cache are also tested alone, without the model.
"""

from __future__ import annotations

import asyncio
import dataclasses
import random
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from drivepi.clients.wire import Scene
from drivepi.model.generation import SamplingParams
from drivepi.model.preprocess import preprocess
from drivepi.service.engine import (
    BatchFailed,
    Cancelled,
    DeadlineExceeded,
    Draining,
    EngineConfig,
    EngineError,
    EngineObserver,
    Overloaded,
    SceneNotFound,
)
from drivepi.service.engine.requests import HeadsItem, PrefillItem, Sequence
from drivepi.service.engine.scene_cache import SceneCache, SceneEntry
from drivepi.service.engine.scheduler import Scheduler

QUESTIONS = (
    "What is the safe action of the ego car?",
    "Is the position <OCC>(83, 99, 5)</OCC> occupied?",
    "Describe the driving scene.",
    "Predict the future 6-frame trajectory of the ego car in the last.",
)


def run(coroutine, timeout: float = 60.0):
    """Run one test coroutine on a fresh event loop; a hang fails the test instead of stalling the suite."""
    return asyncio.run(asyncio.wait_for(coroutine, timeout))


def add_scenes(engine, scenes: dict[str, Scene]) -> None:
    for scene_id, scene in scenes.items():
        engine.add_scene(scene_id, scene)


async def settle(engine, timeout: float = 10.0):
    """Wait until nothing is queued or running (a cancel is noticed at the worker's next step)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        stats = engine.stats()
        if stats.running == 0 and not any(stats.queue_depths.values()):
            return stats
        await asyncio.sleep(0.01)
    raise AssertionError(f"the engine did not settle: {engine.stats()}")


async def eventually(condition, timeout: float = 10.0) -> None:
    """Wait for ``condition()``: the worker reports some events just after resolving a request."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition never held"
        await asyncio.sleep(0.005)


async def wait_running(engine, count: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while engine.stats().running < count:
        assert time.monotonic() < deadline, f"{count} sequences never ran together: {engine.stats()}"
        await asyncio.sleep(0.005)


# ---------------------------------------------------------------------------------------------- correctness


def test_greedy_answers_under_continuous_batching_match_the_reference(
        make_engine, engine_scenes, reference_answer, observer_class):
    observer = observer_class()
    engine = make_engine(EngineConfig(max_running=6, max_batch_wait_ms=20), observer)
    add_scenes(engine, engine_scenes)
    scene_ids = list(engine_scenes)
    # 16 questions on 4 (uncached) scenes, arriving over ~0.5 s, leaving after 4…19 tokens; 6 slots.
    jobs = [
        (scene_ids[i % 4], QUESTIONS[(i // 4 + i) % 4], SamplingParams(max_new_tokens=4 + 3 * (i % 6)), 0.03 * i)
        for i in range(16)
    ]

    async def ask(scene_id, question, params, delay):
        await asyncio.sleep(delay)
        return await engine.answer(scene_id, question, params)

    async def main():
        return await asyncio.gather(*(ask(*job) for job in jobs))

    results = run(main())
    for (scene_id, question, params, _), result in zip(jobs, results):
        expected = reference_answer(scene_id, question, params)
        assert result.token_ids == expected.token_ids, (scene_id, question, params.max_new_tokens)
        assert (result.text, result.finish_reason, result.prompt_tokens) == \
            (expected.text, expected.finish_reason, expected.prompt_tokens)
    sizes = observer.batches["decode"]
    assert max(sizes) > 1 and len(set(sizes)) >= 3, f"sequences did not join and leave between steps: {sizes}"
    assert max(sizes) <= 6


def test_head_written_answers_through_the_engine_match_the_reference(make_engine, engine_scenes, reference_answer):
    """Whole answers whose numbers the heads write (trajectory, class velocity, caption), batched together."""
    engine = make_engine(EngineConfig(max_running=4))
    add_scenes(engine, engine_scenes)
    jobs = [
        ("scene-0", QUESTIONS[3], SamplingParams(max_new_tokens=120)),
        ("scene-1", QUESTIONS[3], SamplingParams(max_new_tokens=120, seed=4)),
        ("scene-2", "What object is occupying position <OCC>(104, 98, 3)</OCC>? If there is an object, please "
                    "provide its name and predict the velocity; otherwise, answer 'free'.", SamplingParams(max_new_tokens=40)),
        ("scene-3", QUESTIONS[2], SamplingParams(max_new_tokens=320)),
    ]

    async def main():
        return await asyncio.gather(*(engine.answer(*job) for job in jobs))

    for (scene_id, question, params), result in zip(jobs, run(main(), timeout=180)):
        assert result.token_ids == reference_answer(scene_id, question, params).token_ids, (scene_id, result.text)


def test_seeded_sampling_is_reproducible_and_independent_of_the_batch(make_engine, engine_scenes, reference_answer):
    engine = make_engine(EngineConfig(max_running=8))
    add_scenes(engine, engine_scenes)
    sampled = SamplingParams(max_new_tokens=12, temperature=0.9, top_p=0.95, seed=1234)
    expected = reference_answer("scene-1", QUESTIONS[2], sampled)

    async def main():
        alone = await engine.answer("scene-1", QUESTIONS[2], sampled)
        crowd = [
            engine.answer(scene_id, question, SamplingParams(max_new_tokens=6 + i, temperature=1.0, seed=i))
            for i, (scene_id, question) in enumerate(zip(["scene-0", "scene-1", "scene-2"] * 2, QUESTIONS * 2))
        ]
        together = await asyncio.gather(crowd[0], engine.answer("scene-1", QUESTIONS[2], sampled), *crowd[1:],
                                        engine.answer("scene-1", QUESTIONS[2], sampled))
        other_seed = await engine.answer("scene-1", QUESTIONS[2], dataclasses.replace(sampled, seed=99))
        return alone, together, other_seed

    alone, together, other_seed = run(main())
    assert alone.token_ids == expected.token_ids
    assert together[1].token_ids == expected.token_ids
    assert together[-1].token_ids == expected.token_ids
    assert other_seed.token_ids != expected.token_ids


# ---------------------------------------------------------------------------------------------- cancellation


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
    entry_bytes = scene_bytes + reference_prefixes["scene-0"].nbytes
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
    assert stats.running == 0 and stats.queue_depths == {"prefill": 0, "heads": 0, "decode": 0}
    assert stats.healthy and engine.is_alive
    assert not engine._inflight  # no shared prefill or heads future left behind
    assert engine.cache.evictions > 0
    assert observer.cache_events.count("eviction") == engine.cache.evictions
    engine.cache.refresh()
    assert engine.cache.nbytes <= engine.cache.max_bytes
    assert stats.cache_bytes <= engine.cache.max_bytes


# ---------------------------------------------------------------------------------------------- admission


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
            assert engine.stats().queue_depths == {"prefill": 2, "heads": 0, "decode": 2}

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


def test_answers_keep_streaming_while_a_prefill_and_heads_run_beside_them(make_engine, engine_scenes, reference_answer):
    """The background lane: a held prefill (and the heads behind it) does not stop the running answers."""
    engine = make_engine(EngineConfig(max_batch_size=1, max_batch_wait_ms=0))
    add_scenes(engine, engine_scenes)
    gate, entered = threading.Event(), threading.Event()
    prefill = engine.runner.prefill

    def held_prefill(items):
        entered.set()
        gate.wait(timeout=30)
        return prefill(items)

    params = SamplingParams(max_new_tokens=24, ignore_eos=True)

    async def main():
        await engine.prefix("scene-0")
        engine.runner.prefill = held_prefill
        try:
            upload = asyncio.ensure_future(engine.trajectory("scene-1"))  # a new scene's prefill, then its plan
            assert await asyncio.to_thread(entered.wait, 10)
            answer = await engine.answer("scene-0", QUESTIONS[3], params)  # runs to its end meanwhile
            assert not gate.is_set() and not upload.done()
        finally:
            gate.set()
        return answer, await upload

    answer, plan = run(main())
    assert answer.token_ids == reference_answer("scene-0", QUESTIONS[3], params).token_ids
    assert plan.shape == (1, 6, 2) and engine.is_alive


def test_concurrent_requests_for_an_uncached_scene_prefill_once(make_engine, engine_scenes, observer_class):
    observer = observer_class()
    engine = make_engine(EngineConfig(max_batch_wait_ms=20), observer)
    engine.add_scene("scene-2", engine_scenes["scene-2"])
    prefill_calls: list[list[str]] = []
    heads_calls: list[list[str]] = []
    prefill, dense_heads = engine.runner.prefill, engine.runner.dense_heads

    def counted_prefill(items):
        prefill_calls.append([item.scene_id for item in items])
        return prefill(items)

    def counted_heads(items):
        heads_calls.append([item.scene_id for item in items])
        return dense_heads(items)

    engine.runner.prefill, engine.runner.dense_heads = counted_prefill, counted_heads

    async def main():
        answers = [engine.answer("scene-2", question, SamplingParams(max_new_tokens=3)) for question in QUESTIONS * 2]
        occupancies = [engine.occupancy("scene-2") for _ in range(3)]
        prefixes = [engine.prefix("scene-2") for _ in range(3)]
        return await asyncio.gather(*answers, *occupancies, *prefixes)

    results = run(main())
    assert prefill_calls == [["scene-2"]]
    assert observer.batches["prefill"] == [1]
    assert heads_calls == [["scene-2"]]
    states = results[-3:]
    assert all(state is states[0] for state in states)
    labels = [labels for labels, _flow in results[8:11]]
    assert all(np.array_equal(labels[0], other) for other in labels)


# ---------------------------------------------------------------------------------------------- failures


def test_a_failing_batch_fails_only_its_requests(make_engine, engine_scenes, reference_answer):
    engine = make_engine(EngineConfig(max_running=3, max_batch_wait_ms=0))
    add_scenes(engine, engine_scenes)
    faults = {"prefill": 1, "decode": 1, "heads": 1}

    def faulty(name, call, when=lambda *args: True):
        def wrapper(*args):
            if faults[name] and when(*args):
                faults[name] -= 1
                raise RuntimeError(f"injected {name} fault")
            return call(*args)
        return wrapper

    runner = engine.runner
    runner.prefill = faulty("prefill", runner.prefill)
    runner.decode = faulty("decode", runner.decode, when=lambda batch: len(batch) == 3)
    runner.dense_heads = faulty("heads", runner.dense_heads)
    short = SamplingParams(max_new_tokens=6)

    async def main():
        with pytest.raises(BatchFailed, match="injected prefill fault"):
            await engine.prefix("scene-0")
        await engine.prefix("scene-0")  # a fresh batch: the failure is not cached
        # Three fill the slots and fail together in one decode step; the fourth, still queued, is unaffected.
        streams = [await engine.generate("scene-0", question, SamplingParams(max_new_tokens=40, ignore_eos=True))
                   for question in QUESTIONS[:3]]
        streams.append(await engine.generate("scene-0", QUESTIONS[3], short))
        answers = await asyncio.gather(*(stream.collect() for stream in streams), return_exceptions=True)
        # Dense heads fail; a trajectory in the same round does not.
        heads = await asyncio.gather(engine.occupancy("scene-0"), engine.trajectory("scene-0", 2, seed=0),
                                     return_exceptions=True)
        labels, _flow = await engine.occupancy("scene-0")
        return answers, heads, labels

    answers, heads, labels = run(main())
    for failed in answers[:3]:
        assert isinstance(failed, BatchFailed) and "injected decode fault" in str(failed)
    assert answers[3].token_ids == reference_answer("scene-0", QUESTIONS[3], short).token_ids
    assert isinstance(heads[0], BatchFailed) and "injected heads fault" in str(heads[0])
    assert heads[1].shape == (2, 6, 2)
    assert labels.shape == tuple(engine.model.config.occupancy_grid)
    assert faults == {"prefill": 0, "decode": 0, "heads": 0}
    assert engine.is_alive and engine.stats().healthy


def test_worker_death_marks_the_engine_unhealthy(make_engine, engine_scenes):
    engine = make_engine()
    add_scenes(engine, engine_scenes)

    def broken_step(lane=None) -> None:
        raise RuntimeError("scheduler bug")

    engine.step = broken_step  # the loop calls self.step(): the loop itself now fails
    with pytest.raises(EngineError, match="worker died: scheduler bug"):
        run(engine.prefix("scene-0"))
    for thread in engine._threads:  # both lanes stop: a half-dead engine is restarted whole
        thread.join(timeout=5)
    assert not any(thread.is_alive() for thread in engine._threads)
    assert not engine.is_alive and not engine.stats().healthy
    assert isinstance(engine.fatal_error, RuntimeError)
    with pytest.raises(EngineError, match="not running"):
        run(engine.prefix("scene-1"))


def test_a_failing_observer_hook_does_not_break_serving(make_engine, engine_scenes):
    class BrokenObserver(EngineObserver):
        def on_batch(self, kind: str, size: int, seconds: float) -> None:
            raise RuntimeError("metrics bug")

        def on_first_token(self, seconds: float) -> None:
            raise RuntimeError("metrics bug")

    engine = make_engine(observer=BrokenObserver())
    add_scenes(engine, engine_scenes)
    result = run(engine.answer("scene-0", QUESTIONS[0], SamplingParams(max_new_tokens=3)))
    assert result.finish_reason in ("length", "eos_token") and engine.is_alive


def test_unknown_scenes_and_repeated_uploads(make_engine, engine_scenes):
    engine = make_engine()
    assert engine.add_scene("scene-0", engine_scenes["scene-0"]) is True
    assert engine.add_scene("scene-0", engine_scenes["scene-0"]) is False
    with pytest.raises(SceneNotFound, match="upload it again"):
        run(engine.prefix("no-such-scene"))
    with pytest.raises(SceneNotFound):
        run(engine.answer("no-such-scene", QUESTIONS[0]))


# ---------------------------------------------------------------------------------------------- drain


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


# ---------------------------------------------------------------------------------------------- observer


def test_observer_receives_queue_times_batches_latencies_and_tokens(make_engine, engine_scenes, observer_class):
    observer = observer_class()
    engine = make_engine(EngineConfig(max_running=4, max_batch_wait_ms=20), observer)
    add_scenes(engine, engine_scenes)
    jobs = [(scene_id, question) for scene_id in ("scene-0", "scene-1") for question in QUESTIONS[:3]]

    async def main():
        answers = await asyncio.gather(*(
            engine.answer(scene_id, question, SamplingParams(max_new_tokens=5 + i))
            for i, (scene_id, question) in enumerate(jobs)
        ))
        await engine.occupancy("scene-0")
        await engine.trajectory("scene-0", num_samples=2, seed=0)
        await eventually(lambda: len(observer.batches["heads"]) == 2)
        return answers

    answers = run(main())
    assert set(observer.queue_times) == {"prefill", "decode", "heads"}
    assert all(t >= 0 for times in observer.queue_times.values() for t in times)
    assert len(observer.queue_times["decode"]) == len(jobs)
    assert sum(observer.batches["prefill"]) == 2  # two scenes, each prefilled once
    assert observer.batches["prefill_question"] == [1] * len(jobs)
    assert 1 < max(observer.batches["decode"]) <= 4
    assert observer.batches["heads"] == [1, 1]
    assert all(s >= 0 for seconds in observer.batch_seconds.values() for s in seconds)
    emitted = [len(answer.token_ids) for answer in answers]
    assert len(observer.first_tokens) == sum(1 for n in emitted if n) and all(t > 0 for t in observer.first_tokens)
    assert len(observer.inter_tokens) == sum(max(n - 1, 0) for n in emitted)
    assert all(t > 0 for t in observer.inter_tokens)
    # Every sampled token, the first (from the question forward) and any end-of-sequence token included.
    ended = sum(answer.finish_reason == "eos_token" for answer in answers)
    assert sum(observer.tokens) == sum(emitted) + ended
    assert "hit" in observer.cache_events
    stats = engine.stats()
    assert stats.cache_bytes == engine.cache.nbytes > 0 and stats.cache_entries == len(engine_scenes)


# ---------------------------------------------------------------------------------------------- units


def _sequence(num_tokens: int, **kwargs) -> Sequence:
    return Sequence(question_ids=[0] * num_tokens, **kwargs)


def test_scheduler_token_budget_and_slots():
    scheduler = Scheduler(EngineConfig(max_running=4, step_token_budget=64))
    for num_tokens in (40, 40, 10):
        scheduler.admit(_sequence(num_tokens))
    now = time.monotonic()
    # 2 running leave 62 tokens: the first 40 fits, the second does not, and the queue stays in order.
    assert [len(s.question_ids) for s in scheduler.next_joiners(2, now)] == [40]
    # 3 running leave one slot.
    assert [len(s.question_ids) for s in scheduler.next_joiners(3, now)] == [40]
    assert scheduler.next_joiners(4, now) == []
    assert [len(s.question_ids) for s in scheduler.next_joiners(0, now)] == [10]

    scheduler.admit(_sequence(500))
    assert scheduler.next_joiners(1, now) == []  # too long while others run…
    assert len(scheduler.next_joiners(0, now)) == 1  # …but an idle engine always takes one

    for _ in range(6):
        scheduler.admit(_sequence(1))
    assert len(scheduler.next_joiners(1, now)) == 3


def test_scheduler_admission_batching_and_dropping():
    config = EngineConfig(max_queue=2, max_batch_size=2, max_batch_wait_ms=50)
    scheduler = Scheduler(config)
    now = time.monotonic()
    scheduler.admit(PrefillItem(scene_id="a", submitted=now))
    assert scheduler.next_prefill(now) == []  # waits for company…
    assert scheduler.prefill_due_in(now) == pytest.approx(0.05)
    assert [i.scene_id for i in scheduler.next_prefill(now + 0.06)] == ["a"]  # …but not for long
    scheduler.admit(PrefillItem(scene_id="b", submitted=now))
    scheduler.admit(PrefillItem(scene_id="c", submitted=now))
    with pytest.raises(Overloaded):
        scheduler.admit(PrefillItem(scene_id="d", submitted=now))
    scheduler.admit(HeadsItem(scene_id="b"))  # queues are bounded separately
    assert [i.scene_id for i in scheduler.next_prefill(now)] == ["b", "c"]  # a full batch goes at once

    cancelled, expired, live = _sequence(1), _sequence(1, deadline=now - 1), _sequence(1)
    cancelled.cancelled = True
    for item in (cancelled, expired):
        scheduler.admit(item)
    assert scheduler.next_joiners(0, now) == []
    scheduler.admit(live)
    assert scheduler.next_joiners(0, now) == [live]
    dropped = scheduler.drain_dropped()
    assert [(item, type(error)) for item, error in dropped] == [(cancelled, Cancelled), (expired, DeadlineExceeded)]
    assert scheduler.kind_of(live) == "decode" and scheduler.depths()["heads"] == 1

    scheduler.is_draining = True
    with pytest.raises(Draining):
        scheduler.admit(_sequence(1))


def test_scene_cache_is_an_lru_bounded_in_bytes():
    def entry(num_bytes: int) -> SceneEntry:
        return SceneEntry(SimpleNamespace(nbytes=num_bytes))  # the cache reads only the batch's size

    events: list[str] = []
    cache = SceneCache(max_bytes=250, on_event=events.append)
    cache.put("a", entry(100))
    cache.put("b", entry(100))
    assert cache.nbytes == 200
    assert cache.get("a") is not None  # "a" is now the most recent
    cache.put("c", entry(100))
    assert "b" not in cache and "a" in cache and "c" in cache
    assert cache.get("b") is None
    assert (cache.hits, cache.misses, cache.evictions) == (1, 1, 1)
    assert events == ["hit", "eviction", "miss"]
    cache.get("a").occupancy = np.zeros(60, np.uint8)  # an entry grows: refresh() recounts and evicts
    cache.refresh()
    assert cache.nbytes == 160 and len(cache) == 1
    cache.put("big", entry(1000))  # alone over the bound: kept, since its request needs it
    assert len(cache) == 1 and "big" in cache and cache.nbytes == 1000
    assert cache.delete("big") and cache.nbytes == 0 and not cache.delete("big")


def test_engine_config_is_checked():
    with pytest.raises(ValueError, match="max_running"):
        EngineConfig(max_running=0)
    with pytest.raises(ValueError, match="max_batch_wait_ms"):
        EngineConfig(max_batch_wait_ms=-1)
