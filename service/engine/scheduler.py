"""The scheduler decides what runs next; it never touches tensors.

Three bounded queues (prefill, heads, decode-waiting) and the running decode set. Admission refuses
before any expensive work when a queue is full. Cancelled and expired entries are dropped when met,
as TGI's queue does. Joining sequences are admitted between decode steps under a token budget, so a
burst of long questions cannot stall the sequences already running.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

from .errors import Cancelled, DeadlineExceeded, Draining, Overloaded
from .requests import HeadsItem, PrefillItem, Sequence, WorkItem


@dataclass(frozen=True)
class EngineConfig:
    """Server-side engine settings (the service fills them from its Settings).

    Example::

        EngineConfig(max_batch_size=8, max_batch_wait_ms=5, max_running=32, max_queue=256)
    """

    max_batch_size: int = 8  # scenes per prefill or heads batch
    max_batch_wait_ms: float = 5.0  # how long a prefill waits for company
    max_running: int = 32  # decode slots
    max_queue: int = 256  # waiting requests per queue before refusing
    step_token_budget: int = 512  # tokens per decode step: running sequences + joiners' questions
    cache_bytes: int = 1 << 30
    stall_timeout_s: float = 300.0  # a step running longer than this means a hung worker (0: never)
    # Prefill and heads on a thread of their own beside the decode loop (engine.py), so they never stall it.
    background_lane: bool = True

    def __post_init__(self) -> None:
        for name in ("max_batch_size", "max_running", "max_queue", "step_token_budget", "cache_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be at least 1")
        if self.max_batch_wait_ms < 0:
            raise ValueError("max_batch_wait_ms: must be ≥ 0")
        if self.stall_timeout_s < 0:
            raise ValueError("stall_timeout_s: must be ≥ 0")


class Scheduler:
    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.prefill: deque[PrefillItem] = deque()
        self.heads: deque[HeadsItem] = deque()
        self.waiting: deque[Sequence] = deque()
        self.is_draining = False
        self.dropped: list[tuple[WorkItem, Exception]] = []  # for the engine to report

    def depths(self) -> dict[str, int]:
        return {"prefill": len(self.prefill), "heads": len(self.heads), "decode": len(self.waiting)}

    def has_work(self, num_running: int) -> bool:
        return bool(self.prefill or self.heads or self.waiting or num_running)

    def admit(self, item: WorkItem) -> None:
        """Queue ``item`` or raise at once: nothing expensive has happened yet."""
        if self.is_draining:
            raise Draining("the server is shutting down; retry on another replica")
        queue = self._queue_of(item)
        if len(queue) >= self.config.max_queue:
            raise Overloaded(f"{self.kind_of(item)} queue is full ({self.config.max_queue} waiting)")
        queue.append(item)

    def _queue_of(self, item: WorkItem) -> deque:
        if isinstance(item, PrefillItem):
            return self.prefill
        if isinstance(item, HeadsItem):
            return self.heads
        return self.waiting

    @staticmethod
    def kind_of(item: WorkItem) -> str:
        """The queue an item belongs to: prefill, heads or decode (the observer's ``kind`` label)."""
        return {PrefillItem: "prefill", HeadsItem: "heads"}.get(type(item), "decode")

    def _live(self, queue: deque, now: float) -> None:
        """Drop cancelled and expired entries from a queue, remembering why."""
        kept = deque()
        for item in queue:
            if item.cancelled:
                self.dropped.append((item, Cancelled("cancelled while queued")))
            elif item.is_expired(now):
                self.dropped.append((item, DeadlineExceeded("the request deadline passed while it was queued")))
            else:
                kept.append(item)
        queue.clear()
        queue.extend(kept)

    def next_prefill(self, now: float) -> list[PrefillItem]:
        """A prefill batch once it is full, or its oldest scene has waited ``max_batch_wait_ms``."""
        self._live(self.prefill, now)
        if not self.prefill:
            return []
        waited_ms = (now - self.prefill[0].submitted) * 1000
        if len(self.prefill) < self.config.max_batch_size and waited_ms < self.config.max_batch_wait_ms and not self.is_draining:
            return []
        return [self.prefill.popleft() for _ in range(min(self.config.max_batch_size, len(self.prefill)))]

    def prefill_due_in(self, now: float) -> float | None:
        """Seconds until the waiting prefill batch is due, if one is waiting."""
        if not self.prefill:
            return None
        return max(0.0, self.prefill[0].submitted + self.config.max_batch_wait_ms / 1000 - now)

    def next_heads(self, now: float) -> list[HeadsItem]:
        self._live(self.heads, now)
        return [self.heads.popleft() for _ in range(min(self.config.max_batch_size, len(self.heads)))]

    def next_joiners(self, num_running: int, now: float) -> list[Sequence]:
        """Waiting sequences that fit the free slots and this step's token budget."""
        self._live(self.waiting, now)
        joiners: list[Sequence] = []
        budget = self.config.step_token_budget - num_running
        while self.waiting and num_running + len(joiners) < self.config.max_running:
            cost = len(self.waiting[0].question_ids)
            # An idle engine always takes one, however long, so nothing waits forever.
            if cost > budget and (joiners or num_running):
                break
            budget -= cost
            joiners.append(self.waiting.popleft())
        return joiners

    def drain_dropped(self) -> list[tuple[WorkItem, Exception]]:
        dropped, self.dropped = self.dropped, []
        return dropped

    @staticmethod
    def now() -> float:
        return time.monotonic()
