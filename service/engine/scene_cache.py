"""The scene cache: per scene id, the preprocessed scene, its prefix state and its dense head results.

LRU bounded in bytes. Scenes are preprocessed (JPEG decode, resize) by the uploading handler's thread,
so the worker only ever runs the model. When an entry is evicted the scene is gone and the client
re-uploads it (ids are content hashes, so any replica can rebuild it). Thread-safe: HTTP handlers
read it, the worker writes.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivepi.model.drivepi import PrefixState, head_maps_nbytes
from drivepi.model.grounding import SceneAccount
from drivepi.model.preprocess import SceneBatch


@dataclass
class SceneMaps:
    """What the background lane draws of one scene beside its prefix: the occupancy route's labels uint8 [X, Y, Z]
    and flow float16 [X, Y, Z, 2] (what the wire sends, half the memory), a caption's road layout and "Nearby: …"
    as the dense heads say them, and the object head's agents float32 [K, 11] (``heads.AGENT_FIELDS``) with its
    calibrated counts per class float32 [C] (None without them)."""

    labels: np.ndarray
    flow: np.ndarray
    account: SceneAccount
    agents: np.ndarray | None
    counts: np.ndarray | None

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.labels, self.flow, self.agents, self.counts) if a is not None)


@dataclass
class SceneEntry:
    batch: SceneBatch  # one scene, preprocessed
    num_points: int = 0
    num_cameras: int = 0
    created: float = 0.0
    prefix: PrefixState | None = None
    maps: SceneMaps | None = None  # the occupancy run's results, once drawn
    # The uploaded (name, JPEG/PNG bytes) per camera, for viewers; counted in the cache bound like the rest.
    images: tuple[tuple[str, bytes], ...] = ()
    scene_bytes: int = field(init=False)

    def __post_init__(self) -> None:
        self.scene_bytes = self.batch.nbytes + sum(len(image) for _, image in self.images)

    def image(self, name: str) -> bytes | None:
        return next((image for camera, image in self.images if camera == name), None)

    def shed_head_maps(self) -> int:
        """Drop the head maps the prefix keeps after a question (``PrefixState.heads``; the next question
        recomputes them); returns the bytes freed."""
        heads = None if self.prefix is None else self.prefix.heads
        if heads is None:
            return 0
        # The maps' own bytes, not the prefix's before and after: the decode lane may cache maps again
        # meanwhile (DrivePI.head_inputs), and a difference taken across that is wrong.
        self.prefix.heads = None
        return head_maps_nbytes(heads)

    @property
    def prefix_tokens(self) -> int | None:
        return None if self.prefix is None else self.prefix.length

    @property
    def has_occupancy(self) -> bool:
        return self.maps is not None

    @property
    def status_row(self) -> tuple[int | None, bool, int]:
        """What the engine core tells the server's mirror about the entry: prefix tokens, occupancy cached, bytes."""
        return self.prefix_tokens, self.has_occupancy, self.nbytes

    @property
    def command(self) -> int:
        """The command index the scene was uploaded with (``len(COMMANDS)``: none)."""
        return int(self.batch.command[0])

    @property
    def nbytes(self) -> int:
        total = self.scene_bytes
        if self.prefix is not None:
            total += self.prefix.nbytes
        if self.maps is not None:
            total += self.maps.nbytes
        return total


class SceneCache:
    """Example::

        cache = SceneCache(max_bytes=512 << 20)
        cache.put("ab12…", SceneEntry(preprocess([scene], config)))
        entry = cache.get("ab12…")     # counts a hit and makes it most recent
    """

    def __init__(self, max_bytes: int, on_event: Callable[[str], None] = lambda event: None) -> None:
        self.max_bytes = max_bytes
        self._entries: OrderedDict[str, SceneEntry] = OrderedDict()
        self._lock = threading.Lock()
        self._on_event = on_event
        self.hits = self.misses = self.evictions = 0
        self.nbytes = 0
        self.version = 0  # grows with every change of what the cache holds or of an entry's bytes

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, scene_id: str) -> bool:
        return scene_id in self._entries

    def get(self, scene_id: str, count: bool = True) -> SceneEntry | None:
        with self._lock:
            entry = self._entries.get(scene_id)
            if entry is not None:
                self._entries.move_to_end(scene_id)
            if count:
                if entry is None:
                    self.misses += 1
                else:
                    self.hits += 1
        if count:
            self._on_event("miss" if entry is None else "hit")
        return entry

    def put(self, scene_id: str, entry: SceneEntry) -> None:
        with self._lock:
            self._entries[scene_id] = entry
            self._entries.move_to_end(scene_id)
        self.refresh()

    def refresh(self) -> None:
        """Recount bytes (an entry grew) and, beyond the bound, shed the head maps entries keep (least recently
        used first: they are recomputed, a scene is not), then evict least-recently-used entries."""
        evicted = 0
        with self._lock:
            self.nbytes = sum(e.nbytes for e in self._entries.values())
            for entry in self._entries.values():
                if self.nbytes <= self.max_bytes:
                    break
                self.nbytes -= entry.shed_head_maps()
            # The newest entry stays even if it alone exceeds the bound: the request that made it needs it.
            while self.nbytes > self.max_bytes and len(self._entries) > 1:
                _, entry = self._entries.popitem(last=False)
                self.nbytes -= entry.nbytes
                evicted += 1
            # Recounted: entries grow outside the lock (a question caches its scene's head maps), so the
            # running sum above is only good enough to decide what to shed.
            self.nbytes = sum(e.nbytes for e in self._entries.values())
            self.evictions += evicted
            self.version += 1
        for _ in range(evicted):
            self._on_event("eviction")

    def delete(self, scene_id: str) -> bool:
        with self._lock:
            entry = self._entries.pop(scene_id, None)
            if entry is not None:
                self.nbytes -= entry.nbytes
                self.version += 1
        return entry is not None

    def summary(self) -> dict[str, tuple[int | None, bool, int]]:
        """Per scene id: (prefix tokens or None, whether its occupancy is cached, bytes)."""
        with self._lock:
            return {sid: entry.status_row for sid, entry in self._entries.items()}
