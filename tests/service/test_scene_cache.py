"""The scene cache alone: an LRU bounded in bytes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from drivepi.service.engine.scene_cache import SceneCache, SceneEntry


def test_scene_cache_is_an_lru_bounded_in_bytes():
    def entry(num_bytes: int) -> SceneEntry:
        return SceneEntry(SimpleNamespace(nbytes=num_bytes))  # the cache reads only the batch's size

    events: list[str] = []
    cache = SceneCache(max_bytes=250, on_event=events.append)
    cache.put("a", entry(100))
    cache.put("b", entry(100))
    assert cache.nbytes == 200
    assert cache.get("a") is not None  # "a" is now the most recent
    cache.put("c", entry(100))
    assert "b" not in cache and "a" in cache and "c" in cache
    assert cache.get("b") is None
    assert (cache.hits, cache.misses, cache.evictions) == (1, 1, 1)
    assert events == ["hit", "eviction", "miss"]
    cache.get("a").occupancy = np.zeros(60, np.uint8)  # an entry grows: refresh() recounts and evicts
    cache.refresh()
    assert cache.nbytes == 160 and len(cache) == 1
    cache.put("big", entry(1000))  # alone over the bound: kept, since its request needs it
    assert len(cache) == 1 and "big" in cache and cache.nbytes == 1000
    assert cache.delete("big") and cache.nbytes == 0 and not cache.delete("big")
