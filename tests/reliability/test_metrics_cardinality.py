"""/metrics stays bounded whatever clients send: 1,000 distinct values of every request attribute a client
chooses (method, path, query, headers, body fields, the API key) add no series, and every label value is
one of the closed sets of service/metrics.py. In process over the shared tiny model."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
from fastapi.routing import iter_route_contexts
from prometheus_client.parser import text_string_to_metric_families
from support import MSGPACK, lidar_scene, ready_app

from drivepi.clients.wire import encode_scene
from drivepi.service.metrics import FINISH_REASONS, METHODS

pytestmark = pytest.mark.reliability

DISTINCT = 1000
WARM_UP = 14  # two rounds of the seven value lengths
KEY = "cardinality-key"


def series(app) -> dict[str, set[frozenset]]:
    """{family: {label sets}} from the app's /metrics."""
    text = call(app, [("GET", "/metrics", {})])[0].text
    found: dict[str, set[frozenset]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            found.setdefault(sample.name, set()).add(frozenset(sample.labels.items()))
    return found


def count(found: dict[str, set[frozenset]]) -> int:
    return sum(len(labels) for labels in found.values())


def call(app, requests: list[tuple[str, str, dict]]) -> list[httpx.Response]:
    async def go() -> list[httpx.Response]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            return [await client.request(method, url, **kwargs) for method, url, kwargs in requests]

    return asyncio.run(go())


def attribute_requests(sid: str, i: int) -> list[tuple[str, str, dict]]:
    """One request per client-chosen attribute, each carrying the i-th made-up value of that attribute."""
    made_up = f"v{i}-" + "x" * (i % 7) * 1000  # some values are thousands of characters long
    auth = {"authorization": f"Bearer {KEY}"}
    return [
        (f"M{i}", "/v1/models", {"headers": auth}),                                   # method
        ("GET", f"/{made_up}", {}),                                                    # path outside /v1
        ("GET", f"/v1/{made_up}", {"headers": auth}),                                  # path under /v1
        ("GET", f"/v1/scenes/{made_up[:200]}", {"headers": auth}),                     # path parameter
        ("GET", f"/v1/scenes/{sid}/cameras/{made_up[:200]}", {"headers": auth}),       # camera name
        ("GET", f"/v1/scenes/{sid}/trajectory", {"headers": auth, "params": {"samples": made_up, made_up: "1"}}),
        ("GET", "/livez", {"headers": {"x-request-id": made_up, "user-agent": made_up, "accept": made_up,
                                       "content-type": made_up, f"x-{i}": made_up}}),  # headers
        ("GET", "/v1/models", {"headers": {"authorization": f"Bearer {made_up}"}}),    # the key
        ("POST", f"/v1/scenes/{sid}/answer", {"headers": {**auth, "content-type": "application/json"},
                                              "content": json.dumps({"question": made_up, made_up: 1,
                                                                     "stop": [made_up]}).encode()}),
        ("POST", "/v1/chat/completions", {"headers": auth, "json": {
            "model": made_up, "scene_id": made_up, "user": made_up,
            "messages": [{"role": "user", "content": made_up, "name": made_up}]}}),
        ("POST", "/v1/world/scenes", {"headers": auth, "json": {"seed": made_up}}),
        ("POST", "/v1/scenes", {"headers": {**auth, **MSGPACK, "content-type": f"application/{made_up[:100]}"},
                                "content": made_up.encode()}),
    ]


def test_metrics_series_are_bounded_whatever_clients_send(model):
    with ready_app(model, api_key=KEY) as (app, _runtime):
        auth = {"authorization": f"Bearer {KEY}"}
        stored = call(app, [("POST", "/v1/scenes", {"headers": {**auth, **MSGPACK},
                                                     "content": encode_scene(lidar_scene(6060, num_points=300))})])[0]
        sid = stored.json()["scene_id"]
        for i in range(WARM_UP):  # each kind of value once (short and long), so every status it can give exists
            call(app, attribute_requests(sid, i))
        # Every engine stage once (prefill, decode, heads), and the scrape itself: their series exist from here on.
        call(app, [("POST", f"/v1/scenes/{sid}/answer", {"headers": auth, "json": {"question": "Go?", "max_new_tokens": 2}}),
                   ("GET", f"/v1/scenes/{sid}/occupancy", {"headers": auth})])
        series(app)
        before = series(app)
        for start in range(WARM_UP, DISTINCT, 50):
            call(app, [request for i in range(start, min(start + 50, DISTINCT)) for request in attribute_requests(sid, i)])
        after = series(app)
        grown = {name: after[name] - before.get(name, set()) for name in after if after[name] - before.get(name, set())}
        # Process metrics move in value, not in series; nothing a client sent is a label value.
        assert not grown, {name: sorted(map(sorted, labels)) for name, labels in grown.items()}
        print(f"\n/metrics: {count(before)} series before, {count(after)} after {DISTINCT} values of 12 attributes")

        templates = {route.path for route in iter_route_contexts(app.routes)} | {"unmatched"}
        for labels in after.get("drivepi_requests_total", set()):
            label = dict(labels)
            method, _, template = label["endpoint"].partition(" ")
            assert method in METHODS | {"OTHER"} and template in templates, label
            assert label["status"].isdigit() or label["status"] == "other", label
        for labels in after.get("drivepi_answers_total", set()):
            assert dict(labels)["finish_reason"] in FINISH_REASONS | {"other"}
        assert not any(name.endswith("_created") for name in after)
        assert "process_resident_memory_bytes" in after and "python_info" in after
