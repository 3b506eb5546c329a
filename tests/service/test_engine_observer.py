"""The engine observer sees every queue time, batch, latency, token and cache event."""

from __future__ import annotations

import asyncio

from support.engine import QUESTIONS, add_scenes, eventually, run

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import (
    EngineConfig,
)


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
        await eventually(lambda: observer.batches["occupancy"] and observer.batches["trajectory"])
        return answers

    answers = run(main())
    assert set(observer.queue_times) == {"prefill", "decode", "occupancy", "trajectory"}
    assert all(t >= 0 for times in observer.queue_times.values() for t in times)
    assert len(observer.queue_times["decode"]) == len(jobs)
    assert sum(observer.batches["prefill"]) == 2  # two scenes, each prefilled once
    # Joiners run their questions together: every question once, in batches of at most max_running.
    assert sum(observer.batches["prefill_question"]) == len(jobs) and max(observer.batches["prefill_question"]) <= 4
    assert 1 < max(observer.batches["decode"]) <= 4
    # The captions ran the occupancy heads of both scenes (the later occupancy request found scene-0's cached).
    assert sum(observer.batches["occupancy"]) == 2 and observer.batches["trajectory"] == [1]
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
