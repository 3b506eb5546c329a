"""Bounds on connections that uvicorn does not have: a deadline for a request's headers, and a cap on
open connections that sheds idle ones first.

uvicorn closes an idle keep-alive connection after ``timeout_keep_alive`` (which the server sets from
``--keep-alive-timeout-s``), but only once a response has gone out, and any byte from the client cancels
that timer: a connection that never finishes its headers, or trickles them, is held forever, and its
file descriptor with it. Enough of them (a few hundred at a 1024-descriptor limit) make the process
unable to accept anyone, its probes included. uvicorn's ``limit_concurrency`` does not help: it answers
503 to every request (``/livez`` too) once the connections reach it, and never closes the idle ones.

:class:`BoundedH11Protocol` is uvicorn's h11 protocol plus:

- a header deadline: from the moment a connection opens, or its last response ends, the next request's
  headers must be complete within ``header_timeout_s``, else the connection is closed;
- a cap: past ``max_connections`` open connections, a new one closes the connection that has waited
  longest for a request (an idle keep-alive or a half-sent header), or itself if every other one is in
  a request. The server stays reachable: a flood of idle connections churns among themselves.

Example::

    guard = ConnectionGuard(header_timeout_s=10, max_connections=1000)
    config = uvicorn.Config(app, http=guard.protocol_factory())
"""

from __future__ import annotations

import asyncio
import functools
import logging
import resource
from dataclasses import dataclass, field
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("drivepi.service")

# Descriptors kept for everything that is not a client connection (the listening socket, the event loop,
# the engine's threads and pipes, log files, the model's files while loading).
RESERVED_FDS = 64
# The listen backlog. asyncio accepts up to this many connections per loop iteration, and a connection
# reaches connection_made (where the cap sheds) two iterations later, its shed victim's socket closes one
# later still: so up to ~4 backlogs of descriptors are open beyond the cap. The cap leaves that room below
# the descriptor limit, so accept() never fails with EMFILE, which would also starve everything else in
# the process of descriptors. (uvicorn's default backlog is 2048: that would need 8,000 spare descriptors.)
BACKLOG = 64
HEADROOM_FDS = 4 * BACKLOG


def connection_cap(wanted: int) -> int:
    """``wanted``, lowered to what the process's file-descriptor limit allows (with a reserve and the headroom)."""
    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft - RESERVED_FDS - HEADROOM_FDS >= wanted:
        return wanted
    cap = max(1, soft - RESERVED_FDS - HEADROOM_FDS)
    log.warning("max_connections %d lowered to %d: the file-descriptor limit is %d", wanted, cap, soft)
    return cap


@dataclass
class ConnectionGuard:
    """What every connection of one server shares: the limits, and the connections waiting for a request,
    oldest first (a dict keeps insertion order, so finding the one to shed is O(1))."""

    header_timeout_s: float
    max_connections: int
    waiting: dict[BoundedH11Protocol, None] = field(default_factory=dict)
    shed: int = 0  # connections closed to make room (for the log and tests)
    timed_out: int = 0  # connections closed for headers that did not arrive in time

    def protocol_factory(self) -> Any:
        return functools.partial(BoundedH11Protocol, guard=self)


class BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline and a connection cap (see the module docstring)."""

    def __init__(self, *args: Any, guard: ConnectionGuard, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.guard = guard
        self._header_timer: asyncio.TimerHandle | None = None
        self._waiting_cycle: object = None  # the request cycle current when the wait began

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._await_request()
        if len(self.connections) > self.guard.max_connections:
            self._make_room()

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_waiting()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        if self.cycle is not self._waiting_cycle:  # h11 parsed a new request's headers: a cycle began
            self._stop_waiting()

    def on_response_complete(self) -> None:
        # Armed before uvicorn starts the next cycle: a pipelined request already buffered disarms it at once.
        self._await_request()
        super().on_response_complete()

    # ------------------------------------------------------------------------------------ internals

    def _await_request(self) -> None:
        self._stop_waiting()
        self._waiting_cycle = self.cycle
        self.guard.waiting[self] = None
        self._header_timer = self.loop.call_later(self.guard.header_timeout_s, self._headers_too_late)

    def _stop_waiting(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        self.guard.waiting.pop(self, None)

    def _headers_too_late(self) -> None:
        self._header_timer = None
        self.guard.waiting.pop(self, None)
        if not self.transport.is_closing():
            self.guard.timed_out += 1
            self.transport.close()

    def _make_room(self) -> None:
        """Close the connection that has waited longest for a request (not this new one, which is about to
        send its own), or this one if every other connection is in the middle of a request."""
        victim = next((other for other in self.guard.waiting if other is not self), self)
        victim._stop_waiting()
        self.guard.shed += 1
        if self.guard.shed % 1000 == 1:
            log.warning("more than %d connections: closing idle ones (%d so far)", self.guard.max_connections,
                        self.guard.shed)
        victim.transport.close()
