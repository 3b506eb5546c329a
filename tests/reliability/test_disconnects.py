"""Disconnect storms: many clients leave at random points (mid-stream, before the first token, while
waiting for a JSON answer, in the middle of an upload body). Afterwards nothing is left running or
queued, the scene cache is within its bound, no request was a 5xx, and a greedy answer is the same
token for token as before the storm (the decode batch was not corrupted by all the leaving).

tests/service/test_api.py closes one stream after two tokens; this is sixty clients at once.
"""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import pytest
from reliability_support import QUESTION
from support import MSGPACK, ServerProcess, lidar_scene, metric, metrics, upload, wait_for

from drivepi.clients.wire import encode_scene

pytestmark = pytest.mark.reliability

CACHE_BYTES = 12 << 20  # the two scenes with their heads (~9 MB) and a few more: the uploads force evictions
NUM_STREAMS, NUM_JSON, NUM_UPLOADS, NUM_OCCUPANCY = 36, 10, 10, 6


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--no-warmup", "--max-running", "12", "--scene-cache-bytes", str(CACHE_BYTES)) as process:
        yield process


async def leave_stream(client: httpx.AsyncClient, sid: str, after: int) -> str:
    """Read ``after`` token events of a long answer, then close the connection."""
    if after < 0:  # leave before the response starts
        try:
            await asyncio.wait_for(client.post(f"/v1/scenes/{sid}/answer",
                                               json={"question": QUESTION, "max_new_tokens": 300, "stream": True, "ignore_eos": True}), 0.05)
        except TimeoutError:
            return "left early"
        return "finished"
    seen = 0
    async with client.stream("POST", f"/v1/scenes/{sid}/answer",
                             json={"question": QUESTION, "max_new_tokens": 300, "stream": True, "ignore_eos": True}) as response:
        assert response.status_code == 200
        async for line in response.aiter_lines():
            if line.startswith("data:"):
                if "details" in json.loads(line[5:]):
                    return "finished"
                seen += 1
                if seen >= after:
                    return "left mid-stream"  # leaving the block closes the connection
    return "finished"


async def leave_json(client: httpx.AsyncClient, sid: str, patience: float) -> str:
    try:
        await asyncio.wait_for(client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 300, "ignore_eos": True}),
                               patience)
    except TimeoutError:
        return "gave up"
    return "finished"


async def leave_upload(server: ServerProcess, body: bytes, cut: int | None) -> str:
    """Upload ``body``; with ``cut``, send that many bytes of it and hang up."""
    if cut is None:
        async with httpx.AsyncClient(base_url=server.url, timeout=60) as client:
            response = await client.post("/v1/scenes", content=body, headers=MSGPACK)
            assert response.status_code in (200, 201)
            return "uploaded"
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    writer.write(f"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
                 f"Content-Length: {len(body)}\r\n\r\n".encode() + body[:cut])
    await writer.drain()
    await asyncio.sleep(0.05)
    writer.close()
    return "hung up mid-body"


async def leave_occupancy(client: httpx.AsyncClient, sid: str, patience: float) -> str:
    try:
        await asyncio.wait_for(client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "dense"}), patience)
    except TimeoutError:
        return "gave up"
    return "finished"


def test_disconnect_storm_leaves_nothing_behind(server):
    rng = np.random.default_rng(7)
    with server.client() as client:
        scenes = [upload(client, lidar_scene(820 + i)) for i in range(2)]
        reference = client.post(f"/v1/scenes/{scenes[0]}/answer", json={"question": QUESTION, "max_new_tokens": 12}).json()
        before = metrics(client)
    upload_bodies = [encode_scene(lidar_scene(830 + i, num_points=20_000)) for i in range(NUM_UPLOADS)]

    async def storm():
        limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
        async with httpx.AsyncClient(base_url=server.url, timeout=120, limits=limits) as client:
            work = [leave_stream(client, scenes[i % 2], int(rng.integers(-1, 25))) for i in range(NUM_STREAMS)]
            work += [leave_json(client, scenes[i % 2], float(rng.uniform(0.05, 1.5))) for i in range(NUM_JSON)]
            work += [leave_upload(server, body, None if i % 2 else int(rng.integers(1, len(body))))
                     for i, body in enumerate(upload_bodies)]
            work += [leave_occupancy(client, scenes[i % 2], float(rng.uniform(0.01, 0.5))) for i in range(NUM_OCCUPANCY)]
            order = rng.permutation(len(work))
            return await asyncio.wait_for(asyncio.gather(*(work[i] for i in order)), timeout=300)

    started = time.monotonic()
    outcomes = asyncio.run(storm())
    left = sum(outcome in ("left early", "left mid-stream", "gave up", "hung up mid-body") for outcome in outcomes)
    assert left >= (NUM_STREAMS + NUM_JSON) // 2, outcomes  # it was a storm of leaving, not of finishing

    with server.client() as client:
        def settled() -> bool:
            now = metrics(client)
            return (metric(now, "drivepi_running_sequences") == 0
                    and all(metric(now, "drivepi_queue_depth", queue=q) == 0 for q in ("prefill", "occupancy", "trajectory", "decode")))

        assert wait_for(settled, timeout=120), "sequences or queue entries were left behind"
        after = metrics(client)

        def moved(name: str, **labels: str) -> float:
            return metric(after, name, **labels) - metric(before, name, **labels)

        assert moved("drivepi_cancellations_total") >= 1
        assert metric(after, "drivepi_scene_cache_bytes") <= CACHE_BYTES
        assert moved("drivepi_scene_cache_evictions_total") >= 1
        for status in ("500", "502", "503", "504"):
            assert moved("drivepi_requests_total", status=status) == 0, (status, server.log())
        assert "Traceback" not in server.log()  # a client leaving is not an error worth a stack trace
        # Far fewer tokens than 46 answers × 300 would take: the leavers' slots were freed.
        assert moved("drivepi_generated_tokens_total") < (NUM_STREAMS + NUM_JSON) * 300 / 2
        # The engine is unharmed: the same greedy answer, token for token (scenes[0] may have been evicted).
        if client.get(f"/v1/scenes/{scenes[0]}").status_code == 404:
            upload(client, lidar_scene(820))
        again = client.post(f"/v1/scenes/{scenes[0]}/answer", json={"question": QUESTION, "max_new_tokens": 12}).json()
        assert again["text"] == reference["text"] and again["usage"] == reference["usage"]
        assert client.get("/livez").json()["status"] == "alive"
    print(f"\nstorm of {len(outcomes)} clients, {left} left early, settled {time.monotonic() - started:.1f} s after it "
          f"began; {moved('drivepi_cancellations_total'):.0f} cancellations, "
          f"{moved('drivepi_scene_cache_evictions_total'):.0f} evictions, cache {metric(after, 'drivepi_scene_cache_bytes') / 2**20:.1f} MiB")
