"""Server settings and lifecycle against real uvicorn processes: API key, body limit, overload, SIGTERM drain."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from support import (
    MSGPACK,
    ServerProcess,
    error_of,
    lidar_scene,
    metric,
    metrics,
    sse_events,
    upload,
    wait_for,
)

from drivepi.clients.wire import encode_scene

QUESTION = "What is the safe action of the ego car?"
KEY = "s3cret-key"
MAX_BODY = 100_000  # a 2,000-point scene is ~40 kB; 10,000 points are ~200 kB


@pytest.fixture(scope="module")
def guarded():
    """A server with an API key, a small body limit and room for one running and one waiting answer."""
    args = ("--no-warmup", "--api-key", KEY, "--max-body-bytes", str(MAX_BODY), "--max-queue", "1",
            "--max-running", "1")
    with ServerProcess(*args) as process:
        yield process


@pytest.fixture(scope="module")
def client(guarded):
    with guarded.client(headers={"Authorization": f"Bearer {KEY}"}) as client:
        yield client


@pytest.fixture(scope="module")
def scene(client) -> str:
    sid = upload(client, lidar_scene(600))
    assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200
    return sid


def test_api_key_guards_v1_but_not_health_or_metrics(guarded, client, scene):
    with guarded.client() as anonymous:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": KEY}, {"Authorization": f"Basic {KEY}"}):
            response = anonymous.get(f"/v1/scenes/{scene}", headers=headers)
            assert error_of(response, 401, "Authorization")["type"] == "unauthorized"
            assert response.headers["www-authenticate"] == "Bearer"
        error_of(anonymous.post("/v1/scenes", content=encode_scene(lidar_scene(601)), headers=MSGPACK), 401)
        error_of(anonymous.get("/v1/models"), 401)
        for path in ("/livez", "/readyz", "/metrics"):
            assert anonymous.get(path).status_code == 200, path
    assert client.get(f"/v1/scenes/{scene}").status_code == 200
    assert client.get("/v1/models").status_code == 200


def test_body_too_large(client, scene):
    big = encode_scene(lidar_scene(602, num_points=10_000))
    assert len(big) > MAX_BODY
    declared = client.post("/v1/scenes", content=big, headers=MSGPACK)
    assert error_of(declared, 413, str(MAX_BODY))["type"] == "body_too_large"

    def chunks():  # no content-length: the limit holds while reading
        for start in range(0, len(big), 16_384):
            yield big[start:start + 16_384]

    streamed = client.post("/v1/scenes", content=chunks(), headers=MSGPACK)
    assert error_of(streamed, 413, str(MAX_BODY))["type"] == "body_too_large"
    error_of(client.post("/v1/infer", content=big, headers=MSGPACK), 413)
    # The next good upload goes through.
    response = client.post("/v1/scenes", content=encode_scene(lidar_scene(603)), headers=MSGPACK)
    assert response.status_code == 201


def test_overload_answers_429_with_retry_after(guarded, client, scene):
    before = metrics(client)
    url = f"/v1/scenes/{scene}/answer"
    with guarded.client(headers={"Authorization": f"Bearer {KEY}"}) as holder:
        # One long stream holds the only decode slot...
        with holder.stream("POST", url, json={"question": QUESTION, "max_new_tokens": 1000, "stream": True,
                                              "ignore_eos": True}) as held:
            held_events = sse_events(held.iter_lines())  # kept: a dropped iterator would close the stream
            assert next(held_events)["index"] == 0

            def ask(_: int) -> httpx.Response:
                with guarded.client(headers={"Authorization": f"Bearer {KEY}"}) as burst:
                    return burst.post(url, json={"question": QUESTION, "max_new_tokens": 2})

            # ...so of a burst of four, one may wait in the queue of one and the rest are refused.
            with ThreadPoolExecutor(4) as pool:
                futures = [pool.submit(ask, i) for i in range(4)]
                assert wait_for(lambda: sum(f.done() for f in futures) >= 3, timeout=30)
                refused = [f.result() for f in futures if f.done()]
                # Closing the held stream frees the slot for the one still waiting.
                held.close()
                responses = [f.result() for f in futures]
    assert len(refused) >= 3
    statuses = sorted(response.status_code for response in responses)
    assert statuses == [200, 429, 429, 429], statuses
    for response in responses:
        if response.status_code == 429:
            assert error_of(response, 429)["type"] == "overloaded"
            assert int(response.headers["retry-after"]) >= 1
    after = metrics(client)
    assert metric(after, "drivepi_rejections_total", reason="overloaded") - \
        metric(before, "drivepi_rejections_total", reason="overloaded") == 3
    assert metric(after, "drivepi_requests_total", status="429") - metric(before, "drivepi_requests_total", status="429") == 3
    # Not overloaded any more: the next answer is served.
    assert wait_for(lambda: metric(metrics(client), "drivepi_running_sequences") == 0)
    assert client.post(url, json={"question": QUESTION, "max_new_tokens": 2}).status_code == 200


# ------------------------------------------------------------------------------------------ deadline, SIGTERM

DEADLINE_S = 2


@pytest.fixture(scope="module")
def hasty():
    """A server whose requests must be answered within two seconds."""
    with ServerProcess("--no-warmup", "--request-timeout-s", str(DEADLINE_S)) as server:
        yield server


def test_deadline_passed_is_504_or_a_stream_error(hasty):
    with hasty.client() as client:
        sid = upload(client, lidar_scene(606))
        url = f"/v1/scenes/{sid}/answer"
        started = time.monotonic()
        late = client.post(url, json={"question": QUESTION, "max_new_tokens": 1000, "ignore_eos": True})
        assert error_of(late, 504)["type"] == "deadline_exceeded"
        assert time.monotonic() - started < DEADLINE_S + 10
        # Streamed, the status line is long gone: the error is the stream's last event.
        with client.stream("POST", url, json={"question": QUESTION, "max_new_tokens": 1000, "stream": True,
                                              "ignore_eos": True}) as response:
            assert response.status_code == 200
            events = list(sse_events(response.iter_lines()))
        assert events[-1]["error_type"] == "deadline_exceeded" and events[-1]["error"]
        assert all("error" not in event for event in events[:-1])
        assert client.post(url, json={"question": QUESTION, "max_new_tokens": 2}).status_code == 200


def test_sigterm_drains_in_flight_stream_then_exits_zero():
    server = ServerProcess("--no-warmup", "--drain-timeout-s", "60").wait_ready()
    try:
        with server.client() as client:
            sid = upload(client, lidar_scene(604))
            assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200
            events: list[dict] = []
            first_token = threading.Event()

            def consume() -> None:
                with server.client() as streaming, streaming.stream(
                        "POST", f"/v1/scenes/{sid}/answer",
                        json={"question": QUESTION, "max_new_tokens": 400, "stream": True, "ignore_eos": True}) as response:
                    for event in sse_events(response.iter_lines()):
                        events.append(event)
                        first_token.set()

            reader = threading.Thread(target=consume)
            reader.start()
            assert first_token.wait(30)
            server.terminate()

            # While draining: not ready, and new work is refused with 503 (until the socket closes).
            assert wait_for(lambda: client.get("/readyz").status_code == 503, timeout=10)
            refused = []
            deadline = time.monotonic() + 60
            while reader.is_alive() and time.monotonic() < deadline:
                try:
                    ready = client.get("/readyz")
                    answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1})
                    upload_response = client.post("/v1/scenes", content=encode_scene(lidar_scene(605)), headers=MSGPACK)
                except httpx.TransportError:
                    break
                assert ready.status_code == 503 and ready.json()["status"] == "draining"
                for response in (answer, upload_response):
                    assert error_of(response, 503)["type"] == "draining" and response.headers["retry-after"]
                refused.append(answer)
                time.sleep(0.1)
            reader.join(60)
        assert refused, "no request was made while the stream was draining"
        # The in-flight stream ran to its end, with its final event.
        assert events and "error" not in events[-1]
        assert events[-1]["details"]["generated_tokens"] == len(events)
        assert events[-1]["generated_text"] == "".join(event["token"]["text"] for event in events)
        assert server.process.wait(timeout=30) == 0, server.log()
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{server.url}/livez", timeout=2)
    finally:
        server.stop()
