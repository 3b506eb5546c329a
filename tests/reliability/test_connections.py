"""Connections and anonymous requests against real servers (``drivepi serve`` as the Docker image runs it,
with no proxy in front): what an attacker without the key, or a client that never finishes, can cost.

- a request without the key is refused before its body is read: sixteen maximum-size anonymous bodies
  at once leave peak RSS where it was, and a body declared but never sent gets its 401 at once;
- a connection that never finishes its headers (nothing sent, half a request line, headers trickled a
  byte at a time) is closed after the header timeout;
- a flood of idle and half-open connections past the file-descriptor limit does not kill the process,
  and ``/livez`` and a good request are answered during it and after it.
"""

from __future__ import annotations

import os
import resource
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from support import ServerProcess, lidar_scene, upload

pytestmark = pytest.mark.reliability

KEY = "connection-test-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
HEADER_TIMEOUT_S = 2.0
FD_LIMIT = 1024
QUESTION = "What is the safe action of the ego car?"


@contextmanager
def descriptor_limit(limit: int) -> Iterator[None]:
    """Children started inside inherit a soft RLIMIT_NOFILE of ``limit`` (this process keeps its own after)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(limit, hard), hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


@pytest.fixture(scope="module")
def server():
    with descriptor_limit(FD_LIMIT):
        process = ServerProcess("--no-warmup", "--api-key", KEY, "--header-timeout-s", str(HEADER_TIMEOUT_S))
    with process:
        yield process


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def reset_peak_rss(pid: int) -> bool:
    """Linux resets VmHWM to the current RSS on ``5`` in clear_refs (4.0+); False where that is not allowed."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def closed_by_peer(sock: socket.socket, within: float) -> bool:
    """True once the server closes the connection (EOF or reset) within ``within`` seconds (a hang guard)."""
    sock.settimeout(within)
    try:
        while sock.recv(65_536):
            pass
        return True
    except ConnectionError:
        return True
    except TimeoutError:
        return False


def good_request_works(server) -> None:
    with server.client(headers=AUTH, timeout=30) as http:
        assert http.get("/livez").status_code == 200
        sid = upload(http, lidar_scene(5150, num_points=500))
        assert http.get(f"/v1/scenes/{sid}/trajectory").status_code == 200


# ------------------------------------------------------------------------------------------ anonymous bodies

POST_ROUTES = ("/v1/scenes", "/v1/infer", "/v1/scenes/{sid}/answer", "/v1/chat/completions", "/v1/world/scenes")


def _anonymous_upload(port: int, path: str, content_type: str, size: int, replies: list) -> None:
    """Headers of a ``size``-byte body without the key, the reply (which comes at once), then the body of
    zeros for as long as the server takes it (it discards it until the header deadline closes the connection)."""
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {content_type}\r\n"
                     f"Content-Length: {size}\r\n\r\n".encode())
        reply = b""
        while b"\r\n\r\n" not in reply and (data := sock.recv(65_536)):
            reply += data
        replies.append(reply)
        chunk, sent = b"\x00" * (1 << 20), 0
        try:
            while sent < size:
                sock.sendall(chunk[:size - sent])
                sent += min(len(chunk), size - sent)
        except OSError:
            pass  # closed by the server's header deadline


