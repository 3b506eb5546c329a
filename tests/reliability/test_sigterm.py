"""SIGTERM under load: every request in flight completes (streams, JSON answers, occupancy, trajectories,
several still waiting for their scene's prefill; one-shot infers in the in-process variant), new ones get
503 with Retry-After, and the process exits 0.

tests/service/test_server.py drains one stream on a cached scene; here the in-flight requests are many,
of every kind, and some are between stages (waiting on a prefill) when the signal arrives.
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
import pytest
from reliability_support import QUESTION, asgi_client, run
from support import (
    MSGPACK,
    ServerProcess,
    error_of,
    lidar_scene,
    metric,
    metrics,
    sse_events,
    until,
    upload,
    wait_for,
)

from drivepi.clients.wire import GRID_SHAPE, decode_occupancy, encode_scene

pytestmark = pytest.mark.reliability

NUM_STREAMS = 10


def test_sigterm_under_mixed_load_completes_everything_in_flight():
    # A prefill waits up to a second for company, so requests on fresh scenes are still waiting on it
    # when the signal comes.
    server = ServerProcess("--no-warmup", "--drain-timeout-s", "120", "--max-batch-wait-ms", "1000",
                           "--max-running", "16").wait_ready()
    try:
        with server.client(timeout=120) as client:
            cached = upload(client, lidar_scene(950))
            assert client.post(f"/v1/scenes/{cached}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200

            streams: list[list[dict]] = [[] for _ in range(NUM_STREAMS)]
            first_tokens = threading.Semaphore(0)

            def consume(i: int) -> None:
                with server.client(timeout=120) as own, own.stream(
                        "POST", f"/v1/scenes/{cached}/answer",
                        json={"question": QUESTION, "max_new_tokens": 60, "stream": True, "ignore_eos": True}) as response:
                    assert response.status_code == 200
                    for event in sse_events(response.iter_lines()):
                        streams[i].append(event)
                        if len(streams[i]) == 1:
                            first_tokens.release()

            readers = [threading.Thread(target=consume, args=(i,)) for i in range(NUM_STREAMS)]
            for reader in readers:
                reader.start()
            for _ in range(NUM_STREAMS):
                assert first_tokens.acquire(timeout=60)

            fresh = [upload(client, lidar_scene(951 + i)) for i in range(2)]  # their prefills are now waiting
            # The uploads' own background prefix calls look the scenes up too: wait until both are queued.
            assert wait_for(lambda: metric(metrics(client), "drivepi_queue_depth", queue="prefill") >= 2)
            baseline = metric(metrics(client), "drivepi_scene_cache_hits_total")

            def request(kind: str, sid: str) -> httpx.Response:
                with server.client(timeout=120) as own:
                    if kind == "answer":
                        return own.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 8})
                    if kind == "occupancy":
                        return own.get(f"/v1/scenes/{sid}/occupancy")
                    return own.get(f"/v1/scenes/{sid}/trajectory", params={"samples": 2, "seed": 1})

            work = [(kind, sid) for kind in ("answer", "answer", "occupancy", "trajectory") for sid in fresh]
            pool = ThreadPoolExecutor(len(work))
            futures = [pool.submit(request, kind, sid) for kind, sid in work]
            # Every one has reached the engine: each looks its scene up once, then waits for the prefill.
            assert wait_for(lambda: metric(metrics(client), "drivepi_scene_cache_hits_total") >= baseline + len(work),
                            timeout=30, interval=0.01)
            assert not all(f.done() for f in futures)
            server.terminate()

            assert wait_for(lambda: client.get("/readyz").status_code == 503, timeout=20)
            refused = client.post(f"/v1/scenes/{cached}/answer", json={"question": QUESTION, "max_new_tokens": 1})
            assert error_of(refused, 503)["type"] == "draining" and int(refused.headers["retry-after"]) >= 1
            late_upload = client.post("/v1/scenes", content=encode_scene(lidar_scene(970)), headers=MSGPACK)
            assert error_of(late_upload, 503)["type"] == "draining"

            responses = [future.result(timeout=150) for future in futures]
            pool.shutdown()
            for reader in readers:
                reader.join(150)

        completed = 0
        for (kind, _), response in zip(work, responses):
            assert response.status_code == 200, (kind, response.status_code, response.text[:300])
            if kind == "answer":
                assert response.json()["usage"]["completion_tokens"] >= 1
            elif kind == "occupancy":
                assert decode_occupancy(response.content).labels.shape == GRID_SHAPE
            else:
                assert np.asarray(response.json()["samples"]).shape == (2, 6, 2)
            completed += 1
        for events in streams:
            assert events and "error" not in events[-1], events[-1:]
            assert events[-1]["details"]["generated_tokens"] == len(events)
            assert events[-1]["generated_text"] == "".join(event["token"]["text"] for event in events)
            completed += 1
        assert completed == len(work) + NUM_STREAMS  # nothing lost
        started = time.monotonic()
        assert server.process.wait(timeout=60) == 0, server.log()
        assert time.monotonic() - started < 60
    finally:
        server.stop()


def test_drain_lets_requests_between_stages_finish(app_runtime):
    """Deterministic version of the race above, in process: the worker is held inside a prefill while an
    infer, an answer, an occupancy and a trajectory wait on it; drain starts; the prefill is released.
    All four finish (their next stages are admitted while draining), a new request gets 503."""
    app, runtime = app_runtime
    engine = runtime.engine
    entered, release = threading.Event(), threading.Event()
    prefill = engine.runner.prefill

    def held(items):
        entered.set()
        assert release.wait(60)
        return prefill(items)

    engine.runner.prefill = held
    scene = encode_scene(lidar_scene(980))
    sid = hashlib.sha256(scene).hexdigest()
    infer_body = msgpack.packb({"scene": encode_scene(lidar_scene(981)), "question": QUESTION, "max_new_tokens": 3},
                               use_bin_type=True)

    async def main():
        async with asgi_client(app) as client:
            assert (await client.post("/v1/scenes", content=scene, headers=MSGPACK)).status_code == 201
            in_flight = [
                asyncio.ensure_future(client.post("/v1/infer", content=infer_body, headers=MSGPACK)),
                asyncio.ensure_future(client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 3})),
                asyncio.ensure_future(client.get(f"/v1/scenes/{sid}/occupancy")),
                asyncio.ensure_future(client.get(f"/v1/scenes/{sid}/trajectory")),
            ]
            assert await asyncio.to_thread(entered.wait, 30)
            # The four are in flight, parked on the prefill (or queued behind it: infer's own scene).
            assert await until(lambda: runtime.inflight >= 4 and runtime.engine.stats().queue_depths["prefill"] >= 1)
            draining = asyncio.ensure_future(runtime.drain())
            assert await until(lambda: runtime.phase == "draining")
            ready = await client.get("/readyz")
            refused = await client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1})
            release.set()
            done = await asyncio.wait_for(asyncio.gather(*in_flight), timeout=120)
            await asyncio.wait_for(draining, timeout=120)
            return ready, refused, done

    ready, refused, done = run(main())
    assert ready.status_code == 503 and ready.json()["status"] == "draining"
    assert refused.status_code == 503 and refused.json()["error"]["type"] == "draining"
    for response in done:
        assert response.status_code == 200, response.text
    assert msgpack.unpackb(done[0].content)["answer"]["usage"]["completion_tokens"] >= 1
    assert done[1].json()["usage"]["completion_tokens"] >= 1
    assert decode_occupancy(done[2].content).labels.shape == GRID_SHAPE
    assert not engine.is_alive  # drained, then stopped


def test_drain_waits_for_a_sequence_between_its_queue_and_the_batch(make_engine):
    """The worker has taken a waiting answer out of the queue and is running its question forward; the
    only running answer has just finished. Queues and batch are empty, yet that answer is in flight:
    drain must wait for it (it used to stop the worker under it, and the stream never ended)."""
    from drivepi.model.generation import SamplingParams
    from drivepi.service.engine import EngineConfig

    engine = make_engine(EngineConfig(max_running=1, max_batch_wait_ms=0))
    engine.add_scene("drain-join", lidar_scene(990))
    joining, release = threading.Event(), threading.Event()
    join, calls = engine.runner.join, [0]

    def held_second_join(sequences):
        calls[0] += 1
        if calls[0] == 2:
            joining.set()
            assert release.wait(60)
        return join(sequences)

    engine.runner.join = held_second_join

    async def main():
        await engine.prefix("drain-join")
        first = await engine.generate("drain-join", QUESTION, SamplingParams(max_new_tokens=3))
        second = await engine.generate("drain-join", QUESTION, SamplingParams(max_new_tokens=3))
        await first.collect()
        assert await asyncio.to_thread(joining.wait, 30)
        draining = asyncio.ensure_future(engine.drain(timeout=60))
        await asyncio.sleep(0.3)
        stopped_early = draining.done()
        release.set()
        result = await asyncio.wait_for(second.collect(), timeout=30)
        return stopped_early, result, await draining

    stopped_early, result, drained = run(main())
    assert not stopped_early
    assert result.generated_tokens >= 1 and drained is True
    assert not engine.is_alive
