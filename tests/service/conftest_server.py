"""A real server for the HTTP tests: ``python -m drivepi.service`` in a subprocess on a free loopback port.

Not a conftest pytest loads by itself: test modules import what they need from it, so the engine
tests in this folder never pay for a server process. Helpers parse what the server sends back:
Prometheus text, TGI server-sent events, error bodies.

Example::

    with ServerProcess("--no-warmup") as server, server.client() as client:
        assert client.get("/readyz").status_code == 200
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from drivepi.clients.nuscenes import scene_from_frame
from drivepi.clients.wire import Ego, Scene, encode_scene

MSGPACK = {"content-type": "application/msgpack"}
NUSCENES_SAMPLE = Path("/work/shared/data/nuscenes-sample")
STARTUP_TIMEOUT_S = 180.0  # model load on two shared CPU cores, with other tests beside it


def free_port() -> int:
    """A port nobody listens on (``--port 0`` would work but the server does not report what it got)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``python -m drivepi.service ARGS --port <free>`` until ``stop()``; its log goes to a temp file."""

    def __init__(self, *args: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = tempfile.NamedTemporaryFile("w+b", prefix="drivepi-serve-", suffix=".log", delete=False)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "2"}
        env = {k: v for k, v in env.items() if not k.startswith("DRIVEPI_")}  # flags only, nothing inherited
        self.process = subprocess.Popen(
            [sys.executable, "-m", "drivepi.service", "--host", "127.0.0.1", "--port", str(self.port),
             "--device", "cpu", "--log-level", "warning", *args],
            stdout=self._log, stderr=subprocess.STDOUT, env=env,
        )

    def __enter__(self) -> ServerProcess:
        return self.wait_ready()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_ready(self, timeout: float = STARTUP_TIMEOUT_S) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server not ready after {timeout:.0f} s:\n{self.log()}")

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kwargs.pop("timeout", 60.0), **kwargs)

    def terminate(self) -> None:
        self.process.send_signal(signal.SIGTERM)

    def stop(self) -> int | None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)  # a second signal exits at once
            self.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        return self.process.returncode

    def log(self) -> str:
        if not self._log.closed:  # stop() closes it; the file is still there to read
            self._log.flush()
        return Path(self._log.name).read_text(errors="replace")[-4000:]


# ------------------------------------------------------------------------------------------ scenes


def lidar_scene(seed: int, num_points: int = 2_000) -> Scene:
    """A LiDAR-only scene, small enough for a server with a tight body limit (20 bytes a point)."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([
        rng.uniform(-40, 40, (num_points, 2)), rng.normal(0.0, 1.0, num_points),
        rng.uniform(0, 1, num_points), rng.choice(np.arange(10) * 0.05, num_points),
    ]).astype(np.float32)  # (P, 5): x, y, z, intensity, time lag
    return Scene(lidar_points=points, ego=Ego((5.0, 0.0), (0.0, 0.0), 0.0, "straight"), timestamp=float(seed))


def nuscenes_scene(folder: Path = NUSCENES_SAMPLE) -> Scene | None:
    """The real nuScenes keyframe through the client's adapter: LiDAR in the ego frame, six JPEGs."""
    if not (folder / "frame.json").exists():
        return None
    return scene_from_frame(folder, ego=Ego((5.0, 0.0), (0.0, 0.0), 0.0, "straight"))


def upload(client: httpx.Client, scene: Scene | bytes) -> str:
    body = scene if isinstance(scene, bytes) else encode_scene(scene)
    response = client.post("/v1/scenes", content=body, headers=MSGPACK)
    assert response.status_code in (200, 201), response.text
    return response.json()["scene_id"]


# ------------------------------------------------------------------------------------------ parsing


def metrics(client: httpx.Client) -> dict[tuple[str, frozenset], float]:
    """``{(sample name, frozenset(labels)): value}`` from ``/metrics``."""
    response = client.get("/metrics")
    assert response.status_code == 200
    return {
        (sample.name, frozenset(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
    }


def metric(samples: dict[tuple[str, frozenset], float], name: str, **labels: str) -> float:
    """The sum of ``name`` over every sample whose labels include ``labels`` (0 if none)."""
    wanted = set(labels.items())
    return sum(value for (sample, have), value in samples.items() if sample == name and wanted <= have)


def sse_events(lines: Iterator[str]) -> Iterator[dict]:
    """The JSON of each ``data:`` line of a server-sent event stream."""
    for line in lines:
        if line.startswith("data:"):
            yield json.loads(line[len("data:"):])


def error_of(response: httpx.Response, status: int, field: str | None = None) -> dict:
    """Assert ``response`` is the error model with ``status`` (and a message naming ``field``)."""
    assert response.status_code == status, (response.status_code, response.text)
    assert response.headers["content-type"].startswith("application/json")
    error = response.json()["error"]
    assert set(error) == {"type", "message"} and error["type"] and error["message"]
    if field is not None:
        assert field in error["message"], error
    return error


def wait_for(condition, timeout: float = 20.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return condition()
