"""Decode keeps streaming while prefill and heads run on the background lane; shared work runs once."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
from support.engine import QUESTIONS, add_scenes, run

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import (
    EngineConfig,
)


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
    prefill, occupancy = engine.runner.prefill, engine.runner.occupancy

    def counted_prefill(items):
        prefill_calls.append([item.scene_id for item in items])
        return prefill(items)

    def counted_heads(items):
        heads_calls.append([item.scene_id for item in items])
        return occupancy(items)

    engine.runner.prefill, engine.runner.occupancy = counted_prefill, counted_heads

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


def test_a_caption_reads_its_surroundings_from_the_background_lane(make_engine, engine_scenes, reference_answer,
                                                                    monkeypatch):
    """A caption's road layout and "Nearby: …" need the whole occupancy map: the engine runs it on the background lane when the
    caption is asked, so the decode lane (and every stream on it) never computes it; the text is the reference's."""
    engine = make_engine()
    add_scenes(engine, engine_scenes)
    threads: list[str] = []
    describe = engine.model.describe_scene

    def recorded(prefix):
        threads.append(threading.current_thread().name)
        return describe(prefix)

    monkeypatch.setattr(engine.model, "describe_scene", recorded)
    params = SamplingParams(max_new_tokens=160)
    answer = run(engine.answer("scene-1", "Describe the driving scene.", params))
    assert "Nearby:" in answer.text
    assert threads == []  # neither lane called the single-scene path: the occupancy batch wrote it
    assert answer.token_ids == reference_answer("scene-1", "Describe the driving scene.", params).token_ids
    assert engine.entry("scene-1").maps.account is not None


def test_a_question_on_a_new_scene_finds_its_head_maps_computed_by_the_prefill(make_engine, engine_scenes, monkeypatch):
    """The maps and agents every answer reads are computed with the prefill, on the background lane: the first
    question's join (on the decode lane, beside every running stream) computes none of them."""
    engine = make_engine()
    engine.add_scene("fresh", engine_scenes["scene-2"])
    computed: list[str] = []
    compute, decode_agents = engine.model._compute_head_inputs, engine.model.heads["objects"].decode

    def recorded_maps(prefix):
        computed.append(f"maps on {threading.current_thread().name}")
        return compute(prefix)

    def recorded_agents(*args):
        computed.append(f"agents on {threading.current_thread().name}")
        return decode_agents(*args)

    monkeypatch.setattr(engine.model, "_compute_head_inputs", recorded_maps)
    monkeypatch.setattr(engine.model.heads["objects"], "decode", recorded_agents)
    answer = run(engine.answer("fresh", QUESTIONS[0], SamplingParams(max_new_tokens=2)))
    assert answer.token_ids
    assert computed == ["maps on drivepi-engine-background", "agents on drivepi-engine-background"]
    assert engine.entry("fresh").prefix.heads.agents is not None
