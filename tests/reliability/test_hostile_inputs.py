"""A corpus of hostile inputs against a real server: each gets a clear 4xx in the error shape naming the
field, and a good request right afterwards still works.

Cases already in tests/service/test_api.py (a NaN point, a negative time lag, a sheared camera, a
broken JPEG, wrong content types, a Content-Length over the limit) are not repeated here.
"""

from __future__ import annotations

import io
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
from support import MSGPACK, ServerProcess, error_of, lidar_scene, upload

from drivepi.clients.wire import encode_scene

pytestmark = pytest.mark.reliability

QUESTION = "What is the safe action of the ego car?"

MAX_BODY = 2_000_000
MAX_POINTS = 50_000
MAX_CAMERAS = 6
TIMEOUT_S = 15  # the request deadline, which also bounds how long a body may take to arrive


@pytest.fixture(scope="module")
def server():
    args = ("--no-warmup", "--max-body-bytes", str(MAX_BODY), "--max-points", str(MAX_POINTS),
            "--max-cameras", str(MAX_CAMERAS), "--request-timeout-s", str(TIMEOUT_S))
    with ServerProcess(*args) as process:
        yield process


@pytest.fixture(scope="module")
def client(server):
    with server.client() as client:
        yield client


@pytest.fixture(scope="module")
def ready_scene(client) -> str:
    sid = upload(client, lidar_scene(910))
    assert client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": 1}).status_code == 200
    return sid


@pytest.fixture(scope="module")
def camera_scene(scene_factory) -> dict:
    """A good scene (one camera + LiDAR) as the msgpack map each case tampers with."""
    return msgpack.unpackb(encode_scene(scene_factory(21, cameras=1)), raw=False)


def still_works(client, sid: str) -> None:
    response = client.get(f"/v1/scenes/{sid}/trajectory")
    assert response.status_code == 200, response.text
    assert np.isfinite(response.json()["waypoints"]).all()


# ------------------------------------------------------------------------------------------ builders


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _with(raw: dict, *path_and_value) -> bytes:
    """The scene map with the value at ``path`` replaced (a deep copy, so cases do not leak into each other)."""
    *path, value = path_and_value
    copy = msgpack.unpackb(_pack(raw), raw=False)
    target = copy
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return _pack(copy)


def _points(raw: dict) -> np.ndarray:
    return np.frombuffer(raw["lidar"]["points"]["data"], dtype="<f4").reshape(-1, 5).copy()  # (P, 5)


def _points_with(raw: dict, row: int, column: int, value: float) -> bytes:
    points = _points(raw)
    points[row, column] = value
    return _with(raw, "lidar", "points", "data", points.tobytes())


def _tensor(dtype: str, shape: list, data: bytes) -> dict:
    return {"dtype": dtype, "shape": shape, "data": data}


def small_jpeg(width: int = 32, height: int = 24) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.full((height, width, 3), 90, np.uint8)).save(buffer, format="JPEG")
    return buffer.getvalue()


def _sof_offset(jpeg: bytes) -> int:
    pos = 2
    while jpeg[pos + 1] not in (0xC0, 0xC1, 0xC2):
        pos += 2 + int.from_bytes(jpeg[pos + 2:pos + 4], "big")
    return pos


def jpeg_declaring(width: int, height: int) -> bytes:
    """A real 32×24 JPEG whose frame header claims ``width``×``height`` (a decompression bomb's header)."""
    jpeg = bytearray(small_jpeg())
    sof = _sof_offset(jpeg)
    jpeg[sof + 5:sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(jpeg)


def jpeg_with_two_frames(width: int, height: int) -> bytes:
    """A harmless 32×24 frame header first, then the real one claiming ``width``×``height``.

    A size check that stops at the first frame header passes it; a decoder that keeps the last one
    allocates the big image.
    """
    bomb = jpeg_declaring(width, height)
    sof = _sof_offset(bomb)
    harmless = small_jpeg()[sof:sof + 2 + int.from_bytes(bomb[sof + 2:sof + 4], "big")]
    return bomb[:sof] + harmless + bomb[sof:]


def png_declaring(width: int, height: int) -> bytes:
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))
            + b"\x00\x00\x00\x00IEND\xaeB`\x82")


def jpeg_truncated_after_header() -> bytes:
    jpeg = small_jpeg()
    return jpeg[:_sof_offset(jpeg) + 19]


GIF = b"GIF89a\x01\x00\x01\x00\x80\x00\x00\xff\xff\xff\x00\x00\x00!\xf9\x04\x01\x00\x00\x00\x00,\x00\x00\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;"


