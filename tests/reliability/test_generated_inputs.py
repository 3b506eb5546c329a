"""Generated hostile input against the app in process (the shared tiny model, a real engine): hypothesis
draws the inputs, the tests do not list them.

- every field of every body (scene, infer, answer, chat, world scene), found by walking a valid body, is
  replaced by a value of every msgpack/JSON type, extreme magnitudes included;
- every image container the decoder accepts (JPEG, PNG), truncated or with one segment/chunk damaged;
- every route of the app (walked, so a new route is covered) × auth state × body state (absent,
  partial, oversized, never sent).

Each answer is a response below 500 in the error shape when it is an error, within a hang guard, and the
app still answers a good request afterwards. See docs/security.md for the classes these generate.
"""

from __future__ import annotations

import asyncio
import copy
import io
import json
import os
import re
import struct
import zlib
from typing import Any
from urllib.parse import quote

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.routing import iter_route_contexts
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import MSGPACK, lidar_scene, ready_app

from drivepi.clients.wire import Camera, encode_scene

pytestmark = pytest.mark.reliability

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
HANG_GUARD_S = 60.0  # generous: each case is refused in milliseconds, or answers a few tokens
KEY = "generated-input-key"
QUESTION = "What is the safe action of the ego car?"
BODY_TIMEOUT_S = 1.0  # the request deadline of the keyed app: a body never sent gets 408 after it
MAX_BODY = 4 << 20

# ------------------------------------------------------------------------------------------ values

# Every msgpack/JSON type, and magnitudes at and past every boundary a field could have.
EXTREME_INTS = st.sampled_from([0, 1, -1, 2**31 - 1, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63)])
EXTREME_FLOATS = st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e-40, 1e-7, 1.0 - 1e-16, 1e300, 3.5e38, -1e300,
                                  float("inf"), float("-inf"), float("nan")])
LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | EXTREME_INTS
          | st.floats(allow_nan=True, allow_infinity=True) | EXTREME_FLOATS
          | st.text(max_size=12) | st.sampled_from(["", "x" * 5000, "\x00", "CAM_FRONT", "../..", "a/b"])
          | st.binary(max_size=24))
MSGPACK_VALUES = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=4)
                              | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4), inner, max_size=4),
                              max_leaves=12)
