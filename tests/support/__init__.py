"""What the tests (and bench/load.py, deploy/local/replicas.py) share: real server processes, scenes to
send them, and parsers for what they send back. One place, so a server is spawned one way everywhere.

``tests`` is on pytest's ``pythonpath`` (pyproject.toml), so a test module imports ``support`` directly;
a script puts ``tests/`` on ``sys.path`` first.

Example::

    from support import ServerProcess, lidar_scene, upload

    with ServerProcess("--no-warmup") as server, server.client() as http:
        sid = upload(http, lidar_scene(1))
"""

from .app import asgi_client, ready_app
from .parsing import error_of, metric, metrics, sse_events, until, wait_for
from .scenes import MSGPACK, NUSCENES_SAMPLE, lidar_scene, nuscenes_scene, upload
from .server import STARTUP_TIMEOUT_S, ServerProcess, free_port

__all__ = [
    "MSGPACK", "NUSCENES_SAMPLE", "STARTUP_TIMEOUT_S", "ServerProcess", "asgi_client", "error_of", "free_port",
    "lidar_scene", "metric", "metrics", "nuscenes_scene", "ready_app", "sse_events", "until", "upload", "wait_for",
]
