"""Fault injection: a failing batch fails only its own requests, one bad sequence only itself, and a dead
worker fails everything in flight at once and turns ``/livez`` and ``/readyz`` to 503.

tests/service/test_engine_faults.py already fails the first prefill / a decode step of three / one dense-heads
call; here the fault hits a chosen batch in the middle of continuous traffic, and the test checks exactly
which requests shared that batch.
"""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest
import torch
from reliability_support import asgi_client, run
from support import lidar_scene, until, wait_for

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import BatchFailed, Engine, EngineConfig, EngineError

pytestmark = pytest.mark.reliability

QUESTIONS = ("What is the safe action of the ego car?", "Describe the driving scene.",
             "Is the position <OCC>(83, 99, 5)</OCC> occupied?",
             "Predict the future 6-frame trajectory of the ego car in the last.")


def add_scenes(engine: Engine, count: int, first_seed: int = 0) -> list[str]:
    ids = [f"fault-{first_seed + i}" for i in range(count)]
    for i, sid in enumerate(ids):
        engine.add_scene(sid, lidar_scene(first_seed + i))
    return ids


def test_a_chosen_decode_step_fails_exactly_the_sequences_in_it(make_engine):
    """Twelve answers arriving over time, four decode slots; the 9th decode step raises. The sequences
    running in that step fail; every other answer is the one the engine gives with no fault at all."""
    engine = make_engine(EngineConfig(max_running=4, max_batch_wait_ms=0))
    (sid,) = add_scenes(engine, 1, 700)
    params = [SamplingParams(max_new_tokens=4 + (i * 5) % 13) for i in range(12)]

    async def answers() -> list:
        async def ask(i: int):
            await asyncio.sleep(0.03 * i)
            return await engine.answer(sid, QUESTIONS[i % 4], params[i])

        return await asyncio.gather(*(ask(i) for i in range(12)), return_exceptions=True)

    run(engine.prefix(sid))
    expected = run(answers())  # no fault: the reference for this exact traffic
    assert not any(isinstance(a, BaseException) for a in expected)

    calls, in_failed_step = [0], []
    decode = engine.runner.decode

    def faulty():
        calls[0] += 1
        if calls[0] == 9:
            in_failed_step.extend(engine.runner.rows)
            raise RuntimeError("injected fault in decode step 9")
        return decode()

    engine.runner.decode = faulty
    got = run(answers())
    failed = [i for i, answer in enumerate(got) if isinstance(answer, BaseException)]
    assert in_failed_step and len(failed) == len(in_failed_step)
    for i, answer in enumerate(got):
        if i in failed:
            assert isinstance(answer, BatchFailed) and "injected fault in decode step 9" in str(answer)
        else:
            assert answer.token_ids == expected[i].token_ids, i
    assert engine.is_alive
    assert wait_for(lambda: not engine.runner.rows)  # the worker drops finished rows just after answering


def test_a_chosen_prefill_batch_fails_only_its_scenes(make_engine):
    """Six uncached scenes in batches of two: the second batch raises; its two scenes fail, the other
    four are prefilled and answer, and the failed ones succeed when asked again."""
    engine = make_engine(EngineConfig(max_batch_size=2, max_batch_wait_ms=50))
    ids = add_scenes(engine, 6, 710)
    batches, prefill = [], engine.runner.prefill

    def faulty(items):
        batches.append([item.scene_id for item in items])
        if len(batches) == 2:
            raise RuntimeError("injected prefill fault")
        return prefill(items)

    engine.runner.prefill = faulty

    async def main():
        return await asyncio.gather(*(engine.prefix(sid) for sid in ids), return_exceptions=True)

    results = dict(zip(ids, run(main())))
    failed = {sid for sid, result in results.items() if isinstance(result, BaseException)}
    assert failed == set(batches[1]) and len(failed) == 2
    assert all(isinstance(results[sid], BatchFailed) for sid in failed)
    assert all(engine.entry(sid).prefix is not None for sid in set(ids) - failed)
    # Not cached as a failure: asked again, they prefill.
    async def again():
        await asyncio.gather(*(engine.prefix(sid) for sid in failed))

    run(again())
    assert all(engine.entry(sid).prefix is not None for sid in ids)