JSON_LEAVES = LEAVES.filter(lambda v: not isinstance(v, bytes))
JSON_VALUES = st.recursive(JSON_LEAVES, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def field_paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path into a body: each map key and list index, at every depth (the body itself excluded)."""
    paths = []
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return paths
    for key, child in items:
        if isinstance(child, bytes) and len(child) > 64 and key == "data":  # tensor bytes: data, not a field
            paths.append((*prefix, key))
            continue
        paths.append((*prefix, key))
        paths += field_paths(child, (*prefix, key))
    return paths


def replaced(body: Any, path: tuple, value: Any, delete: bool = False) -> Any:
    copied = copy.deepcopy(body)
    target = copied
    for key in path[:-1]:
        target = target[key]
    if delete and isinstance(target, dict):
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return copied


# ------------------------------------------------------------------------------------------ the app


def small_png(width: int = 40, height: int = 30) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (height, width, 3), dtype=np.uint8)).save(out, "PNG")
    return out.getvalue()


def small_jpeg(width: int = 40, height: int = 30) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.random.default_rng(2).integers(0, 255, (height, width, 3), dtype=np.uint8)).save(out, "JPEG")
    return out.getvalue()


def camera_scene_body(image: bytes, seed: int = 77) -> bytes:
    scene = lidar_scene(seed, num_points=200)
    intrinsics = np.array([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]])
    scene.cameras = [Camera("CAM_FRONT", image, intrinsics, np.eye(4))]
    return encode_scene(scene)


@pytest.fixture(scope="module")
def app(model):
    with ready_app(model, max_body_bytes=MAX_BODY) as (app, runtime):
        yield app, runtime


@pytest.fixture(scope="module")
def keyed_app(model):
    with ready_app(model, api_key=KEY, max_body_bytes=MAX_BODY, request_timeout_s=BODY_TIMEOUT_S) as pair:
        yield pair


def call(app, method: str, url: str, **kwargs) -> httpx.Response:
    async def go() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await asyncio.wait_for(client.request(method, url, **kwargs), HANG_GUARD_S)

    return asyncio.run(go())


def assert_handled(response: httpx.Response) -> None:
    """Below 500, and an error is exactly the error shape with a bounded message."""
    assert response.status_code < 500, (response.status_code, response.text[:500])
    if response.status_code >= 400:
        assert response.headers["content-type"].startswith("application/json"), response.headers
        error = response.json()["error"]
        assert set(error) == {"type", "message"} and error["type"] and error["message"]
        assert len(error["message"]) < 1200, "the message quotes the input back"


@pytest.fixture(scope="module")
def good(app) -> dict:
    """Valid bodies of every kind, and a scene that is stored and ready."""
    app, _ = app
    scene = encode_scene(lidar_scene(4321, num_points=300))
    response = call(app, "POST", "/v1/scenes", content=scene, headers=MSGPACK)
    assert response.status_code in (200, 201), response.text
    sid = response.json()["scene_id"]
    return {
        "sid": sid,
        "scene": msgpack.unpackb(camera_scene_body(small_jpeg()), raw=False),
        "infer": {"scene": scene, "question": QUESTION, "max_new_tokens": 2, "samples": 2, "seed": 3},
        "answer": {"question": QUESTION, "max_new_tokens": 2, "temperature": 0.5, "top_p": 0.9, "seed": 1,
                   "stop": ["\n"], "stream": False, "ignore_eos": False},
        "chat": {"model": "drivepi-tiny", "scene_id": sid, "max_tokens": 2, "temperature": 0.5, "top_p": 0.9,
                 "seed": 1, "stop": ["\n"], "stream": False,
                 "messages": [{"role": "system", "content": "Be brief."},
                              {"role": "user", "content": [{"type": "text", "text": QUESTION},
                                                           {"type": "scene", "scene_id": sid}]}]},
        "world": {"seed": 5},
    }


def still_works(app, sid: str) -> None:
    response = call(app, "POST", f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1})
    assert response.status_code == 200, response.text


# ------------------------------------------------------------------------------------------ every field


def _send(app, good: dict, kind: str, body: Any) -> httpx.Response:
    if kind == "scene":
        return call(app, "POST", "/v1/scenes", content=msgpack.packb(body, use_bin_type=True), headers=MSGPACK)
    if kind == "infer":
        return call(app, "POST", "/v1/infer", content=msgpack.packb(body, use_bin_type=True), headers=MSGPACK)
    url = {"answer": f"/v1/scenes/{good['sid']}/answer", "chat": "/v1/chat/completions", "world": "/v1/world/scenes"}[kind]
    # allow_nan: Python's json writes NaN and Infinity, as a careless client's JSON library may.
    return call(app, "POST", url, content=json.dumps(body, allow_nan=True).encode(),
                headers={"content-type": "application/json"})


@pytest.mark.parametrize("kind", ["scene", "infer", "answer", "chat", "world"])
def test_every_field_of_every_body_takes_any_value(app, good, kind):
    app, _ = app
    base = good[kind]
    paths = field_paths(base)
    assert paths, kind
    values = MSGPACK_VALUES if kind in ("scene", "infer") else JSON_VALUES

    @FUZZ
    @given(path=st.sampled_from(paths), value=values, delete=st.booleans())
    def one_field(path, value, delete):
        if kind == "world" and not delete and isinstance(value, int) and not isinstance(value, bool) \
                and 0 <= value < 2**63:
            value = -1  # a valid seed generates a whole world scene (~0.5 s): the valid case is tested elsewhere
        assert_handled(_send(app, good, kind, replaced(base, path, value, delete)))

    @FUZZ
    @given(key=st.text(min_size=1, max_size=3000) | st.binary(max_size=8), value=values)
    def extra_key(key, value):
        if kind in ("answer", "chat", "world") and isinstance(key, bytes):
            key = key.hex() or "k"
        body = {**base, key: value} if not isinstance(base, list) else base
        assert_handled(_send(app, good, kind, body))

    one_field()
    extra_key()
    still_works(app, good["sid"])


@FUZZ
@given(body=MSGPACK_VALUES)
def test_any_msgpack_value_as_a_whole_body(app, good, body):
    app, _ = app
    for url in ("/v1/scenes", "/v1/infer"):
        assert_handled(call(app, "POST", url, content=msgpack.packb(body, use_bin_type=True), headers=MSGPACK))


# ------------------------------------------------------------------------------------------ images


def png_chunks(png: bytes) -> list[tuple[int, int]]:
    """(offset, total length) of each chunk after the signature: length, type, data, CRC."""
    chunks, pos = [], 8
    while pos + 8 <= len(png):
        (length,) = struct.unpack(">I", png[pos:pos + 4])
        chunks.append((pos, 12 + length))
        pos += 12 + length
    return chunks


def jpeg_segments(jpeg: bytes) -> list[tuple[int, int]]:
    """(offset, length) of each marker segment up to the scan, then the entropy-coded data as one."""
    segments, pos = [], 2
    while pos + 4 <= len(jpeg):
        marker = jpeg[pos + 1]
        (length,) = struct.unpack(">H", jpeg[pos + 2:pos + 4])
        segments.append((pos, 2 + length))
        pos += 2 + length
        if marker == 0xDA:  # start of scan: what follows is the compressed data
            segments.append((pos, len(jpeg) - pos))
            break
    return segments


PNG, JPEG = small_png(), small_jpeg()
CONTAINERS = {"png": (PNG, png_chunks(PNG)), "jpeg": (JPEG, jpeg_segments(JPEG))}


@st.composite
def damaged_images(draw) -> bytes:
    name = draw(st.sampled_from(sorted(CONTAINERS)))
    image, parts = CONTAINERS[name]
    how = draw(st.sampled_from(["truncate", "overwrite", "flip", "drop", "duplicate", "length", "recrc"]))
    start, length = draw(st.sampled_from(parts))
    data = bytearray(image)
    if how == "truncate":
        return bytes(data[:draw(st.integers(24, len(data) - 1))])
    if how == "drop":
        return bytes(data[:start] + data[start + length:])
    if how == "duplicate":
        return bytes(data[:start + length] + data[start:])
    if how == "length":  # the declared length of the chunk/segment
        width = 4 if name == "png" else 2
        at = start if name == "png" else start + 2
        data[at:at + width] = draw(st.integers(0, 2 ** (8 * width) - 1)).to_bytes(width, "big")
        return bytes(data)
    if how == "recrc" and name == "png":  # damaged data with a matching CRC, so the decoder goes further
        offset = draw(st.integers(start + 8, start + length - 5)) if length > 12 else start + 8
        if offset < start + length - 4:
            data[offset] ^= draw(st.integers(1, 255))
        chunk = bytes(data[start + 4:start + length - 4])
        data[start + length - 4:start + length] = struct.pack(">I", zlib.crc32(chunk))
        return bytes(data)
    offset = draw(st.integers(start, start + length - 1))
    count = draw(st.integers(1, min(16, start + length - offset)))
    for i in range(offset, offset + count):
        data[i] = draw(st.integers(0, 255)) if how == "overwrite" else data[i] ^ 0xFF
    return bytes(data)


def test_damaged_images_are_generated_in_both_containers():
    assert len(CONTAINERS["png"][1]) >= 3 and len(CONTAINERS["jpeg"][1]) >= 5  # IHDR, IDAT, IEND; SOI…SOS, data


@FUZZ
@given(image=damaged_images(), seed=st.integers(0, 2**32))
def test_damaged_images_are_refused_or_decoded(app, good, image, seed):
    app, _ = app
    response = call(app, "POST", "/v1/scenes", content=camera_scene_body(image, seed), headers=MSGPACK)
    assert_handled(response)
    if response.status_code >= 400:
        assert "cameras" in response.json()["error"]["message"]


# ------------------------------------------------------------------------------------------ route × auth × body


def _routes(app) -> list[tuple[str, str]]:
    """(method, URL) for every route of the app, path parameters filled in with a stored scene's id."""
    found = []
    for route in iter_route_contexts(app.routes):
        for method in sorted(route.methods or {"GET"}):
            if method != "HEAD":
                found.append((method, route.path))
    return found


AUTH_STATES = {"none": {}, "wrong": {"authorization": "Bearer wrong"}, "right": {"authorization": f"Bearer {KEY}"}}
BODY_STATES = ("absent", "partial", "oversized declared", "oversized streamed", "never sent")


async def _asgi(app, method: str, path: str, headers: dict[str, str], body_state: str) -> tuple[int, bytes]:
    """One request straight through the ASGI interface, with the body in the given state."""
    raw_headers = [(name.encode(), value.encode()) for name, value in headers.items()]
    chunks: list[dict] = []
    if body_state == "partial":
        raw_headers.append((b"content-length", b"1000"))
        chunks = [{"type": "http.request", "body": b'{"question": "Wh', "more_body": True},
                  {"type": "http.disconnect"}]
    elif body_state == "oversized declared":
        raw_headers.append((b"content-length", str(MAX_BODY + 1).encode()))
        chunks = [{"type": "http.request", "body": b"\x00" * 1024, "more_body": True}]
    elif body_state == "oversized streamed":  # no Content-Length (chunked), more than the limit
        chunks = [{"type": "http.request", "body": b"\x00" * (1 << 20), "more_body": True}] * ((MAX_BODY >> 20) + 2)
    elif body_state == "never sent":
        raw_headers.append((b"content-length", b"5000"))
    else:
        chunks = [{"type": "http.request", "body": b"", "more_body": False}]
    pending = list(chunks)
    never = asyncio.Event()

    async def receive() -> dict:
        if pending:
            return pending.pop(0)
        await never.wait()  # nothing more arrives (the client neither sends nor leaves)
        return {"type": "http.disconnect"}

    status, body = 0, b""

    async def send(message: dict) -> None:
        nonlocal status, body
        if message["type"] == "http.response.start":
            status = message["status"]
        elif message["type"] == "http.response.body":
            body += message.get("body", b"")
            if not message.get("more_body", False):
                never.set()

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": raw_headers, "client": ("127.0.0.1", 1), "server": ("test", 80)}
    await asyncio.wait_for(app(scope, receive, send), HANG_GUARD_S)
    return status, body


def test_every_route_auth_and_body_state(keyed_app):
    app, _ = keyed_app
    response = call(app, "POST", "/v1/scenes", content=encode_scene(lidar_scene(4322, num_points=300)),
                    headers={**MSGPACK, **AUTH_STATES["right"]})
    assert response.status_code in (200, 201), response.text
    sid = response.json()["scene_id"]
    routes = _routes(app)
    assert len(routes) >= 15
    statuses: dict[tuple[str, str, str], int] = {}
    for method, template in routes:
        path = re.sub(r"\{[^}]+\}", sid, template)
        for auth, headers in AUTH_STATES.items():
            for body_state in BODY_STATES:
                if method == "GET" and body_state != "absent" and not path.startswith("/v1"):
                    continue  # open GET routes ignore a body; nothing more to learn there
                status, body = asyncio.run(_asgi(app, method, path, {**headers, "content-type": "application/json"},
                                                 body_state))
                statuses[(f"{method} {template}", auth, body_state)] = status
                assert 0 < status < 500, (method, template, auth, body_state, status, body[:300])
                if status >= 400 and status != 499:  # 499: the client left; nobody reads that answer
                    error = json.loads(body)["error"]
                    assert set(error) == {"type", "message"}
                if template.startswith("/v1") and auth != "right":
                    assert status == 401, (method, template, auth, body_state, status)
    # With the key: a body that never comes is a 408 at the deadline on every route that reads one.
    readers = [key for key, status in statuses.items() if key[1] == "right" and key[2] == "never sent"
               and key[0].startswith("POST /v1")]
    assert readers and all(statuses[key] in (408, 415) for key in readers), {k: statuses[k] for k in readers}
    # And the app still serves (the matrix's DELETE evicted the scene: upload it again).
    response = call(app, "POST", "/v1/scenes", content=encode_scene(lidar_scene(4322, num_points=300)),
                    headers={**MSGPACK, **AUTH_STATES["right"]})
    assert response.status_code == 201, response.text


# ------------------------------------------------------------------------------------------ accepted means usable


@FUZZ
@given(name=st.text(min_size=1, max_size=70) | st.sampled_from([".", "..", "a/b", " CAM", "CAM\n", "%2F", "?x", "#"]))
def test_a_camera_name_that_is_accepted_can_be_fetched(app, good, name):
    """Whatever name a scene is accepted with, GET …/cameras/{name} serves that camera's image."""
    app, _ = app
    scene = msgpack.unpackb(camera_scene_body(small_jpeg(), seed=9), raw=False)
    scene["cameras"][0]["name"] = name
    scene["timestamp"] = float(abs(hash(name)) % 10**6)  # a fresh body (and id) per name
    response = call(app, "POST", "/v1/scenes", content=msgpack.packb(scene, use_bin_type=True), headers=MSGPACK)
    assert_handled(response)
    if response.status_code < 400:
        sid = response.json()["scene_id"]
        fetched = call(app, "GET", f"/v1/scenes/{sid}/cameras/{quote(name, safe='')}")
        assert fetched.status_code == 200, (name, fetched.text[:200])
        call(app, "DELETE", f"/v1/scenes/{sid}")


def test_a_scene_needs_points_or_a_camera(app):
    app, _ = app
    scene = msgpack.unpackb(encode_scene(lidar_scene(11, num_points=1)), raw=False)
    scene["lidar"]["points"] = {"dtype": "float32", "shape": [0, 5], "data": b""}
    response = call(app, "POST", "/v1/scenes", content=msgpack.packb(scene, use_bin_type=True), headers=MSGPACK)
    assert response.status_code == 422 and "lidar" in response.json()["error"]["message"], response.text
