"""The Python clients against a real server: typed results, streaming, recovering lost scenes (uploads and
world scenes) on 404, retries on 429, and the same verbs sync and async."""

from __future__ import annotations

import asyncio
import inspect

import httpx
import numpy as np
import pytest
from support import ServerProcess, free_port

from drivepi.clients import AsyncClient, Client, DrivePIError
from drivepi.clients.wire import GRID_SHAPE, MOVABLE_CLASSES, Ego, Scene, encode_scene, scene_id

QUESTION = "What is the safe action of the ego car?"


@pytest.fixture(scope="module")
def server_url():
    with ServerProcess("--no-warmup", "--max-running", "1", "--max-queue", "1") as server:
        yield server.url


def _scene(seed: int) -> Scene:
    rng = np.random.default_rng(seed)
    points = (rng.standard_normal((4000, 5)) * 8).astype(np.float32)
    points[:, 4] = np.abs(points[:, 4]) / 40
    return Scene(lidar_points=points, ego=Ego(velocity=(4.0, 0.0), command="straight"))


def test_client_session(server_url):
    scene = _scene(0)
    with Client(server_url) as client:
        sid = client.upload_scene(scene)
        assert sid == scene_id(encode_scene(scene))
        text = client.answer(sid, "What is the safe action of the ego car?", max_new_tokens=4)
        tokens = list(client.stream_answer(sid, "What is the safe action of the ego car?", max_new_tokens=4))
        assert "".join(tokens) == text  # greedy: the stream spells the same answer
        occupancy = client.occupancy(sid)
        assert occupancy.labels.shape == GRID_SHAPE and occupancy.flow.shape == (*GRID_SHAPE, 2)
        trajectory = client.trajectory(sid, samples=2, seed=3)
        assert trajectory.waypoints.shape == (6, 2) and trajectory.samples.shape == (2, 6, 2)
        assert client.models()["preset"] == "tiny"
        agents = client.agents(sid, min_score=0.3)
        assert agents["scene_id"] == sid and all(a["score"] >= 0.3 and len(a["center"]) == 3 for a in agents["agents"])
        assert set(agents["counts"]) == set(MOVABLE_CLASSES)
        assert client.health()
        png = client.bev_png(sid, z_min=0.0, z_max=2.0)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        with pytest.raises(DrivePIError) as error:
            client.bev_png(sid, z_min=3.0, z_max=1.0)
        assert error.value.status == 422 and "z_min" in error.value.message


def test_reupload_on_404(server_url):
    scene = _scene(1)
    with Client(server_url) as client:
        sid = client.upload_scene(scene)
        assert httpx.delete(f"{server_url}/v1/scenes/{sid}").status_code == 204
        assert client.answer(sid, "Describe the driving scene.", max_new_tokens=2)  # re-uploaded transparently
        with pytest.raises(DrivePIError) as error:
            Client(server_url).answer("0" * 64, "Describe the driving scene.")  # never uploaded: a real 404
        assert error.value.status == 404 and error.value.type == "scene_not_found"


def test_infer_one_round_trip_agrees_with_the_separate_routes(server_url):
    with Client(server_url) as client:
        result = client.infer(_scene(2), "What is the safe action of the ego car?", max_new_tokens=3)
        trajectory = client.trajectory(result.scene_id)
    assert result.occupancy.labels.shape == GRID_SHAPE
    assert result.answer is not None and result.answer.usage["completion_tokens"] <= 3
    # The same plan and the same command as GET …/trajectory (both default to the plan of seed 0).
    assert result.trajectory.command == trajectory.command == "straight"
    assert np.allclose(result.trajectory.waypoints, trajectory.waypoints)


def test_world_scene_and_chat_recover_a_lost_scene(server_url):
    with Client(server_url) as client:
        sid = client.world_scene(seed=21)
        first = client.answer(sid, QUESTION, max_new_tokens=4)
        assert httpx.delete(f"{server_url}/v1/scenes/{sid}").status_code == 204
        assert client.answer(sid, QUESTION, max_new_tokens=4) == first  # generated again from its seed
        assert httpx.delete(f"{server_url}/v1/scenes/{sid}").status_code == 204
        reply = client.chat(sid, QUESTION, max_tokens=4)  # the OpenAI route recovers the same way
        assert reply["object"] == "chat.completion" and reply["choices"][0]["message"]["content"] == first
        with pytest.raises(DrivePIError) as error:
            client.chat("0" * 64, QUESTION)  # a scene this client never made: a real 404
        assert error.value.status == 404 and error.value.type == "scene_not_found"


def test_sync_and_async_clients_have_the_same_verbs():
    def verbs(cls) -> set[str]:
        return {name for name, _ in inspect.getmembers(cls, inspect.isfunction) if not name.startswith("_")}

    assert verbs(Client) == verbs(AsyncClient)
    assert {"answer", "stream_answer", "chat", "world_scene", "wait_ready"} <= verbs(Client)


def test_wait_ready_waits_for_a_server_and_gives_up_on_none(server_url):
    with Client(server_url) as client:
        assert client.wait_ready(timeout=5) is client
    with Client(f"http://127.0.0.1:{free_port()}") as nobody, pytest.raises(TimeoutError, match="not ready"):
        nobody.wait_ready(timeout=0.5)


def test_async_client_retries_429(server_url):
    """One decode slot and a queue of one: a burst overflows, and the client's retries absorb the 429s."""
    async def main() -> list[str]:
        async with AsyncClient(server_url, max_retries=100, backoff=0.05) as client:
            sid = await client.upload_scene(_scene(3))
            streamed = [token async for token in client.stream_answer(sid, "Describe the driving scene.", max_new_tokens=2)]
            assert streamed
            return await asyncio.gather(*[client.answer(sid, "Describe the driving scene.", max_new_tokens=8)
                                          for _ in range(6)])

    answers = asyncio.run(main())
    assert len(answers) == 6 and len(set(answers)) == 1
    metrics = httpx.get(f"{server_url}/metrics").text
    rejected = [line for line in metrics.splitlines() if line.startswith('drivepi_rejections_total{reason="overloaded"}')]
    assert rejected and float(rejected[0].split()[-1]) > 0  # the burst really was refused, then retried
