"""Two real replicas behind nginx with scene affinity (deploy/local/replicas.py), on loopback.

Shows the scale-out design end to end: nginx hashes the scene id (from the path, or the client's
X-DrivePI-Scene-Id header on uploads), so repeated questions about one scene hit one replica's cache;
when that replica dies, the Python client's re-upload on 404 lands on the survivor and the answer is
the same. 30–50 s on a busy 2-core machine (~21 s of CPU, mostly the two model loads), so it is in
the default suite.
The tests run in file order on one cluster; the last one kills a replica.
"""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from drivepi.clients import SCENE_ID_HEADER, Client
from drivepi.clients.wire import encode_scene, scene_id

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "deploy" / "local"))
from replicas import NGINX, UPSTREAM_HEADER, LocalCluster  # noqa: E402

pytestmark = pytest.mark.skipif(not Path(NGINX).is_file(), reason="nginx is not installed (.ci/apt-packages lists it)")

QUESTION = "What is the safe action of the ego car?"
ASKED = 4
WORLD_SEED = 12


@pytest.fixture(scope="module")
def cluster():
    # No warm-up pass: readiness after the model load is enough here, and it halves the start-up.
    with LocalCluster(2, serve_args=("--no-warmup",)) as running:
        yield running


@pytest.fixture(scope="module")
def scene_body() -> bytes:
    """A synthetic-world scene: six cameras and multi-sweep LiDAR, like a nuScenes keyframe."""
    from drivepi.model.world import generate_scene

    scene, _ = generate_scene(11)
    return encode_scene(scene)


def cache_counters(replica) -> dict[str, float]:
    """The scene-cache hits, misses and cached scenes a replica reports on /metrics."""
    text = httpx.get(f"{replica.url}/metrics", timeout=10).text
    wanted = {"drivepi_scene_cache_hits_total": "hits", "drivepi_scene_cache_misses_total": "misses",
              "drivepi_scene_cache_scenes": "scenes"}
    return {wanted[s.name]: s.value for family in text_string_to_metric_families(text)
            for s in family.samples if s.name in wanted}


def upstream(response: httpx.Response) -> str:
    return response.headers[UPSTREAM_HEADER]


def test_each_scene_id_sticks_to_one_replica_and_ids_spread(cluster):
    """Routing alone (unknown ids answer 404 at once): path and upload header agree, ids spread over both."""
    seen = set()
    with httpx.Client(base_url=cluster.url, timeout=10) as http:
        for _ in range(24):
            sid = uuid.uuid4().hex * 2
            first = http.get(f"/v1/scenes/{sid}")
            assert first.status_code == 404
            assert upstream(http.get(f"/v1/scenes/{sid}/trajectory")) == upstream(first)
            # An (empty, so refused) upload that names the scene goes where the scene's questions go.
            upload = http.post("/v1/scenes", content=b"", headers={"content-type": "application/msgpack",
                                                                   SCENE_ID_HEADER: sid})
            assert upload.status_code == 400 and upstream(upload) == upstream(first)
            seen.add(upstream(first))
    assert seen == {replica.address for replica in cluster.replicas}


def test_questions_about_one_scene_hit_one_replicas_cache(cluster, scene_body):
    before = [cache_counters(replica) for replica in cluster.replicas]
    with Client(cluster.url) as client:
        sid = client.upload_scene(scene_body)
        answers = {client.answer(sid, QUESTION, max_new_tokens=16) for _ in range(ASKED)}
    assert len(answers) == 1 and answers.pop().strip()
    after = [cache_counters(replica) for replica in cluster.replicas]
    gained = [{key: a[key] - b[key] for key in a} for a, b in zip(after, before)]
    owner = max(range(2), key=lambda i: gained[i]["hits"])
    other = 1 - owner
    assert gained[owner]["hits"] >= ASKED and gained[owner]["scenes"] == 1
    # The other replica saw nothing of this scene: not the upload, not a question.
    assert gained[other] == {"hits": 0, "misses": 0, "scenes": 0}
    with httpx.Client(base_url=cluster.url, timeout=10) as http:
        assert cluster.replica_at(upstream(http.get(f"/v1/scenes/{sid}"))) is cluster.replicas[owner]


def test_world_scenes_and_chat_are_recovered_on_the_replica_that_lacks_them(cluster):
    """A world scene is made on whichever replica its POST reaches, and a chat request names its scene in the
    body, where nginx does not look. The client makes the scene again from its seed on the replica its id
    routes to, and sends chat requests with X-DrivePI-Scene-Id, so both end where the scene's questions go."""
    with Client(cluster.url) as client, httpx.Client(timeout=10) as http:
        sid = client.world_scene(seed=WORLD_SEED)
        owner = cluster.replica_at(upstream(http.get(f"{cluster.url}/v1/scenes/{sid}")))
        other = next(replica for replica in cluster.replicas if replica is not owner)
        http.delete(f"{owner.url}/v1/scenes/{sid}")  # wherever it was made, the owner now lacks it
        before = [cache_counters(replica) for replica in (owner, other)]
        answer = client.answer(sid, QUESTION, max_new_tokens=8)  # 404 on the owner → made again there → answer
        assert http.get(f"{owner.url}/v1/scenes/{sid}").status_code == 200
        chat = client.chat(sid, QUESTION, max_tokens=8)
        assert chat["choices"][0]["message"]["content"] == answer
        http.delete(f"{owner.url}/v1/scenes/{sid}")
        again = client.chat(sid, QUESTION, max_tokens=8)  # the chat itself recovers the lost scene
        assert again["choices"][0]["message"]["content"] == answer
        after = [cache_counters(replica) for replica in (owner, other)]
    gained_owner, gained_other = ({key: a[key] - b[key] for key in a} for a, b in zip(after, before))
    assert gained_owner["hits"] >= 1  # the first chat found the scene the answer had put back
    # Nothing of this reached the other replica: not the re-creations, not the chat requests.
    assert gained_other == {"hits": 0, "misses": 0, "scenes": 0}


def test_killing_the_owner_keeps_answers_coming_from_the_survivor(cluster, scene_body):
    sid = scene_id(scene_body)
    with httpx.Client(base_url=cluster.url, timeout=10) as http:
        owner = cluster.replica_at(upstream(http.get(f"/v1/scenes/{sid}")))
    survivor = next(replica for replica in cluster.replicas if replica is not owner)
    with Client(cluster.url) as client:
        assert client.upload_scene(scene_body) == sid  # the client keeps the body for re-uploads
        before = client.answer(sid, QUESTION, max_new_tokens=16)
        survivor_before = cache_counters(survivor)
        owner.kill()
        after = client.answer(sid, QUESTION, max_new_tokens=16)  # 404 on the survivor → re-upload → answer
        again = client.answer(sid, QUESTION, max_new_tokens=16)
        occupancy = client.occupancy(sid)
    assert after == before == again
    assert occupancy.labels.shape == (200, 200, 16)
    gained = {key: value - survivor_before[key] for key, value in cache_counters(survivor).items()}
    assert gained["scenes"] == 1 and gained["misses"] >= 1 and gained["hits"] >= 2