def test_a_sampling_error_in_one_sequence_fails_only_that_sequence(make_engine):
    """NaN logits in one row (a numerically broken sequence): top-p sampling of NaN raises in
    ``torch.multinomial``. That answer fails; the greedy answers decoded beside it finish, the worker lives."""
    engine = make_engine(EngineConfig(max_running=4, max_batch_wait_ms=0))
    (sid,) = add_scenes(engine, 1, 720)
    run(engine.prefix(sid))
    greedy = SamplingParams(max_new_tokens=10)
    reference = [run(engine.answer(sid, q, greedy)) for q in QUESTIONS[:3]]
    decode, poisoned = engine.runner.decode, SamplingParams(max_new_tokens=10, temperature=0.8, top_p=0.9, seed=3)

    def nan_for_the_sampled_row():
        logits = decode().clone()  # (B, V); the runner's own is an inference-mode tensor
        for row, sequence in enumerate(engine.runner.rows):
            if sequence.params is poisoned and len(sequence.text.token_ids) >= 2:
                logits[row] = torch.nan
        return logits

    engine.runner.decode = nan_for_the_sampled_row

    async def main():
        streams = [await engine.generate(sid, q, greedy) for q in QUESTIONS[:2]]
        streams.insert(1, await engine.generate(sid, QUESTIONS[3], poisoned))
        streams.append(await engine.generate(sid, QUESTIONS[2], greedy))
        return await asyncio.gather(*(s.collect() for s in streams), return_exceptions=True)

    first, bad, second, third = run(main())
    assert isinstance(bad, BatchFailed) and "sampling" in str(bad)
    assert [first.token_ids, second.token_ids, third.token_ids] == [r.token_ids for r in reference]
    assert engine.is_alive
    assert run(engine.answer(sid, QUESTIONS[0], greedy)).token_ids == reference[0].token_ids


def test_a_dead_worker_fails_everything_in_flight_at_once(make_engine):
    """A bug outside the runner's guarded calls ends the loop while a heads batch and a prefill are taken
    from their queues: every caller gets an error within seconds (not at its deadline, or never)."""
    engine = make_engine(EngineConfig(max_batch_wait_ms=0))
    ready, fresh, later = add_scenes(engine, 3, 730)
    run(engine.prefix(ready))

    def broken_heads(items):
        raise RuntimeError("bug in the heads bookkeeping")

    # Outside the per-batch try: the loop itself dies.
    engine._run_occupancy = engine._run_trajectories = broken_heads

    async def main():
        work = [engine.occupancy(ready), engine.trajectory(ready), engine.prefix(fresh), engine.answer(ready, QUESTIONS[0])]
        return await asyncio.wait_for(asyncio.gather(*work, return_exceptions=True), timeout=30)

    occupancy, trajectory, prefix, answer = run(main())
    for failed in (occupancy, trajectory):
        assert isinstance(failed, EngineError) and "worker died" in str(failed), failed
    # The prefill ran in the same step, before the heads, and the answer in the decode lane beside them:
    # either may have finished first. Neither hung.
    assert isinstance(prefix, EngineError) or prefix.length > 0
    assert (isinstance(answer, EngineError) and "worker died" in str(answer)) or answer.finish_reason, answer
    assert not engine.is_alive
    with pytest.raises(EngineError, match="not running"):
        run(engine.prefix(later))


# ------------------------------------------------------------------------------------------ over HTTP


