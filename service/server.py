"""Running the app under uvicorn with a graceful SIGTERM: drain first, then exit 0."""

from __future__ import annotations

import asyncio
import logging
import signal
from types import FrameType

import uvicorn

from .app import create_app
from .connections import BACKLOG, ConnectionGuard, connection_cap
from .runtime import FAILED, Runtime
from .settings import Settings

log = logging.getLogger("drivepi.service")


class DrainingServer(uvicorn.Server):
    """On the first SIGTERM/SIGINT: readiness turns 503, new requests get 503, in-flight ones finish
    (up to the drain timeout), then uvicorn shuts down. A second signal exits at once.

    uvicorn's own handler would close the listening socket at once (new clients then see refused
    connections, not a 503) and re-raise the signal after shutdown (exit status 143, not 0).
    """

    def __init__(self, config: uvicorn.Config, runtime: Runtime) -> None:
        super().__init__(config)
        self.runtime = runtime
        self._drain_task: asyncio.Task | None = None
        self.model_failed = False

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self._drain_task is not None or self.runtime.phase != "ready":
            self.should_exit = True
            if self._drain_task is not None:
                self.force_exit = True
            return
        log.info("signal %s: draining", signal.Signals(sig).name)
        loop = asyncio.get_event_loop()
        self._drain_task = loop.create_task(self._drain_then_exit())

    async def _drain_then_exit(self) -> None:
        await self.runtime.drain()
        self.should_exit = True

    async def on_tick(self, counter: int) -> bool:
        # A model that failed to load ends the process (status 1) rather than leave it answering 503.
        self.model_failed = self.model_failed or self.runtime.phase == FAILED
        return self.model_failed or await super().on_tick(counter)


def serve(settings: Settings) -> int:
    """Serve until SIGTERM (then 0, after the drain) or a failed model load (then 1, the error logged)."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    runtime = Runtime(settings)
    app = create_app(settings, runtime)
    # Connections are bounded here, not only by a proxy in front: the Docker image runs this bare.
    guard = ConnectionGuard(settings.header_timeout_s, connection_cap(settings.max_connections))
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            access_log=False, timeout_graceful_shutdown=int(settings.drain_timeout_s) + 5,
                            http=guard.protocol_factory(), timeout_keep_alive=settings.keep_alive_timeout_s,
                            backlog=BACKLOG)
    server = DrainingServer(config, runtime)
    server.run()
    return 1 if server.model_failed else 0
