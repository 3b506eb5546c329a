"""The scheduler decides what runs next; it never touches tensors.

It owns every queue (prefill, occupancy, trajectory, waiting sequences) and the running set, and each
step asks it for one :class:`StepPlan` (nano-vllm's ``schedule()``): what a lane runs now, and what it
dropped. Admission refuses before any expensive work when a queue is full. Cancelled and expired
entries are dropped when met, as TGI's queue does, running sequences included. Joining sequences are
admitted between decode steps under a token budget, so a burst of long questions cannot stall the
sequences already running.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

from .config import EngineConfig
from .errors import Cancelled, DeadlineExceeded, Draining, Overloaded
from .requests import OccupancyItem, PrefillItem, Sequence, TrajectoryItem, WorkItem

KINDS = {PrefillItem: "prefill", OccupancyItem: "occupancy", TrajectoryItem: "trajectory", Sequence: "decode"}


@dataclass
class StepPlan:
    """One step of one lane: the batches to run, the sequences that join and whether to decode."""

    prefills: list[PrefillItem] = field(default_factory=list)
    occupancy: list[OccupancyItem] = field(default_factory=list)
    trajectories: list[TrajectoryItem] = field(default_factory=list)
    joiners: list[Sequence] = field(default_factory=list)
    decode: bool = False  # a decode step for every running sequence (joiners included)
    dropped: list[tuple[WorkItem, Exception]] = field(default_factory=list)

    @property
    def taken(self) -> list[WorkItem]:
        """What the plan took out of the queues: neither queued nor running until it has run."""
        return [*self.prefills, *self.occupancy, *self.trajectories, *self.joiners]


class Scheduler:
    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.queues: dict[str, deque] = {kind: deque() for kind in KINDS.values()}
        self.running: list[Sequence] = []
        self.is_draining = False

    def depths(self) -> dict[str, int]:
        return {kind: len(queue) for kind, queue in self.queues.items()}

    def has_work(self, lane: str | None = None) -> bool:
        """Whether ``lane`` (decode, background; None: either) has anything queued or running."""
        q = self.queues
        background = bool(q["prefill"] or q["occupancy"] or q["trajectory"])
        decode = bool(q["decode"] or self.running)
        return {"background": background, "decode": decode}.get(lane, background or decode)

    def admit(self, item: WorkItem) -> None:
        """Queue ``item`` or raise at once: nothing expensive has happened yet."""
        if self.is_draining:
            raise Draining("the server is shutting down; retry on another replica")
        kind = self.kind_of(item)
        queue = self.queues[kind]
        if len(queue) >= self.config.max_queue:
            raise Overloaded(f"{kind} queue is full ({self.config.max_queue} waiting)")
        queue.append(item)

    @staticmethod
    def kind_of(item: WorkItem) -> str:
        """The queue an item belongs to (the observer's ``kind`` label)."""
        return KINDS[type(item)]

    # ------------------------------------------------------------------------------------ planning

    def schedule(self, lane: str | None, now: float) -> StepPlan:
        """What ``lane`` runs this step: background — a prefill batch, an occupancy batch and the trajectories;
        decode — the joiners and a decode step; None — all of it. Joiners count as running from here on."""
        plan = StepPlan()
        if lane in (None, "background"):
            plan.prefills = self._next_prefill(now, plan.dropped)
            plan.occupancy = self._take(self.queues["occupancy"], self.config.max_batch_size, now, plan.dropped)
            plan.trajectories = self._take(self.queues["trajectory"], self.config.max_batch_size, now, plan.dropped)
        if lane in (None, "decode"):
            self.running, gone = self._split_live(self.running, now)
            plan.dropped += gone
            plan.joiners = self._next_joiners(now, plan.dropped)
            self.running += plan.joiners
            plan.decode = bool(self.running)
        return plan

    def prefill_due_in(self, now: float) -> float | None:
        """Seconds until the waiting prefill batch is due, if one is waiting."""
        queue = self.queues["prefill"]
        if not queue:
            return None
        return max(0.0, queue[0].submitted + self.config.max_batch_wait_ms / 1000 - now)

    def finish(self, sequences: list[Sequence]) -> None:
        """Sequences that ended (answered or failed) leave the running set."""
        ended = set(map(id, sequences))
        self.running = [s for s in self.running if id(s) not in ended]

    def take_everything(self) -> list[WorkItem]:
        """Empty every queue and the running set (the engine is failing them all)."""
        items = [item for queue in self.queues.values() for item in queue] + self.running
        for queue in self.queues.values():
            queue.clear()
        self.running = []
        return items

    @staticmethod
    def _split_live(items, now: float) -> tuple[list, list[tuple[WorkItem, Exception]]]:
        """(live items, dropped ones with why): cancelled and expired entries are dropped."""
        live, dropped = [], []
        for item in items:
            if item.cancelled:
                dropped.append((item, Cancelled("cancelled while queued" if item.started is None else "the client went away")))
            elif item.is_expired(now):
                during = "while it was queued" if item.started is None else "during generation"
                dropped.append((item, DeadlineExceeded(f"the request deadline passed {during}")))
            else:
                live.append(item)
        return live, dropped

    def _live_queue(self, queue: deque, now: float, dropped: list) -> None:
        live, gone = self._split_live(queue, now)
        queue.clear()
        queue.extend(live)
        dropped += gone

    def _take(self, queue: deque, count: int, now: float, dropped: list) -> list:
        self._live_queue(queue, now, dropped)
        return [queue.popleft() for _ in range(min(count, len(queue)))]

    def _next_prefill(self, now: float, dropped: list) -> list[PrefillItem]:
        """A prefill batch once it is full, or its oldest scene has waited ``max_batch_wait_ms``."""
        queue = self.queues["prefill"]
        self._live_queue(queue, now, dropped)
        if not queue:
            return []
        waited_ms = (now - queue[0].submitted) * 1000
        if len(queue) < self.config.max_batch_size and waited_ms < self.config.max_batch_wait_ms and not self.is_draining:
            return []
        return self._take(queue, self.config.max_batch_size, now, dropped)

    def _next_joiners(self, now: float, dropped: list) -> list[Sequence]:
        """Waiting sequences that fit the free slots and this step's token budget."""
        waiting = self.queues["decode"]
        self._live_queue(waiting, now, dropped)
        joiners: list[Sequence] = []
        running = len(self.running)
        budget = self.config.step_token_budget - running
        while waiting and running + len(joiners) < self.config.max_running:
            cost = len(waiting[0].question_ids)
            # An idle engine always takes one, however long, so nothing waits forever.
            if cost > budget and (joiners or running):
                break
            budget -= cost
            joiners.append(waiting.popleft())
        return joiners

    @staticmethod
    def now() -> float:
        return time.monotonic()