def test_a_failing_batch_is_a_500_in_the_error_shape_and_the_next_request_works(app_runtime):
    app, runtime = app_runtime
    sid = "http-fault"
    runtime.engine.add_scene(sid, lidar_scene(740))
    faults = threading.Semaphore(1)
    occupancy = runtime.engine.runner.occupancy

    def faulty(items):
        if faults.acquire(blocking=False):
            raise RuntimeError("injected heads fault")
        return occupancy(items)

    runtime.engine.runner.occupancy = faulty

    async def main():
        async with asgi_client(app) as client:
            failed = await client.get(f"/v1/scenes/{sid}/occupancy")
            trajectory = await client.get(f"/v1/scenes/{sid}/trajectory")
            again = await client.get(f"/v1/scenes/{sid}/occupancy")
            return failed, trajectory, again

    failed, trajectory, again = run(main())
    assert failed.status_code == 500
    assert failed.json() == {"error": {"type": "batch_failed", "message": "occupancy heads failed: injected heads fault"}}
    assert trajectory.status_code == 200 and np.isfinite(trajectory.json()["waypoints"]).all()
    assert again.status_code == 200 and again.headers["content-type"] == "application/msgpack"


def test_a_crashed_worker_turns_livez_and_readyz_to_503(app_runtime):
    app, runtime = app_runtime
    sid = "http-crash"
    runtime.engine.add_scene(sid, lidar_scene(741))

    async def probes(client) -> tuple[int, int]:
        return (await client.get("/livez")).status_code, (await client.get("/readyz")).status_code

    async def main():
        async with asgi_client(app) as client:
            healthy = await probes(client)

            def crash(lane=None) -> None:
                raise RuntimeError("scheduler bug")

            runtime.engine.step = crash  # the loop calls self.step(): the worker dies on its next round
            during = await client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTIONS[0], "max_new_tokens": 2})
            assert await until(lambda: not runtime.engine.is_alive)
            after = await probes(client)
            refused = await client.get(f"/v1/scenes/{sid}/trajectory")
            live_body = (await client.get("/livez")).json()
            return healthy, during, after, refused, live_body

    healthy, during, after, refused, live_body = run(main())
    assert healthy == (200, 200)
    assert during.status_code == 500 and "worker died: scheduler bug" in during.json()["error"]["message"]
    assert after == (503, 503) and live_body["status"] == "dead"
    assert refused.status_code == 503
    error = refused.json()["error"]
    assert error["type"] == "engine_dead" and "restart" in error["message"]


def test_a_hung_worker_turns_livez_to_503_until_its_step_ends(app_runtime, model):
    """A worker stuck in one step never reports its own death: the stall timeout makes /livez say so."""
    app, runtime = app_runtime
    runtime.engine.stop()
    runtime.engine = Engine(model, EngineConfig(max_batch_wait_ms=0, stall_timeout_s=0.3), observer=runtime.metrics)
    runtime.engine.start()
    release, entered = threading.Event(), threading.Event()
    prefill = runtime.engine.runner.prefill

    def hung_prefill(items):
        entered.set()
        release.wait(30)  # a deadlocked kernel, a stuck device, …
        return prefill(items)

    runtime.engine.runner.prefill = hung_prefill
    sid = "http-hang"
    runtime.engine.add_scene(sid, lidar_scene(742))

    async def main():
        async with asgi_client(app) as client:
            request = asyncio.create_task(client.get(f"/v1/scenes/{sid}/trajectory"))
            assert await asyncio.to_thread(entered.wait, 30)  # the worker is in the step
            early = (await client.get("/livez")).status_code
            assert await until(lambda: runtime.engine.stalled_for > 0)
            hung = await client.get("/livez")
            hung_ready = (await client.get("/readyz")).status_code
            release.set()
            answered = await request
            # The planning step after the prefill can itself outlast this short timeout (the heads' maps take
            # ~0.5 s on a busy CPU), and the answer leaves before its step's bookkeeping ends: wait for the
            # worker to be between steps, then ask.
            assert await until(lambda: runtime.engine.stalled_for == 0)
            return early, hung, hung_ready, answered, (await client.get("/livez")).status_code

    early, hung, hung_ready, answered, recovered = run(main())
    assert early == 200  # within the timeout a long step is just a long step
    assert hung.status_code == 503 and hung.json()["status"] == "stalled"
    assert hung_ready == 503
    assert answered.status_code == 200 and recovered == 200  # the step ended: alive again
