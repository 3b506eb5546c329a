"""The scene cache alone: an LRU bounded in bytes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from drivepi.service.engine.scene_cache import SceneCache, SceneEntry, SceneMaps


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
    # An entry grows: refresh() recounts and evicts.
    cache.get("a").maps = SceneMaps(np.zeros(60, np.uint8), np.zeros(0, np.float16), None, None, None)
    cache.refresh()
    assert cache.nbytes == 160 and len(cache) == 1
    cache.put("big", entry(1000))  # alone over the bound: kept, since its request needs it
    assert len(cache) == 1 and "big" in cache and cache.nbytes == 1000
    assert cache.delete("big") and cache.nbytes == 0 and not cache.delete("big")


def test_the_cache_sheds_kept_head_maps_before_it_evicts_a_scene():
    """What a prefix keeps after a question (PrefixState.heads) is recomputed on the next one: over the bound
    it goes first, least recent first, and no scene is evicted while shedding it is enough."""
    import torch

    from drivepi.model.drivepi import PrefixState
    from drivepi.model.heads import HeadInputs

    def entry(with_maps: bool) -> SceneEntry:
        kv = [torch.zeros(1, 1, 10, 1)]  # 40 bytes each of keys and values
        zero = torch.zeros(1)
        prefix = PrefixState(kv, [kv[0].clone()], torch.zeros(1, 1, 1), zero, zero.bool(), zero.long())
        if with_maps:
            maps = torch.zeros(1, 1, 5, 5)  # 100 bytes each of F_out and the neck's map
            prefix.heads = HeadInputs(maps, zero, zero.bool(), zero.long(), maps.clone())
        return SceneEntry(SimpleNamespace(nbytes=100), prefix=prefix)

    cache = SceneCache(max_bytes=700)
    cache.put("a", entry(with_maps=True))  # 100 + 80 + the prefix's small tensors + 200 of head maps
    cache.put("b", entry(with_maps=True))
    assert cache.nbytes <= 700 and len(cache) == 2
    assert cache.get("a", count=False).prefix.heads is None  # the least recent shed its maps…
    assert cache.get("b", count=False).prefix.heads is not None  # …and that was enough
    assert cache.evictions == 0