# ------------------------------------------------------------------------------------------ scene uploads

# name: (tampered body from the good scene map, status, error type, text the message must contain)
SCENE_CASES = {
    # msgpack itself
    "truncated to one byte": (lambda raw: _pack(raw)[:1], 400, "malformed_body", "body"),
    "truncated mid-tensor": (lambda raw: _pack(raw)[:len(_pack(raw)) // 2], 400, "malformed_body", "body"),
    "all but the last byte": (lambda raw: _pack(raw)[:-1], 400, "malformed_body", "body"),
    "nested-array bomb, 200k deep": (lambda raw: b"\x91" * 200_000, 400, "malformed_body", "body"),
    "nested-map bomb, 100k deep": (lambda raw: b"\x81\xa1k" * 100_000, 400, "malformed_body", "body"),
    "array declaring 4 G items": (lambda raw: b"\xdd\xff\xff\xff\xff", 400, "malformed_body", "body"),
    "1000 nested 1024-item arrays": (lambda raw: b"\xdd\x00\x00\x04\x00" * 1000, 400, "malformed_body", "body"),
    "bin declaring 4 GB": (lambda raw: b"\x81\xa6format\xc6\xff\xff\xff\xff" + b"x" * 64, 400, "malformed_body", "body"),
    "msgpack ext type": (lambda raw: _pack(msgpack.ExtType(5, b"\x00" * 8)), 400, "malformed_body", "body"),
    "integer map keys": (lambda raw: _pack({1: 2}), 400, "malformed_body", "body"),
    # declared shapes
    "10^12 points declared": (lambda raw: _with(raw, "lidar", "points", "shape", [10**12, 5]), 422, "invalid_scene",
                              "lidar.points"),
    "2^62 elements declared": (lambda raw: _with(raw, "lidar", "points", "shape", [1, 2**62]), 422, "invalid_scene",
                               "lidar.points.shape"),
    "shape bigger than the data": (lambda raw: _with(raw, "lidar", "points", _tensor("float32", [100, 5], b"\x00" * 40)),
                                   422, "invalid_scene", "lidar.points.data"),
    "nine dimensions": (lambda raw: _with(raw, "lidar", "points", "shape", [1] * 9), 422, "invalid_scene", "lidar.points.shape"),
    "negative dimension": (lambda raw: _with(raw, "lidar", "points", "shape", [-5, 5]), 422, "invalid_scene",
                           "lidar.points.shape"),
    "four columns": (lambda raw: _with(raw, "lidar", "points", _tensor("float32", [10, 4], b"\x00" * 160)), 422,
                     "invalid_scene", "[P, 5]"),
    "one point over the limit": (lambda raw: _with(raw, "lidar", "points", _tensor(
        "float32", [MAX_POINTS + 1, 5], np.zeros((MAX_POINTS + 1, 5), np.float32).tobytes())), 422, "invalid_scene",
        "lidar.points"),
    "seven cameras": (lambda raw: _with(raw, "cameras", raw["cameras"] * (MAX_CAMERAS + 1)), 422, "invalid_scene", "cameras"),
    # values
    "+inf point": (lambda raw: _points_with(raw, 3, 0, np.inf), 422, "invalid_scene", "lidar.points"),
    "-inf intensity": (lambda raw: _points_with(raw, 5, 3, -np.inf), 422, "invalid_scene", "lidar.points"),
    "point a thousand km away": (lambda raw: _points_with(raw, 1, 1, 1e6), 422, "invalid_scene", "lidar.points"),
    "fx of 1e300 (inf as float32)": (lambda raw: _with(raw, "cameras", 0, "intrinsics", 0, 0, 1e300), 422,
                                     "invalid_scene", "cameras[0].intrinsics"),
    "NaN timestamp": (lambda raw: _with(raw, "timestamp", float("nan")), 422, "invalid_scene", "timestamp"),
    "NaN ego velocity": (lambda raw: _with(raw, "ego", "velocity", [float("nan"), 0.0]), 422, "invalid_scene",
                         "ego.velocity"),
    "unknown command": (lambda raw: _with(raw, "ego", "command", "reverse"), 422, "invalid_scene", "ego.command"),
    # types
    "float64 points": (lambda raw: _with(raw, "lidar", "points", _tensor("float64", [2, 5], b"\x00" * 80)), 422,
                       "invalid_scene", "lidar.points.dtype"),
    "int32 points": (lambda raw: _with(raw, "lidar", "points", "dtype", "int32"), 422, "invalid_scene", "lidar.points.dtype"),
    "points data as text": (lambda raw: _with(raw, "lidar", "points", "data", "AAAA"), 422, "invalid_scene",
                            "lidar.points.data"),
    "points as a list": (lambda raw: _with(raw, "lidar", "points", [[0.0] * 5]), 422, "invalid_scene", "lidar.points"),
    "intrinsics as text": (lambda raw: _with(raw, "cameras", 0, "intrinsics", [["a", "b", "c"]] * 3), 422,
                           "invalid_scene", "cameras[0].intrinsics"),
    "cameras as a map": (lambda raw: _with(raw, "cameras", {"CAM_FRONT": 1}), 422, "invalid_scene", "cameras"),
    "camera name too long": (lambda raw: _with(raw, "cameras", 0, "name", "C" * 1000), 422, "invalid_scene",
                             "cameras[0].name"),
    # images
    "GIF image": (lambda raw: _with(raw, "cameras", 0, "image", GIF), 422, "invalid_scene", "cameras[0].image"),
    "empty image": (lambda raw: _with(raw, "cameras", 0, "image", b""), 422, "invalid_scene", "cameras[0].image"),
    "image as text": (lambda raw: _with(raw, "cameras", 0, "image", "\xff\xd8\xff"), 422, "invalid_scene",
                      "cameras[0].image"),
    "JPEG claiming 60000x60000": (lambda raw: _with(raw, "cameras", 0, "image", jpeg_declaring(60000, 60000)), 422,
                                  "invalid_scene", "cameras[0].image"),
    "PNG claiming 60000x60000": (lambda raw: _with(raw, "cameras", 0, "image", png_declaring(60000, 60000)), 422,
                                 "invalid_scene", "cameras[0].image"),
    "JPEG claiming 0x0": (lambda raw: _with(raw, "cameras", 0, "image", jpeg_declaring(0, 0)), 422, "invalid_scene",
                          "cameras[0].image"),
    "JPEG with a second 12000x12000 frame header": (lambda raw: _with(raw, "cameras", 0, "image",
                                                                      jpeg_with_two_frames(12000, 12000)),
                                                    422, "invalid_scene", "cameras[0].image"),
    "JPEG cut after its frame header": (lambda raw: _with(raw, "cameras", 0, "image", jpeg_truncated_after_header()), 422,
                                        "invalid_scene", "cameras[0].image"),
}


@pytest.mark.parametrize("case", SCENE_CASES, ids=list(SCENE_CASES))
def test_hostile_scene_upload(client, camera_scene, ready_scene, case):
    make, status, type_, field = SCENE_CASES[case]
    body = make(camera_scene)
    assert len(body) <= MAX_BODY  # these are about content, not size
    started = time.monotonic()
    error = error_of(client.post("/v1/scenes", content=body, headers=MSGPACK), status, field)
    assert error["type"] == type_
    assert time.monotonic() - started < 30  # a hang guard: each is refused in milliseconds
    still_works(client, ready_scene)


@pytest.mark.parametrize("case", ["truncated mid-tensor", "nested-array bomb, 200k deep", "JPEG claiming 60000x60000",
                                  "fx of 1e300 (inf as float32)"])
def test_hostile_scene_inside_infer(client, camera_scene, ready_scene, case):
    """The same scene inside a one-shot infer body: the error names the ``scene`` field."""
    make, _status, _type, field = SCENE_CASES[case]
    body = _pack({"scene": make(camera_scene), "question": QUESTION})
    error = error_of(client.post("/v1/infer", content=body, headers=MSGPACK), 422, "scene")
    assert error["type"] == "invalid_scene"
    if field != "body":
        assert f"scene.{field}" in error["message"]
    still_works(client, ready_scene)


def test_infer_body_bombs(client, ready_scene):
    for body in (b"\x91" * 200_000, b"\xdd\x00\x00\x04\x00" * 1000, b"\x81\xa5scene" + b"\x91" * 100_000):
        assert error_of(client.post("/v1/infer", content=body, headers=MSGPACK), 400, "body")["type"] == "malformed_body"
    still_works(client, ready_scene)


# ------------------------------------------------------------------------------------------ JSON and query


def test_hostile_answer_bodies(client, ready_scene):
    url = f"/v1/scenes/{ready_scene}/answer"
    json_type = {"content-type": "application/json"}
    nested = b'{"question": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    deep = b"[" * 100_000
    for body in (nested, deep):  # past Python's recursion limit: unparseable, not a crash
        assert error_of(client.post(url, content=body, headers=json_type), 400, "body")["type"] == "malformed_body"
    # A question past the body limit is refused before it is read: 413, not a 422 after reading it all.
    huge = b'{"question": "' + b"a" * (MAX_BODY + 10) + b'"}'
    assert error_of(client.post(url, content=huge, headers=json_type), 413, str(MAX_BODY))["type"] == "body_too_large"

    def chunks():  # and without a Content-Length
        for start in range(0, len(huge), 65_536):
            yield huge[start:start + 65_536]

    error_of(client.post(url, content=chunks(), headers=json_type), 413, str(MAX_BODY))
    for content, field in ((b'{"question": "\\ud800 a lone surrogate"}', "question"),
                           (b'{"question": "x", "stop": [""]}', "stop"),
                           (b'{"question": "x", "seed": 18446744073709551616}', "seed"),
                           (b'{"question": "x", "top_p": NaN}', "top_p"),
                           (b'{"question": "x", "temperature": Infinity}', "temperature"),
                           (b'{"question": {"$gt": ""}}', "question"),
                           (b'{"question": "x", "stream": "yes please"}', "stream"),
                           (b'{"question": "x", "max_new_tokens": 1e400}', "max_new_tokens")):
        error_of(client.post(url, content=content, headers=json_type), 422, field)
    still_works(client, ready_scene)


def test_hostile_query_and_path(client, ready_scene):
    base = f"/v1/scenes/{ready_scene}"
    for url, params, field in ((f"{base}/trajectory", {"samples": str(10**30)}, "samples"),
                               (f"{base}/trajectory", {"seed": "1e400"}, "seed"),
                               (f"{base}/occupancy", {"flow": "maybe"}, "flow"),
                               (f"{base}/occupancy", {"encoding": "dense\x00"}, "encoding")):
        error_of(client.get(url, params=params), 422, field)
    for sid in ("..%2F..%2Fetc%2Fpasswd", "%00", "a" * 4000, "%F0%9F%92%A3"):
        error_of(client.get(f"/v1/scenes/{sid}"), 404)
    still_works(client, ready_scene)


# ------------------------------------------------------------------------------------------ slow clients


def _slow_body(port: int, path: str, total: int, interval: float, stop: threading.Event, answer: list) -> None:
    """Send headers, then the body one byte every ``interval`` seconds until told to stop; keep the reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
                     f"Content-Length: {total}\r\n\r\n".encode())
        sock.settimeout(interval)
        reply = b""
        for _ in range(total):
            if stop.is_set():
                break
            try:
                sock.sendall(b"\x00")
            except OSError:
                break
            try:
                chunk = sock.recv(65_536)
                if not chunk:
                    break
                reply += chunk
                if b"\r\n\r\n" in reply:
                    break
            except TimeoutError:
                pass
        sock.settimeout(5)
        try:
            while chunk := sock.recv(65_536):
                reply += chunk
        except OSError:
            pass
        answer.append(reply)


def test_slow_clients_do_not_block_others_and_time_out(server, client, ready_scene):
    """Byte-by-byte uploads (slowloris) and a client that never finishes its headers: others are served
    meanwhile, and a body that has not arrived within the request deadline gets 408."""
    stop = threading.Event()
    answers: list[bytes] = []
    slow = [threading.Thread(target=_slow_body, args=(server.port, "/v1/scenes", 10_000, 0.2, stop, answers))
            for _ in range(8)]
    header_only = socket.create_connection(("127.0.0.1", server.port))
    header_only.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nContent-")  # and nothing more
    try:
        for thread in slow:
            thread.start()
        time.sleep(1.0)
        started = time.monotonic()
        for _ in range(3):
            still_works(client, ready_scene)
            assert client.post(f"/v1/scenes/{ready_scene}/answer",
                               json={"question": QUESTION, "max_new_tokens": 4}).status_code == 200
        assert time.monotonic() - started < 30  # served alongside the slow ones (takes well under a second)
        for thread in slow:
            thread.join(TIMEOUT_S + 30)
        assert len(answers) == len(slow)
        for reply in answers:
            head, _, body = reply.partition(b"\r\n\r\n")
            assert head.startswith(b"HTTP/1.1 408"), reply[:300]
            assert b'"body_timeout"' in body and b"body" in body
    finally:
        stop.set()
        header_only.close()
    still_works(client, ready_scene)
