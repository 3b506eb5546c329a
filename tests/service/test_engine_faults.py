"""One failing batch fails only its requests; a dead worker says so; a failing observer hook changes nothing."""

from __future__ import annotations

import asyncio

import pytest
from support.engine import QUESTIONS, add_scenes, run

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import (
    BatchFailed,
    EngineConfig,
    EngineError,
    EngineObserver,
)


def test_a_failing_batch_fails_only_its_requests(make_engine, engine_scenes, reference_answer):
    engine = make_engine(EngineConfig(max_running=3, max_batch_wait_ms=0))
    add_scenes(engine, engine_scenes)
    faults = {"prefill": 1, "decode": 1, "occupancy": 0}

    def faulty(name, call, when=lambda *args: True):
        def wrapper(*args):
            if faults[name] and when(*args):
                faults[name] -= 1
                raise RuntimeError(f"injected {name} fault")
            return call(*args)
        return wrapper

    runner = engine.runner
    runner.prefill = faulty("prefill", runner.prefill)
    runner.decode = faulty("decode", runner.decode, when=lambda: len(runner.rows) == 3)
    runner.occupancy = faulty("occupancy", runner.occupancy)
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
        # Dense heads fail (armed now: the caption above ran them once already); a trajectory in the same round
        # does not.
        await engine.occupancy("scene-0")
        faults["occupancy"] = 1
        engine.entry("scene-0").maps = None
        heads = await asyncio.gather(engine.occupancy("scene-0"), engine.trajectory("scene-0", 2, seed=0),
                                     return_exceptions=True)
        labels, _flow = await engine.occupancy("scene-0")
        return answers, heads, labels

    answers, heads, labels = run(main())
    for failed in answers[:3]:
        assert isinstance(failed, BatchFailed) and "injected decode fault" in str(failed)
    assert answers[3].token_ids == reference_answer("scene-0", QUESTIONS[3], short).token_ids
    assert isinstance(heads[0], BatchFailed) and "injected occupancy fault" in str(heads[0])
    assert heads[1].shape == (2, 6, 2)
    assert labels.shape == tuple(engine.model.config.occupancy_grid)
    assert faults == {"prefill": 0, "decode": 0, "occupancy": 0}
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