def test_anonymous_maximum_size_bodies_cost_no_memory(server):
    """16 anonymous bodies of --max-body-bytes (64 MiB, the default) at once, over every POST route."""
    pid, size = server.process.pid, 64 << 20
    good_request_works(server)  # the model and the request path are warm: what follows is the bodies only
    reset = reset_peak_rss(pid)
    before = peak_rss_mib(pid) if reset else server.rss_mib()
    replies: list[bytes] = []
    threads = [threading.Thread(target=_anonymous_upload, args=(
        server.port, POST_ROUTES[i % len(POST_ROUTES)].format(sid="0" * 64),
        "application/msgpack" if i % len(POST_ROUTES) < 2 else "application/json", size, replies)) for i in range(16)]
    peak = [before]
    done = threading.Event()

    def sample() -> None:  # where the kernel's peak cannot be reset, sample RSS while the bodies arrive
        while not done.is_set():
            peak[0] = max(peak[0], server.rss_mib())
            time.sleep(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    done.set()
    sampler.join()
    after = max(peak_rss_mib(pid), peak[0]) if reset else peak[0]
    print(f"\npeak RSS {before:.0f} MiB -> {after:.0f} MiB over 16 anonymous 64 MiB bodies (reset peak: {reset})")
    assert len(replies) == 16 and all(reply.startswith(b"HTTP/1.1 401") for reply in replies), \
        [reply[:60] for reply in replies]
    assert after - before < 50, (before, after)
    good_request_works(server)


def test_an_anonymous_body_never_sent_is_refused_at_once(server):
    """A declared body that never comes does not hold a handler: the 401 is sent without waiting for it."""
    for path in POST_ROUTES:
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
            sock.sendall(f"POST {path.format(sid='0' * 64)} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                         "Content-Length: 60000000\r\n\r\n".encode())
            sock.settimeout(HEADER_TIMEOUT_S * 5)  # a hang guard: the request deadline would be 60 s
            assert sock.recv(65_536).startswith(b"HTTP/1.1 401"), path


# ------------------------------------------------------------------------------------------ unfinished headers


def test_connections_without_a_whole_request_are_closed_after_the_header_timeout(server):
    silent = socket.create_connection(("127.0.0.1", server.port))
    half = socket.create_connection(("127.0.0.1", server.port))
    half.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nContent-")
    trickle = socket.create_connection(("127.0.0.1", server.port))
    after_response = socket.create_connection(("127.0.0.1", server.port))
    after_response.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\nGET /li")  # one answer, then half a request
    stop = threading.Event()

    def drip() -> None:  # a byte of headers at a time, each well inside the header timeout
        for byte in b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 10_000:
            if stop.wait(HEADER_TIMEOUT_S / 4):
                return
            try:
                trickle.send(bytes([byte]))
            except OSError:
                return

    dripper = threading.Thread(target=drip)
    dripper.start()
    try:
        for name, sock in (("silent", silent), ("half", half), ("trickle", trickle), ("after a response", after_response)):
            assert closed_by_peer(sock, HEADER_TIMEOUT_S * 10), f"{name} connection still open"
    finally:
        stop.set()
        dripper.join()
        for sock in (silent, half, trickle, after_response):
            sock.close()
    good_request_works(server)


# ------------------------------------------------------------------------------------------ a flood


def test_a_flood_of_idle_connections_past_the_descriptor_limit(server):
    """2,000 idle or half-open connections against a process limited to 1,024 descriptors."""
    pid = server.process.pid
    flood: list[socket.socket] = []
    for i in range(2000):
        sock = socket.socket()
        sock.settimeout(30)
        sock.connect(("127.0.0.1", server.port))
        if i % 2:
            sock.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Never: ")
        flood.append(sock)
    try:
        assert server.process.poll() is None
        assert open_fds(pid) < FD_LIMIT
        # During the flood: the newest connections shed the oldest idle ones, so a probe gets through.
        started = time.monotonic()
        with server.client(headers=AUTH, timeout=HEADER_TIMEOUT_S * 10) as http:
            assert http.get("/livez").status_code == 200
            answered = time.monotonic() - started
            response = http.post(f"/v1/scenes/{upload(http, lidar_scene(5151, num_points=500))}/answer",
                                 json={"question": QUESTION, "max_new_tokens": 2})
            assert response.status_code == 200, response.text
        print(f"\n/livez answered {answered:.2f} s into a flood of 2000 connections; server fds {open_fds(pid)}")
    finally:
        for sock in flood:
            sock.close()
    assert server.process.poll() is None
    good_request_works(server)
    assert "Too many open files" not in server.log()
