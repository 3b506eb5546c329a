"""The HTTP API of DESIGN §4 against one real uvicorn server on loopback, with httpx.

One server serves the whole module (model loading is the slow part); each test uploads scenes of its
own, so the order of the tests does not matter.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
import pytest
from support import (
    MSGPACK,
    NUSCENES_SAMPLE,
    ServerProcess,
    error_of,
    lidar_scene,
    metric,
    metrics,
    nuscenes_scene,
    sse_events,
    upload,
    wait_for,
)

from drivepi.clients.wire import (
    CLASSES,
    FREE_LABEL,
    GRID_SHAPE,
    MOVABLE_CLASSES,
    decode_occupancy,
    encode_scene,
)
from drivepi.model.world.dataengine import parse_caption

QUESTION = "What is the safe action of the ego car?"


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--no-warmup", "--max-batch-wait-ms", "20") as process:
        yield process


@pytest.fixture(scope="module")
def client(server):
    with server.client() as client:
        yield client


@pytest.fixture(scope="module")
def scene_body(scene_factory) -> bytes:
    """Two cameras (nuScenes-like intrinsics, rigid cam_to_ego) and ten sweeps of LiDAR."""
    return encode_scene(scene_factory(11, cameras=2))


@pytest.fixture(scope="module")
def ready_scene(client) -> str:
    """A scene with its prefix computed, for tests that need any good scene."""
    sid = upload(client, lidar_scene(500))
    assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200
    return sid


def stream_answer(client, sid: str, **body) -> list[dict]:
    with client.stream("POST", f"/v1/scenes/{sid}/answer", json={"stream": True, **body}) as response:
        assert response.status_code == 200, response.read()
        assert response.headers["content-type"].startswith("text/event-stream")
        return list(sse_events(response.iter_lines()))


# ------------------------------------------------------------------------------------------ a session


def test_whole_user_session(client, scene_body):
    created = client.post("/v1/scenes", content=scene_body, headers=MSGPACK)
    assert created.status_code == 201, created.text
    sid = created.json()["scene_id"]
    assert sid == hashlib.sha256(scene_body).hexdigest()
    assert created.headers["location"] == f"/v1/scenes/{sid}"
    again = client.post("/v1/scenes", content=scene_body, headers=MSGPACK)
    assert again.status_code == 200 and again.json()["scene_id"] == sid  # idempotent

    status = client.get(f"/v1/scenes/{sid}").json()
    assert status["scene_id"] == sid and status["num_cameras"] == 2 and status["num_points"] > 10_000
    assert status["status"] in ("pending", "ready") and status["bytes"] > 0

    # Streamed, TGI format: tokens one by one, the last event carries the text and details.
    events = stream_answer(client, sid, question=QUESTION, max_new_tokens=6)
    assert events and all("error" not in event for event in events)
    assert [event["index"] for event in events] == list(range(len(events)))
    assert all(event["generated_text"] is None and "details" not in event for event in events[:-1])
    assert all({"id", "text"} <= set(event["token"]) for event in events)
    final = events[-1]
    details = final["details"]
    assert final["generated_text"] == "".join(event["token"]["text"] for event in events)
    assert details["finish_reason"] in ("length", "eos_token", "stop_sequence")
    assert details["generated_tokens"] >= len(events) and details["prompt_tokens"] > 0
    if details["finish_reason"] == "length":
        assert details["generated_tokens"] == len(events) == 6

    # Not streamed: the same greedy answer as JSON.
    answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 6})
    assert answer.status_code == 200
    body = answer.json()
    assert body["text"] == final["generated_text"] and body["finish_reason"] == details["finish_reason"]
    assert body["usage"] == {"prompt_tokens": details["prompt_tokens"], "completion_tokens": details["generated_tokens"],
                             "total_tokens": details["prompt_tokens"] + details["generated_tokens"]}
    assert body["timings"]["total_ms"] > 0
    assert client.get(f"/v1/scenes/{sid}").json()["status"] == "ready"

    # Dense and sparse occupancy describe the same voxels.
    dense_response = client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "dense"})
    sparse_response = client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "sparse"})
    for response in (dense_response, sparse_response):
        assert response.status_code == 200 and response.headers["content-type"] == "application/msgpack"
    dense, sparse = decode_occupancy(dense_response.content), decode_occupancy(sparse_response.content)
    assert dense.scene_id == sparse.scene_id == sid
    assert dense.labels.shape == sparse.labels.shape == GRID_SHAPE
    assert dense.labels.max() <= FREE_LABEL
    np.testing.assert_array_equal(dense.labels, sparse.labels)
    occupied = dense.labels != FREE_LABEL
    assert dense.flow is not None and sparse.flow is not None
    np.testing.assert_array_equal(dense.flow[occupied], sparse.flow[occupied])
    no_flow = client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "sparse", "flow": "false"})
    assert decode_occupancy(no_flow.content).flow is None

    # Trajectory: one plan, or several samples reproducible with a seed.
    plan = client.get(f"/v1/scenes/{sid}/trajectory").json()
    assert np.asarray(plan["waypoints"]).shape == (6, 2) and plan["dt"] == 0.5 and plan["frame"] == "ego"
    assert plan["command"] == "right" and "samples" not in plan  # seed 11 → command 11 % 3
    drawn = [client.get(f"/v1/scenes/{sid}/trajectory", params={"samples": 3, "seed": 7}).json() for _ in range(2)]
    assert drawn[0] == drawn[1]
    assert np.asarray(drawn[0]["samples"]).shape == (3, 6, 2)
    assert drawn[0]["waypoints"] == drawn[0]["samples"][0]

    card = client.get("/v1/models").json()["data"][0]
    assert card["classes"] == list(CLASSES) and card["grid"]["shape"] == list(GRID_SHAPE)
    assert card["device"] == "cpu" and card["dtype"] == "float32" and isinstance(card["trained"], bool)

    assert client.delete(f"/v1/scenes/{sid}").status_code == 204
    error_of(client.get(f"/v1/scenes/{sid}"), 404)
    assert error_of(client.delete(f"/v1/scenes/{sid}"), 404)["type"] == "scene_not_found"


def test_infer_one_shot(client):
    scene = encode_scene(lidar_scene(501))
    request = {"scene": scene, "question": QUESTION, "max_new_tokens": 3, "samples": 2, "seed": 1, "encoding": "dense"}
    response = client.post("/v1/infer", content=msgpack.packb(request, use_bin_type=True), headers=MSGPACK)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/msgpack"
    out = msgpack.unpackb(response.content, raw=False)
    assert out["format"] == "drivepi.infer/1" and out["scene_id"] == hashlib.sha256(scene).hexdigest()
    occupancy = decode_occupancy(out["occupancy"])
    assert occupancy.labels.shape == GRID_SHAPE and occupancy.flow is not None
    assert np.asarray(out["trajectory"]["waypoints"]).shape == (6, 2)
    assert np.asarray(out["trajectory"]["samples"]).shape == (2, 6, 2)
    assert out["answer"]["text"] and out["answer"]["usage"]["completion_tokens"] <= 3

    # The scene stays cached: the same voxels by id, and a second infer without a question.
    by_id = decode_occupancy(client.get(f"/v1/scenes/{out['scene_id']}/occupancy").content)
    np.testing.assert_array_equal(by_id.labels, occupancy.labels)
    quiet = client.post("/v1/infer", content=msgpack.packb({"scene": scene}), headers=MSGPACK)
    assert quiet.status_code == 200 and "answer" not in msgpack.unpackb(quiet.content)


def test_real_nuscenes_frame(client):
    scene = nuscenes_scene()
    if scene is None:
        pytest.skip(f"the nuScenes sample is not at {NUSCENES_SAMPLE} (set DRIVEPI_NUSCENES_SAMPLE)")
    sid = upload(client, scene)
    status = client.get(f"/v1/scenes/{sid}").json()
    assert status["num_cameras"] == 6 and status["num_points"] == len(scene.lidar_points)
    answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": "Describe the driving scene.", "max_new_tokens": 4})
    assert answer.status_code == 200, answer.text
    assert answer.json()["usage"]["completion_tokens"] >= 1
    occupancy = decode_occupancy(client.get(f"/v1/scenes/{sid}/occupancy").content)
    assert occupancy.labels.shape == GRID_SHAPE
    assert np.isfinite(client.get(f"/v1/scenes/{sid}/trajectory").json()["waypoints"]).all()
    assert client.delete(f"/v1/scenes/{sid}").status_code == 204


# ------------------------------------------------------------------------------------------ sharing


def test_concurrent_clients_share_one_prefill(server, scene_factory):
    body = encode_scene(scene_factory(12, cameras=6))  # cameras make decoding slow enough for the two to overlap
    with server.client() as probe:
        before = metrics(probe)

    def session(_: int) -> tuple[int, dict]:
        with server.client() as client:
            uploaded = client.post("/v1/scenes", content=body, headers=MSGPACK)
            sid = uploaded.json()["scene_id"]
            answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 3})
            return uploaded.status_code, answer.json()

    with ThreadPoolExecutor(2) as pool:
        (first_status, first), (second_status, second) = pool.map(session, range(2))
    assert sorted([first_status, second_status]) == [200, 201]  # one decode, shared
    assert first["text"] == second["text"]
    with server.client() as probe:
        after = metrics(probe)
    # One prefill batch holding one scene, for two clients (batch_size's count = batches, sum = scenes).
    for sample in ("drivepi_batch_size_count", "drivepi_batch_size_sum"):
        assert metric(after, sample, stage="prefill") - metric(before, sample, stage="prefill") == 1


# ------------------------------------------------------------------------------------------ bad inputs


def _tampered(scene_body: bytes, change) -> bytes:
    raw = msgpack.unpackb(scene_body, raw=False)
    change(raw)
    return msgpack.packb(raw, use_bin_type=True)


def _nan_points(raw: dict) -> None:
    points = np.frombuffer(raw["lidar"]["points"]["data"], dtype="<f4").copy()
    points[7] = np.nan
    raw["lidar"]["points"]["data"] = points.tobytes()


def _negative_lag(raw: dict) -> None:
    points = np.frombuffer(raw["lidar"]["points"]["data"], dtype="<f4").reshape(-1, 5).copy()  # (P, 5)
    points[3, 4] = -0.1
    raw["lidar"]["points"]["data"] = points.tobytes()


def _sheared_camera(raw: dict) -> None:
    raw["cameras"][1]["cam_to_ego"][0][1] += 0.5  # the rotation part is no longer orthonormal


def _bad_intrinsics(raw: dict) -> None:
    raw["cameras"][0]["intrinsics"][0][0] = -1.0


def _broken_image(raw: dict) -> None:
    raw["cameras"][0]["image"] = b"\xff\xd8 not really a jpeg"


SCENE_CASES = {
    # name: (body from the good scene body, status, error type, field the message names)
    "not msgpack": (lambda body: b"\xc1\x00garbage", 400, "malformed_body", "body"),
    "trailing bytes": (lambda body: body + b"\x00", 400, "malformed_body", "body"),
    "not a map": (lambda body: msgpack.packb([1, 2, 3]), 400, "malformed_body", "body"),
    "NaN point": (lambda body: _tampered(body, _nan_points), 422, "invalid_scene", "lidar.points"),
    "negative time lag": (lambda body: _tampered(body, _negative_lag), 422, "invalid_scene", "lidar.points"),
    "non-rigid cam_to_ego": (lambda body: _tampered(body, _sheared_camera), 422, "invalid_scene", "cameras[1].cam_to_ego"),
    "bad intrinsics": (lambda body: _tampered(body, _bad_intrinsics), 422, "invalid_scene", "cameras[0].intrinsics"),
    "broken JPEG": (lambda body: _tampered(body, _broken_image), 422, "invalid_scene", "cameras[0].image"),
    "wrong format": (lambda body: _tampered(body, lambda raw: raw.update(format="x/1")), 422, "invalid_scene", "format"),
    "unknown field": (lambda body: _tampered(body, lambda raw: raw.update(radar=1)), 422, "invalid_scene", "radar"),
}


@pytest.mark.parametrize("case", SCENE_CASES, ids=list(SCENE_CASES))
def test_bad_scene_upload(client, scene_body, ready_scene, case):
    make, status, type_, field = SCENE_CASES[case]
    error = error_of(client.post("/v1/scenes", content=make(scene_body), headers=MSGPACK), status, field)
    assert error["type"] == type_
    assert client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200


ANSWER_CASES = {
    # name: (JSON body, status, field)
    "top_p 0": ({"question": QUESTION, "top_p": 0}, 422, "top_p"),
    "max_new_tokens 0": ({"question": QUESTION, "max_new_tokens": 0}, 422, "max_new_tokens"),
    "negative temperature": ({"question": QUESTION, "temperature": -1}, 422, "temperature"),
    "unknown field": ({"question": QUESTION, "beam_width": 4}, 422, "beam_width"),
    "no question": ({"max_new_tokens": 4}, 422, "question"),
    "empty question": ({"question": ""}, 422, "question"),
    "question too long": ({"question": "why? " * 1000}, 422, "question"),
    "too many stop strings": ({"question": QUESTION, "stop": ["x"] * 9}, 422, "stop"),
    "longer than the context": ({"question": "why? " * 700, "max_new_tokens": 1024}, 422, "question"),
}


@pytest.mark.parametrize("case", ANSWER_CASES, ids=list(ANSWER_CASES))
def test_bad_answer_parameters(client, ready_scene, case):
    body, status, field = ANSWER_CASES[case]
    error = error_of(client.post(f"/v1/scenes/{ready_scene}/answer", json=body), status, field)
    assert error["type"] == "invalid_parameter"
    assert client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200


def test_other_bad_requests(client, scene_body, ready_scene):
    """Malformed JSON, unknown scenes, wrong content types, bad query parameters and infer bodies."""
    answer_url = f"/v1/scenes/{ready_scene}/answer"
    error_of(client.post(answer_url, content=b"{not json", headers={"content-type": "application/json"}), 400)
    unknown = "0" * 64
    for method, url in (("GET", f"/v1/scenes/{unknown}"), ("GET", f"/v1/scenes/{unknown}/occupancy"),
                        ("GET", f"/v1/scenes/{unknown}/trajectory"), ("GET", f"/v1/scenes/{unknown}/agents"),
                        ("DELETE", f"/v1/scenes/{unknown}")):
        assert error_of(client.request(method, url), 404, unknown)["type"] == "scene_not_found"
    error_of(client.post(f"/v1/scenes/{unknown}/answer", json={"question": QUESTION}), 404, unknown)
    for content_type in ("application/json", "text/plain", None):
        headers = {"content-type": content_type} if content_type else {}
        error = error_of(client.post("/v1/scenes", content=scene_body, headers=headers), 415, "application/msgpack")
        assert error["type"] == "unsupported_media_type"
    error_of(client.post("/v1/infer", json={"scene": "x"}), 415, "application/msgpack")
    error_of(client.post("/v1/scenes", content=b"", headers=MSGPACK), 400, "body")
    error_of(client.get(f"/v1/scenes/{ready_scene}/trajectory", params={"samples": 0}), 422, "samples")
    error_of(client.get(f"/v1/scenes/{ready_scene}/agents", params={"min_score": 1.5}), 422, "min_score")
    floor = client.get("/v1/models").json()["data"][0]["objects"]["velocity_from"]
    error_of(client.get(f"/v1/scenes/{ready_scene}/agents", params={"min_score": floor / 2}), 422, "min_score")
    error_of(client.get(f"/v1/scenes/{ready_scene}/trajectory", params={"seed": -1}), 422, "seed")
    error_of(client.get(f"/v1/scenes/{ready_scene}/occupancy", params={"encoding": "rle"}), 422, "encoding")
    for request, field in (({"question": QUESTION}, "scene"), ({"scene": "text"}, "scene"),
                           ({"scene": scene_body, "beam": 2}, "beam"), ({"scene": scene_body, "samples": 0}, "samples"),
                           ({"scene": scene_body, "top_p": 0.0}, "top_p"), ({"scene": scene_body, "question": ""}, "question")):
        error_of(client.post("/v1/infer", content=msgpack.packb(request, use_bin_type=True), headers=MSGPACK), 422, field)
    error_of(client.post("/v1/infer", content=b"\xc1", headers=MSGPACK), 400, "body")
    error_of(client.get("/v1/nothing-here"), 404)
    # The server is unharmed.
    assert client.get("/readyz").status_code == 200
    assert client.post(answer_url, json={"question": QUESTION, "max_new_tokens": 2}).json()["usage"]["completion_tokens"] >= 1


# ------------------------------------------------------------------------------------------ metrics

DOCUMENTED = (
    "drivepi_requests_total", "drivepi_request_duration_seconds", "drivepi_queue_time_seconds", "drivepi_batch_size",
    "drivepi_time_to_first_token_seconds", "drivepi_inter_token_latency_seconds", "drivepi_generated_tokens_total",
    "drivepi_scene_cache_bytes", "drivepi_scene_cache_hits_total", "drivepi_scene_cache_misses_total",
    "drivepi_rejections_total", "drivepi_queue_depth", "drivepi_model_info", "drivepi_running_sequences",
    "drivepi_cancellations_total", "drivepi_preprocess_seconds",
)


def test_metrics_names_and_values_move(client):
    text = client.get("/metrics").text
    for name in DOCUMENTED:
        assert re.search(rf"^# TYPE {name} ", text, re.M), name
    before = metrics(client)
    assert metric(before, "drivepi_model_info", device="cpu", dtype="float32") == 1

    sid = upload(client, lidar_scene(503))
    answered = client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 5}).json()
    client.get(f"/v1/scenes/{sid}/occupancy")
    client.get(f"/v1/scenes/{'f' * 64}")
    after = metrics(client)

    def moved(name: str, **labels: str) -> float:
        return metric(after, name, **labels) - metric(before, name, **labels)

    assert moved("drivepi_requests_total", endpoint="POST /v1/scenes", status="201") == 1
    assert moved("drivepi_requests_total", endpoint="POST /v1/scenes/{sid}/answer", status="200") == 1
    assert moved("drivepi_requests_total", endpoint="GET /v1/scenes/{sid}", status="404") == 1
    assert moved("drivepi_request_duration_seconds_count", endpoint="GET /v1/scenes/{sid}/occupancy") == 1
    # The counter counts decode work: the sampled end-of-answer token too, which the answer's usage leaves out.
    ended_on_eos = answered["finish_reason"] == "eos_token"
    assert moved("drivepi_generated_tokens_total") == answered["usage"]["completion_tokens"] + ended_on_eos
    assert moved("drivepi_time_to_first_token_seconds_count") == 1
    assert moved("drivepi_inter_token_latency_seconds_count") == answered["usage"]["completion_tokens"] - 1
    assert moved("drivepi_queue_time_seconds_count", stage="prefill") == 1
    assert moved("drivepi_queue_time_seconds_count", stage="decode") == 1
    assert moved("drivepi_batch_size_count", stage="occupancy") >= 1
    assert moved("drivepi_batch_size_count", stage="decode") >= 1
    assert moved("drivepi_preprocess_seconds_count") == 1
    assert moved("drivepi_scene_cache_hits_total") >= 1 and moved("drivepi_scene_cache_misses_total") >= 1
    assert moved("drivepi_scene_cache_bytes") > 0
    assert metric(after, "drivepi_queue_depth", queue="prefill") == 0 and metric(after, "drivepi_running_sequences") == 0
    client.delete(f"/v1/scenes/{sid}")
    assert metric(metrics(client), "drivepi_scene_cache_bytes") < metric(after, "drivepi_scene_cache_bytes")


# ------------------------------------------------------------------------------------------ cancellation


def test_client_disconnect_cancels_the_stream(server, client, ready_scene):
    before = metrics(client)
    with server.client() as streaming:
        with streaming.stream("POST", f"/v1/scenes/{ready_scene}/answer",
                              json={"question": QUESTION, "max_new_tokens": 1000, "stream": True, "ignore_eos": True}) as response:
            events = sse_events(response.iter_lines())
            tokens = [next(events), next(events)]
        # Leaving the block closes the connection after two tokens.
    assert [token["index"] for token in tokens] == [0, 1]

    def freed() -> bool:
        now = metrics(client)
        return (metric(now, "drivepi_running_sequences") == 0
                and metric(now, "drivepi_cancellations_total") > metric(before, "drivepi_cancellations_total"))

    assert wait_for(freed, timeout=20)
    generated = metric(metrics(client), "drivepi_generated_tokens_total") - metric(before, "drivepi_generated_tokens_total")
    assert generated < 1000  # stopped long before max_new_tokens
    assert client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200


def test_client_giving_up_on_a_json_answer_cancels_it(server, client, ready_scene):
    before = metrics(client)
    with server.client(timeout=1.0) as impatient, pytest.raises(httpx.ReadTimeout):
        impatient.post(f"/v1/scenes/{ready_scene}/answer",
                       json={"question": QUESTION, "max_new_tokens": 1000, "ignore_eos": True})

    def freed() -> bool:
        now = metrics(client)
        return (metric(now, "drivepi_running_sequences") == 0
                and metric(now, "drivepi_cancellations_total") > metric(before, "drivepi_cancellations_total"))

    assert wait_for(freed, timeout=20)
    assert client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200


# ------------------------------------------------------------------------------------------ headers, health, spec


def test_request_id_and_timing_headers(client, ready_scene):
    sent = client.get("/livez", headers={"X-Request-Id": "trace-42"})
    assert sent.headers["x-request-id"] == "trace-42"
    generated = {client.get("/livez").headers["x-request-id"] for _ in range(2)}
    assert len(generated) == 2 and all(re.fullmatch(r"[0-9a-f]{32}", rid) for rid in generated)
    assert float(sent.headers["x-total-time-ms"]) >= 0

    answer = client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 2},
                         headers={"x-request-id": "answer-1"})
    assert answer.headers["x-request-id"] == "answer-1"
    for header in ("x-total-time-ms", "x-inference-time-ms", "x-queue-time-ms"):
        assert float(answer.headers[header]) >= 0, header
    assert float(client.get(f"/v1/scenes/{ready_scene}/occupancy").headers["x-inference-time-ms"]) >= 0
    missing = client.get(f"/v1/scenes/{'e' * 64}", headers={"x-request-id": "lost-1"})
    assert missing.status_code == 404 and missing.headers["x-request-id"] == "lost-1"
    with client.stream("POST", f"/v1/scenes/{ready_scene}/answer",
                       json={"question": QUESTION, "max_new_tokens": 1, "stream": True},
                       headers={"x-request-id": "stream-1"}) as streamed:
        assert streamed.headers["x-request-id"] == "stream-1" and "x-total-time-ms" in streamed.headers
        streamed.read()


def test_health(client):
    assert client.get("/livez").json()["status"] == "alive"
    assert client.get("/readyz").json() == {"status": "ready"}


def test_openapi_documents_the_real_bodies(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for path in ("/v1/scenes", "/v1/infer"):
        body = paths[path]["post"]["requestBody"]
        assert "application/msgpack" in body["content"], path
        assert body["content"]["application/msgpack"]["schema"]["format"] == "binary"
    assert "application/msgpack" in paths["/v1/infer"]["post"]["responses"]["200"]["content"]
    assert "application/msgpack" in paths["/v1/scenes/{sid}/occupancy"]["get"]["responses"]["200"]["content"]
    answer = paths["/v1/scenes/{sid}/answer"]["post"]
    assert "text/event-stream" in answer["responses"]["200"]["content"]
    assert "application/json" in answer["requestBody"]["content"]

    def resolve(schema: dict) -> dict:
        while "$ref" in schema:
            schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
        return schema

    for status in ("400", "401", "404", "413", "415", "422", "429", "503"):
        for path, method in (("/v1/scenes", "post"), ("/v1/scenes/{sid}/answer", "post"), ("/v1/infer", "post")):
            error = resolve(paths[path][method]["responses"][status]["content"]["application/json"]["schema"])
            inner = resolve(error["properties"]["error"])
            assert error["required"] == ["error"] and {"type", "message"} <= set(inner["properties"]), (path, status)


def test_next_request_after_everything(client, ready_scene):
    """Whatever ran before, the shared server still answers normally and quickly."""
    started = time.perf_counter()
    body = client.post(f"/v1/scenes/{ready_scene}/answer", json={"question": QUESTION, "max_new_tokens": 2}).json()
    assert body["usage"]["completion_tokens"] >= 1 and time.perf_counter() - started < 30


# ------------------------------------------------------------------------------------------ grounded answers


def test_answers_say_what_the_other_routes_of_the_same_scene_return(client):
    """The text and the msgpack/JSON outputs of the same scene cannot disagree: the plan and the velocity are
    written from the heads, and the status answer follows the occupancy route (the shipped model)."""
    created = client.post("/v1/world/scenes", json={"seed": 1000})
    assert created.status_code in (200, 201), created.text
    sid = created.json()["scene_id"]
    trajectory = "Predict the future 6-frame trajectory of the ego car in the last."
    for seed in (None, 5):
        body = {"question": trajectory, "max_new_tokens": 120, **({"seed": seed} if seed is not None else {})}
        text = client.post(f"/v1/scenes/{sid}/answer", json=body).json()["text"]
        plan = client.get(f"/v1/scenes/{sid}/trajectory", params={} if seed is None else {"seed": seed}).json()
        steps = [(float(x), float(y)) for x, y in re.findall(r"\((-?\d+\.\d+), (-?\d+\.\d+)\)", text)]
        assert len(steps) == 6, text
        assert np.abs(np.cumsum(steps, axis=0) - np.asarray(plan["waypoints"])).max() <= 0.05, (text, plan)

    # A caption's "Nearby" and "In the grid" are the agents route's agents and counts.
    caption = parse_caption(client.post(f"/v1/scenes/{sid}/answer", json={"question": "Describe the driving scene.",
                                                                          "max_new_tokens": 400}).json()["text"])
    found = client.get(f"/v1/scenes/{sid}/agents").json()
    assert found["format"] == "drivepi.agents/1" and found["agents"] and found["min_score"] == 0.6
    assert all(a["score"] >= 0.6 and a["label"] in MOVABLE_CLASSES for a in found["agents"])
    nearby = sorted(((math.hypot(*a["center"][:2]), a) for a in found["agents"] if math.hypot(*a["center"][:2]) <= 30),
                    key=lambda pair: pair[0])[:8]
    assert [(o.name, o.distance) for o in caption.objects] == [(a["label"], round(d, 1)) for d, a in nearby]
    assert caption.counts == {name: round(c) for name, c in found["counts"].items() if round(c)}
    weaker = client.get(f"/v1/scenes/{sid}/agents", params={"min_score": 0.3}).json()["agents"]
    assert len(weaker) > len(found["agents"]) and weaker[: len(found["agents"])] == found["agents"]

    occupancy = decode_occupancy(client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "dense"}).content)
    movable = np.argwhere(occupancy.labels < 8)
    free = np.argwhere(occupancy.labels == FREE_LABEL)
    for i, j, k in [*movable[:: max(1, len(movable) // 3)][:3], free[len(free) // 2]]:
        position = f"<OCC>({i}, {j}, {k})</OCC>"
        status = client.post(f"/v1/scenes/{sid}/answer",
                             json={"question": f"Is the position {position} occupied?"}).json()["text"]
        assert status == ("No." if occupancy.labels[i, j, k] == FREE_LABEL else "Yes."), (position, status)
        label = occupancy.labels[i, j, k]
        if label != FREE_LABEL:
            question = (f"What object is occupying position {position}? If there is an object, please provide its "
                        "name and predict the velocity; otherwise, answer 'free'.")
            answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": question, "max_new_tokens": 40}).json()
            velocity = re.search(r"\{vx: (-?\d+\.\d+), vy: (-?\d+\.\d+)\}", answer["text"])
            assert velocity is not None, answer
            np.testing.assert_allclose([float(v) for v in velocity.groups()], occupancy.flow[i, j, k], atol=0.011)
