"""DrivePI Serve clients: the Python :class:`Client` / :class:`AsyncClient`, the wire formats (``wire``),
the nuScenes adapter (``nuscenes``) and the terminal commands (``cli``).

Example::

    from drivepi.clients import Client

    with Client("http://127.0.0.1:8000") as client:
        sid = client.world_scene(seed=3)
        print(client.answer(sid, "What is the safe action of the ego car?"))
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .client import SCENE_ID_HEADER, Answer, AsyncClient, Client, DrivePIError, InferResult

__all__ = ["SCENE_ID_HEADER", "Answer", "AsyncClient", "Client", "DrivePIError", "InferResult"]


def __getattr__(name: str) -> Any:
    # Lazy, so importing drivepi.clients.wire (as the model and the service do) does not load httpx.
    if name in __all__:
        from . import client

        return getattr(client, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
