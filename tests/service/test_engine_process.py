"""The engine in a process of its own (``EngineClient`` and ``python -m drivepi.service.core``): the same answers
as the reference path, errors by their type, cancels and evictions that reach across, and a core that dies
failing what waits on it instead of hanging it."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest
from support import MSGPACK, ServerProcess, error_of, lidar_scene, upload, wait_for
from support.engine import QUESTIONS, eventually, run

from drivepi.model.generation import SamplingParams
from drivepi.service.engine import EngineError, SceneNotFound
from drivepi.service.runtime import engine_client
from drivepi.service.settings import Settings


@pytest.fixture
def make_client():
    clients = []

    def make(observer=None, **settings):
        client = engine_client(Settings(**{"max_batch_wait_ms": 0, **settings}), observer)
        client.start()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.stop()


def test_answers_match_the_reference_and_the_metrics_arrive(make_client, engine_scenes, reference_answer,
                                                             observer_class):
    observer = observer_class()
    client = make_client(observer)
    for scene_id, scene in engine_scenes.items():
        assert client.add_scene(scene_id, scene)
        assert not client.add_scene(scene_id, scene)  # idempotent, as in one process
    jobs = [(scene_id, question, SamplingParams(max_new_tokens=6 + i)) for i, (scene_id, question) in
            enumerate((s, q) for s in engine_scenes for q in QUESTIONS[:2])]

    async def main():
        return await asyncio.gather(*(client.answer(*job) for job in jobs))

    for job, result in zip(jobs, run(main())):
        assert result.token_ids == reference_answer(*job).token_ids, job
    # The core's observer calls are replayed here: one first token per answer, its decode batches.
    assert len(observer.first_tokens) == len(jobs) and observer.batches["decode"]
    entry = client.entry("scene-0")
    assert entry.prefix_tokens == client.card["prefix_tokens"] and entry.nbytes > 0 and entry.num_points == 6_000


def test_errors_keep_their_type_and_the_core_carries_on(make_client, engine_scenes):
    client = make_client()
    client.add_scene("scene-0", engine_scenes["scene-0"])

    async def main():
        with pytest.raises(SceneNotFound, match="not cached"):
            await client.occupancy("missing")
        with pytest.raises(ValueError, match="exceed the 2048-token context"):
            await client.answer("scene-0", "Why? " * 400, SamplingParams(max_new_tokens=1500))
        with pytest.raises(ValueError, match="samples"):
            await client.trajectory("scene-0", 0)
        labels, flow = await client.occupancy("scene-0")
        waypoints = await client.trajectory("scene-0", 3, seed=5)
        return labels, flow, waypoints

    labels, flow, waypoints = run(main())
    assert labels.shape == flow.shape[:3] and flow.shape[3] == 2 and waypoints.shape == (3, 6, 2)
    assert client.entry("scene-0").has_occupancy


async def long_answer(client, scene_id: str, at_token: int, then) -> object:
    """Stream a long answer; at token ``at_token`` call ``then()`` and stop reading if it returns True."""
    stream = await client.generate(scene_id, QUESTIONS[0], SamplingParams(max_new_tokens=1000, ignore_eos=True))
    async for event in stream:
        if event.index == at_token and then():
            break
    return stream


def test_a_cancelled_stream_frees_its_slot_in_the_core(make_client, engine_scenes):
    client = make_client()
    client.add_scene("scene-1", engine_scenes["scene-1"])

    async def main():
        stream = await long_answer(client, "scene-1", 2, lambda: True)  # the consumer leaves: the stream tells the core
        await eventually(lambda: client.stats().running == 0)
        return stream

    assert run(main()).result is None


def test_an_eviction_in_the_core_reaches_the_mirror(make_client, engine_scenes):
    client = make_client(scene_cache_bytes=1 << 20)  # each scene's prefix is more than this: one fits

    async def main():
        client.add_scene("scene-2", engine_scenes["scene-2"])
        await client.prefix("scene-2")
        client.add_scene("scene-3", engine_scenes["scene-3"])
        await client.prefix("scene-3")
        await eventually(lambda: not client.has_scene("scene-2"), timeout=5)

    run(main())
    with pytest.raises(SceneNotFound):
        client.entry("scene-2")
    assert client.has_scene("scene-3") and client.stats().cache_entries == 1


def test_a_dead_core_fails_what_waits_and_refuses_more(make_client, engine_scenes):
    client = make_client()
    client.add_scene("scene-0", engine_scenes["scene-0"])

    started = time.monotonic()
    with pytest.raises(EngineError, match="died"):
        run(long_answer(client, "scene-0", 1, lambda: os.kill(client.process.pid, signal.SIGKILL)), timeout=30)
    assert time.monotonic() - started < 20 and not client.is_alive
    with pytest.raises(EngineError, match="died"):
        run(client.occupancy("scene-0"))


def core_pid(server: ServerProcess) -> int:
    children = server.children()
    assert len(children) == 1, children
    return children[0]


def test_server_with_a_dead_core_reports_it():
    with ServerProcess("--no-warmup") as server, server.client() as client:
        sid = upload(client, lidar_scene(700))
        assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTIONS[0], "max_new_tokens": 2}).status_code == 200
        os.kill(core_pid(server), signal.SIGKILL)
        assert wait_for(lambda: client.get("/livez").status_code == 503, timeout=10)
        assert error_of(client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTIONS[0]}), 503)["type"] == "engine_dead"
        assert client.post("/v1/scenes", content=b"x", headers=MSGPACK).status_code in (400, 503)


def test_an_upload_to_a_wedged_core_times_out(make_client, engine_scenes, monkeypatch):
    from drivepi.service.engine import client as client_module

    client = make_client()
    monkeypatch.setattr(client_module, "ADD_TIMEOUT_S", 0.5)
    os.kill(client.process.pid, signal.SIGSTOP)
    try:
        with pytest.raises(EngineError, match="did not take the scene"):
            client.add_scene("scene-1", engine_scenes["scene-1"])
    finally:
        os.kill(client.process.pid, signal.SIGCONT)
    # Once the core runs again it stores the scene it was sent, and the mirror learns of it.
    run(eventually(lambda: client.has_scene("scene-1"), timeout=10))


def test_the_allocator_setting_leaves_an_operators_own_alone(monkeypatch):
    from drivepi.service.runtime import tune_allocator

    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")  # the Docker image's choice: flat memory
    assert tune_allocator() is False
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    assert tune_allocator() is True  # glibc: the engine core's thresholds
