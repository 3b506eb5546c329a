"""What a user of other model servers expects, in process over the shared tiny model: /health, 415 for a
body that is not JSON, JSON errors that say where, /docs and /redoc with nothing from a CDN, the same plan
on every call unless another is asked for, and /v1/infer agreeing with the trajectory route."""

from __future__ import annotations

import asyncio
import re

import msgpack
import pytest
from support import MSGPACK, asgi_client, error_of, lidar_scene, ready_app

from drivepi.clients.wire import encode_scene


@pytest.fixture(scope="module")
def app(model):
    with ready_app(model) as (app, runtime):
        yield app, runtime


def call(app, method: str, path: str, **kwargs):
    async def go():
        async with asgi_client(app) as client:
            return await client.request(method, path, **kwargs)

    return asyncio.run(go())


def test_health_is_ready_and_models_waits_for_the_model(app):
    app, runtime = app
    assert call(app, "GET", "/health").status_code == 200
    loaded, runtime.model, runtime.phase = runtime.model, None, "loading"
    try:
        assert call(app, "GET", "/health").status_code == 503
        error = error_of(call(app, "GET", "/v1/models"), 503)  # no card without an id while loading
        assert error["type"] == "not_ready" and "loading" in error["message"]
    finally:
        runtime.model, runtime.phase = loaded, "ready"
    assert call(app, "GET", "/v1/models").json()["data"][0]["id"] == "drivepi-tiny"


def test_a_body_that_is_not_json_is_415_on_json_routes(app):
    app, _ = app
    body = b'{"question": "What is the safe action of the ego car?"}'
    sid = "0" * 64
    for path, headers in ((f"/v1/scenes/{sid}/answer", {"content-type": "text/plain"}),
                          (f"/v1/scenes/{sid}/answer", {}),
                          ("/v1/world/scenes", {"content-type": "application/x-www-form-urlencoded"}),
                          ("/v1/chat/completions", {"content-type": "application/msgpack"})):
        error = error_of(call(app, "POST", path, content=body, headers=headers), 415, "application/json")
        assert error["type"] == "unsupported_media_type"
    # Declared JSON but not an object is still the body's fault, not its type's.
    error_of(call(app, "POST", "/v1/world/scenes", json=[1, 2]), 400)


def test_a_json_syntax_error_says_where_in_characters(app):
    app, _ = app
    bad = '{"name": "ü",, "seed": 3}'  # the second comma is character 13 (byte 14: ü is two bytes)
    error = error_of(call(app, "POST", "/v1/world/scenes", content=bad.encode(),
                          headers={"content-type": "application/json"}), 400)
    assert error["type"] == "malformed_body"
    assert re.fullmatch(r"body: invalid JSON at character offset 13: .+", error["message"]), error


def test_docs_and_redoc_load_their_assets_from_this_server(app):
    app, _ = app
    for path in ("/docs", "/redoc"):
        page = call(app, "GET", path)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(r"url: '([^']+)'", page.text)
        scripts = [asset for asset in assets if asset.endswith(".js")]
        assert scripts, page.text
        for asset in assets:
            assert not re.match(r"(https?:)?//", asset), f"{path} loads {asset} from elsewhere"
            response = call(app, "GET", asset)
            assert response.status_code == 200 and len(response.content) > 100, asset
    assert call(app, "GET", "/openapi.json").json()["info"]["title"] == "DrivePI Serve"


def test_the_plan_is_the_same_on_every_call_unless_another_is_asked_for(app):
    app, _ = app
    body = encode_scene(lidar_scene(4200))
    sid = call(app, "POST", "/v1/scenes", content=body, headers=MSGPACK).json()["scene_id"]
    path = f"/v1/scenes/{sid}/trajectory"
    plans = [call(app, "GET", path).json() for _ in range(2)]
    assert plans[0] == plans[1] == call(app, "GET", path, params={"seed": 0}).json()
    assert plans[0]["command"] == "straight"
    assert call(app, "GET", path, params={"seed": 5}).json()["waypoints"] != plans[0]["waypoints"]
    alternatives = call(app, "GET", path, params={"samples": 3}).json()["samples"]
    assert len({str(sample) for sample in alternatives}) == 3
    # /v1/infer plans the same way and reports the same command.
    infer = call(app, "POST", "/v1/infer", content=msgpack.packb({"scene": body}), headers=MSGPACK)
    assert infer.status_code == 200, infer.text
    assert msgpack.unpackb(infer.content)["trajectory"] == plans[0]
