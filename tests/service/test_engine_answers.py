"""Continuous batching gives the reference generator's tokens; seeded sampling ignores the batch (tiny preset, CPU)."""

from __future__ import annotations

import asyncio
import dataclasses

from support.engine import QUESTIONS, add_scenes, run

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import (
    EngineConfig,
)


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
