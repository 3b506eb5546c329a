"""Soak: ten minutes of mixed closed-loop load (bench/load.py's workload) after a two-minute warm-up; the
server's resident memory (its process and its engine core's) may not grow by 5% or more, and nothing may fail.

    .venv/bin/pytest -q -s -m slow tests/reliability/test_soak.py            # ~13 minutes
    SOAK_SECONDS=120 .venv/bin/pytest -q -s -m slow tests/reliability/test_soak.py

The scene cache is bounded small (64 MiB) so that it is full before the warm-up ends: growth after that
is a leak, not the cache doing its job. The server runs with a fixed glibc mmap threshold: with the
default (dynamic) one, the heap keeps the multi-megabyte tensor buffers that scenes and answers free,
and RSS crept +6.4 % in ten minutes at ~800 MB; with the threshold fixed, the same load held at ~500 MB,
-0.5 % (docs/reliability.md). What is measured is then what the process holds, not what malloc keeps.
"""

from __future__ import annotations

import asyncio
import importlib.util
import os
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from support import ServerProcess, metric, metrics

pytestmark = [pytest.mark.reliability, pytest.mark.slow]

WARMUP_S = float(os.environ.get("SOAK_WARMUP_SECONDS", "120"))
SOAK_S = float(os.environ.get("SOAK_SECONDS", "600"))
CONCURRENCY = 4
CACHE_BYTES = 64 << 20


def _load_bench():
    path = Path(__file__).resolve().parents[2] / "bench" / "load.py"
    spec = importlib.util.spec_from_file_location("drivepi_bench_load", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(WARMUP_S + SOAK_S + 300)  # longer than the suite's 600 s default
def test_soak_memory_is_flat_and_nothing_fails(monkeypatch):
    load = _load_bench()
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")  # the server process inherits these
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    server = ServerProcess("--no-warmup", "--scene-cache-bytes", str(CACHE_BYTES)).wait_ready()
    samples: list[tuple[float, float]] = []  # (seconds since start, RSS MB)
    stop = threading.Event()

    def sample() -> None:
        """The server's RSS and its engine core's, together (the core holds the model and the scene cache)."""
        started = time.monotonic()
        pids = [server.process.pid, *server.children()]
        while not stop.wait(5.0):
            sizes = [load.rss_mb(pid) for pid in pids]
            if all(size is not None for size in sizes):
                samples.append((time.monotonic() - started, sum(sizes)))

    sampler = threading.Thread(target=sample, daemon=True)
    try:
        workload = load.Workload(load.base_scenes(3, 0), load.parse_mix("upload=1,answer=6,occupancy=2,trajectory=1"),
                                 max_new_tokens=24, seed=0)

        async def main():
            limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
            async with httpx.AsyncClient(base_url=server.url, timeout=120, limits=limits) as client:
                await load.prepare_pool(client, workload, 4)
                sampler.start()
                return await load.run_load(client, workload, num_requests=10**9, request_rate=float("inf"),
                                           burstiness=1.0, max_concurrency=None, concurrency=CONCURRENCY,
                                           duration=WARMUP_S + SOAK_S, seed=0)

        results, duration = asyncio.run(main())
        stop.set()
        sampler.join()
        with server.client() as client:
            after = metrics(client)
        summary = load.summarise(results, duration, {})
    finally:
        stop.set()
        server.stop()

    warm = [rss for t, rss in samples if WARMUP_S <= t < WARMUP_S + 60]
    end = [rss for t, rss in samples if t >= WARMUP_S + SOAK_S - 60]
    assert warm and end
    growth = float(np.median(end)) / float(np.median(warm)) - 1.0
    print(f"\nsoak: {summary['completed']} requests ok in {duration:.0f} s ({summary['request_throughput']:.2f} req/s, "
          f"{summary['output_token_throughput']:.1f} tok/s), errors {summary['errors']}; RSS after warm-up "
          f"{np.median(warm):.0f} MB, at the end {np.median(end):.0f} MB ({growth * 100:+.1f}%), "
          f"peak {max(rss for _, rss in samples):.0f} MB; per minute: "
          + " ".join(f"{rss:.0f}" for t, rss in samples if int(t) % 60 < 5))
    failures = [r for r in results if not r.ok and r.status != 404]  # 404: a scene the small cache evicted
    assert not failures, failures[:5]
    assert summary["completed"] >= 50
    assert metric(after, "drivepi_scene_cache_evictions_total") > 0  # the cache really was full
    assert growth < 0.05
