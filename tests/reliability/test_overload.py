"""Overload: open-loop traffic at about four times what a small server can serve.

The server has two decode slots and room for two waiting per queue. First the test measures what it
serves with no queueing (closed loop, two clients), then sends Poisson arrivals at four times that rate,
a mix of streamed and JSON answers, occupancy of fresh scenes, trajectories and uploads. Every request
must end with a complete answer or a well-formed 429 with Retry-After; none hangs or goes missing (the
client's count, the server's request counter and its rejection counter agree); admitted answers stay
within a bound set by the queue, not by the offered load.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import Counter

import httpx
import numpy as np
import pytest
from reliability_support import QUESTION, asgi_client, run
from support import MSGPACK, ServerProcess, lidar_scene, metric, metrics, upload, wait_for

from drivepi.clients.wire import encode_scene, scene_id
from drivepi.service import scene_store

pytestmark = pytest.mark.reliability

MAX_RUNNING, MAX_QUEUE = 2, 2
TOKENS = 16
OVERLOAD = 4.0
NUM_REQUESTS = 100
HANG_GUARD_S = 120


@pytest.fixture(scope="module")
def server():
    args = ("--no-warmup", "--max-running", str(MAX_RUNNING), "--max-queue", str(MAX_QUEUE), "--max-batch-size", "2",
            "--request-timeout-s", "90")
    with ServerProcess(*args) as process:
        yield process


async def _answer_stream(client: httpx.AsyncClient, sid: str) -> dict:
    started = time.perf_counter()
    events = []
    async with client.stream("POST", f"/v1/scenes/{sid}/answer",
                             json={"question": QUESTION, "max_new_tokens": TOKENS, "stream": True}) as response:
        if response.status_code != 200:
            await response.aread()
            return {"kind": "stream", "response": response, "e2e": time.perf_counter() - started}
        async for line in response.aiter_lines():
            if line.startswith("data:"):
                events.append(json.loads(line[5:]))
    return {"kind": "stream", "response": response, "events": events, "e2e": time.perf_counter() - started}


async def _one(client: httpx.AsyncClient, kind: str, sid: str, body: bytes) -> dict:
    if kind == "stream":
        return await _answer_stream(client, sid)
    started = time.perf_counter()
    if kind == "answer":
        response = await client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": TOKENS})
    elif kind == "occupancy":
        uploaded = await client.post("/v1/scenes", content=body, headers=MSGPACK)  # a fresh scene: prefill + heads
        assert uploaded.status_code == 201, uploaded.text  # uploads are not admission-controlled (see docs)
        response = await client.get(f"/v1/scenes/{scene_id(body)}/occupancy")
    elif kind == "trajectory":
        response = await client.get(f"/v1/scenes/{sid}/trajectory", params={"samples": 4, "seed": 0})
    else:
        response = await client.post("/v1/scenes", content=body, headers=MSGPACK)
    return {"kind": kind, "response": response, "e2e": time.perf_counter() - started}


def v1_requests(samples: dict, status: str | None = None) -> float:
    """drivepi_requests_total summed over the /v1 endpoints (scrapes and probes left out)."""
    return sum(value for (name, labels), value in samples.items()
               if name == "drivepi_requests_total" and " /v1/" in dict(labels)["endpoint"]
               and (status is None or dict(labels)["status"] == status))


def check_outcome(result: dict) -> str:
    """'ok', or 'refused' for a well-formed 429; anything else fails the test."""
    response = result["response"]
    if response.status_code == 429:
        error = response.json()["error"]
        assert error["type"] == "overloaded" and error["message"], error
        assert int(response.headers["retry-after"]) >= 1
        return "refused"
    assert response.status_code in (200, 201), (result["kind"], response.status_code, response.text[:300])
    if result["kind"] == "stream":
        events = result["events"]
        assert events and "error" not in events[-1], events[-1:]
        final = events[-1]
        assert final["details"]["generated_tokens"] == len(events)
        assert final["generated_text"] == "".join(event["token"]["text"] for event in events)
    elif result["kind"] == "answer":
        assert response.json()["usage"]["completion_tokens"] >= 1
    elif result["kind"] == "trajectory":
        assert np.asarray(response.json()["samples"]).shape == (4, 6, 2)
    elif result["kind"] == "occupancy":
        assert response.headers["content-type"] == "application/msgpack" and len(response.content) > 100
    return "ok"


def test_four_times_capacity_gets_answers_or_429s_and_nothing_is_lost(server):
    with server.client() as client:
        scenes = [upload(client, lidar_scene(800 + i)) for i in range(2)]
        for sid in scenes:
            assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200
    rng = np.random.default_rng(0)

    def scrape() -> dict:
        with server.client() as probe:
            return metrics(probe)

    async def main():
        limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
        async with httpx.AsyncClient(base_url=server.url, timeout=HANG_GUARD_S, limits=limits) as client:
            # Capacity: two clients back to back (as many as there are decode slots: nobody queues).
            capacity_runs: list[dict] = []

            async def user(n: int) -> None:
                for i in range(n):
                    capacity_runs.append(await _answer_stream(client, scenes[i % 2]))

            started = time.perf_counter()
            await asyncio.gather(user(6), user(6))
            capacity = len(capacity_runs) / (time.perf_counter() - started)
            assert all(check_outcome(r) == "ok" for r in capacity_runs)
            before = scrape()  # between the phases: nothing else is running

            # Overload: Poisson arrivals at four times that.
            kinds = rng.choice(["stream", "answer", "occupancy", "trajectory", "upload"], NUM_REQUESTS,
                               p=[0.5, 0.2, 0.1, 0.1, 0.1])
            tasks = []
            for i, kind in enumerate(kinds):
                body = encode_scene(lidar_scene(10_000 + i)) if kind in ("occupancy", "upload") else b""
                tasks.append(asyncio.create_task(_one(client, str(kind), scenes[i % 2], body)))
                await asyncio.sleep(rng.exponential(1.0 / (OVERLOAD * capacity)))
            results = await asyncio.wait_for(asyncio.gather(*tasks), timeout=HANG_GUARD_S * 2)
            return capacity, capacity_runs, before, results

    capacity, capacity_runs, before, results = asyncio.run(main())
    assert len(results) == NUM_REQUESTS  # every request came back
    outcomes = Counter(check_outcome(result) for result in results)
    assert outcomes["refused"] > 0, "not overloaded: nothing was refused"
    assert outcomes["ok"] > 0
    statuses = Counter(result["response"].status_code for result in results)

    with server.client() as client:
        assert wait_for(lambda: metric(metrics(client), "drivepi_running_sequences") == 0, timeout=60)
        after = metrics(client)
        # The server agrees: one /v1 request counted per request sent (occupancy cases upload first), and
        # the same number of 429s.
        sent = NUM_REQUESTS + sum(1 for r in results if r["kind"] == "occupancy")
        assert v1_requests(after) - v1_requests(before) == sent
        assert v1_requests(after, "429") - v1_requests(before, "429") == statuses[429]
        rejected = metric(after, "drivepi_rejections_total", reason="overloaded") - metric(
            before, "drivepi_rejections_total", reason="overloaded")
        assert rejected >= statuses[429]  # plus refused background prefills of uploads, which answer nobody
        for queue in ("prefill", "occupancy", "trajectory", "decode"):
            assert metric(after, "drivepi_queue_depth", queue=queue) == 0
        assert metric(after, "drivepi_rejections_total", reason="deadline_exceeded") == metric(
            before, "drivepi_rejections_total", reason="deadline_exceeded")
        # Still serving normally.
        assert client.post(f"/v1/scenes/{scenes[0]}/answer", json={"question": QUESTION, "max_new_tokens": 2}).status_code == 200

    # Admitted answers waited for at most the queue ahead of them: bounded by a few service times, not
    # by the four-times offered load (whose backlog would grow for the whole run without admission control).
    unloaded = float(np.median([r["e2e"] for r in capacity_runs]))
    admitted = [r["e2e"] for r in results if r["kind"] in ("stream", "answer") and r["response"].status_code == 200]
    bound = 10 * unloaded * (MAX_RUNNING + MAX_QUEUE) / MAX_RUNNING + 10.0
    assert max(admitted) < bound, (max(admitted), unloaded)
    print(f"\ncapacity {capacity:.2f} answers/s (unloaded e2e p50 {unloaded * 1000:.0f} ms); offered {OVERLOAD:g}x: "
          f"{dict(statuses)}; admitted answers e2e p50 {np.median(admitted) * 1000:.0f} ms, "
          f"max {max(admitted) * 1000:.0f} ms (bound {bound * 1000:.0f} ms)")


def test_uploads_beyond_the_decode_bound_get_429_and_the_rest_complete(app_runtime, monkeypatch):
    """Scene decoding runs outside the engine's queues; a flood of uploads is refused, not piled up."""
    app, runtime = app_runtime
    runtime.settings.max_concurrent_uploads = 2
    release = threading.Event()
    decode = scene_store.decode_scene

    def slow_decode(body, limits):
        release.wait(30)
        return decode(body, limits)

    monkeypatch.setattr(scene_store, "decode_scene", slow_decode)
    bodies = [encode_scene(lidar_scene(900 + i)) for i in range(3)]

    async def main():
        async with asgi_client(app) as client:
            held = [asyncio.create_task(client.post("/v1/scenes", content=b, headers=MSGPACK)) for b in bodies[:2]]
            await asyncio.sleep(0.2)
            refused = await client.post("/v1/scenes", content=bodies[2], headers=MSGPACK)
            same = asyncio.create_task(client.post("/v1/scenes", content=bodies[0], headers=MSGPACK))  # joins, not refused
            await asyncio.sleep(0.1)
            release.set()
            done = [await task for task in held] + [await same]
            retried = await client.post("/v1/scenes", content=bodies[2], headers=MSGPACK)
            return refused, done, retried

    refused, done, retried = run(main())
    assert refused.status_code == 429 and refused.headers["retry-after"] == "1"
    assert refused.json()["error"]["type"] == "overloaded" and "uploads" in refused.json()["error"]["message"]
    assert [r.status_code for r in done] == [201, 201, 200]
    assert retried.status_code == 201 and retried.json()["scene_id"] == scene_id(bodies[2])
