"""Continuous batching in-process and through HTTP, and a cached scene's TTFT right after an upload.

    .venv/bin/python bench/serving.py --threads 1 --rounds 3 [--one-process]

One run, the modes interleaved by round (the machine is noisy; ratios within a run are what count):

- **tokens/s at 32 concurrent** answers (``ignore_eos``, 32 tokens each, on cached scenes — prefix and
  occupancy computed, as after a scene's first caption or occupancy request; a new scene's heads run is
  ``bench/cadence.py``'s subject): the engine
  in this process with ``max_running=32`` and ``max_running=1``, and a spawned server (``python -m
  drivepi.service``, its engine in a core process of its own) with the same two settings, 32 streamed SSE
  answers at once from an httpx client (``--one-process``: also a server whose engine runs in a thread of
  its own process, as before the engine core);
- **TTFT through HTTP** of a question on a cached scene: idle, and sent right after a new scene's upload
  was answered (the server then decodes, preprocesses and prefills it beside the question).

The engine and the server get the same torch threads (``--threads``); the client shares the machine
with the server, as a client on the same host would.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import httpx
import torch

from drivepi.clients.wire import encode_scene
from drivepi.model.checkpoint import load_default
from drivepi.model.generation import SamplingParams
from drivepi.model.world import generate_scene
from drivepi.service.engine import EngineConfig
from drivepi.service.runtime import tune_allocator

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the one server spawner (tests/support)
from engine import QUESTIONS, engine_throughput, jobs, ready_engine  # noqa: E402
from support.server import ServerProcess  # noqa: E402

MSGPACK = {"content-type": "application/msgpack"}


async def upload(client: httpx.AsyncClient, body: bytes) -> str:
    response = await client.post("/v1/scenes", content=body, headers=MSGPACK)
    response.raise_for_status()
    return response.json()["scene_id"]


async def streamed_answer(client: httpx.AsyncClient, sid: str, question: str, tokens: int) -> tuple[float, int]:
    """(seconds to the first token event, tokens generated) of one streamed answer."""
    started, first, generated = time.perf_counter(), None, 0
    body = {"question": question, "max_new_tokens": tokens, "ignore_eos": True, "stream": True}
    async with client.stream("POST", f"/v1/scenes/{sid}/answer", json=body) as response:
        response.raise_for_status()
        async for line in response.aiter_lines():
            if not line.startswith("data:"):
                continue
            event = json.loads(line[5:])
            if "error" in event:
                raise RuntimeError(f"stream failed: {event}")
            first = first if first is not None else time.perf_counter() - started
            if event.get("details"):
                generated = event["details"]["generated_tokens"]
    return first, generated


async def http_throughput(url: str, sids: list[str], requests: int, tokens: int) -> tuple[float, int]:
    """(seconds, generated tokens) of ``requests`` streamed answers sent at once."""
    limits = httpx.Limits(max_connections=requests + 4, max_keepalive_connections=requests + 4)
    async with httpx.AsyncClient(base_url=url, timeout=300, limits=limits) as client:
        work = jobs(sids, requests)
        started = time.perf_counter()
        results = await asyncio.gather(*(streamed_answer(client, sid, question, tokens) for sid, question in work))
        return time.perf_counter() - started, sum(generated for _, generated in results)


async def ttft_after_upload(url: str, sid: str, bodies: list[bytes], trials: int) -> tuple[list[float], list[float]]:
    """TTFT of a short answer on cached scene ``sid``: idle, and right after each of ``bodies`` is uploaded."""
    async with httpx.AsyncClient(base_url=url, timeout=300) as client:
        idle, after = [], []
        for trial in range(trials):
            idle.append((await streamed_answer(client, sid, QUESTIONS[trial % 2], 4))[0])
            await asyncio.sleep(0.5)
        for body in bodies:
            await upload(client, body)  # answered once registered; its prefill starts in the background
            after.append((await streamed_answer(client, sid, QUESTIONS[0], 4))[0])
            await asyncio.sleep(1.0)  # let the new scene's prefill finish before the next trial
        return idle, after


async def prepare_server(url: str, bodies: list[bytes]) -> list[str]:
    """Upload the cached scenes, fetch their occupancy and answer once on each (their prefixes and heads
    computed, the server warm)."""
    async with httpx.AsyncClient(base_url=url, timeout=300) as client:
        sids = [await upload(client, body) for body in bodies]
        for sid in sids:
            (await client.get(f"/v1/scenes/{sid}/occupancy")).raise_for_status()
            await streamed_answer(client, sid, QUESTIONS[0], 2)
        return sids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=32)
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--scenes", type=int, default=4, help="distinct cached scenes")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup-rounds", type=int, default=1, help="untimed rounds of every mode first (a fresh "
                        "engine's first round runs at about half its rate)")
    parser.add_argument("--ttft-trials", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the engine and of the server")
    parser.add_argument("--one-process", action="store_true", help="also a server with its engine in its own "
                        "process's thread (--no-engine-process), in the same rounds")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tune_allocator()  # as the server's engine core does

    world = [generate_scene(seed)[0] for seed in range(args.scenes)]
    bodies = [encode_scene(scene) for scene in world]
    fresh = [encode_scene(generate_scene(1000 + trial)[0]) for trial in range(args.ttft_trials)]
    model = load_default()
    scenes = {f"scene-{i}": scene for i, scene in enumerate(world)}
    params = SamplingParams(max_new_tokens=args.max_new_tokens, ignore_eos=True)
    work = jobs(list(scenes), args.requests)
    engines = {slots: asyncio.run(ready_engine(model, EngineConfig(max_running=slots), scenes, heads=True))
               for slots in (args.requests, 1)}
    servers = {slots: ServerProcess("--no-warmup", "--max-running", str(slots), threads=args.threads).wait_ready()
               for slots in (args.requests, 1)}
    if args.one_process:
        servers["one process"] = ServerProcess("--no-warmup", "--no-engine-process", "--max-running", str(args.requests),
                                               threads=args.threads).wait_ready()
    try:
        sids = {slots: asyncio.run(prepare_server(server.url, bodies)) for slots, server in servers.items()}
        rates: dict[str, list[float]] = defaultdict(list)
        for round_number in range(args.warmup_rounds + args.rounds):
            for slots in (args.requests, 1):
                seconds, tokens = asyncio.run(engine_throughput(engines[slots], work, params))
                assert tokens == args.requests * args.max_new_tokens, tokens
                if round_number >= args.warmup_rounds:
                    rates[f"engine {slots}"].append(tokens / seconds)
                seconds, tokens = asyncio.run(http_throughput(servers[slots].url, sids[slots], args.requests,
                                                              args.max_new_tokens))
                assert tokens == args.requests * args.max_new_tokens, tokens
                if round_number >= args.warmup_rounds:
                    rates[f"http {slots}"].append(tokens / seconds)
            if args.one_process:
                seconds, tokens = asyncio.run(http_throughput(servers["one process"].url, sids["one process"],
                                                              args.requests, args.max_new_tokens))
                if round_number >= args.warmup_rounds:
                    rates["http one process"].append(tokens / seconds)
        for engine in engines.values():
            asyncio.run(engine.drain())
        busy = servers[args.requests]
        idle, after = asyncio.run(ttft_after_upload(busy.url, sids[args.requests][0], fresh, args.ttft_trials))
    finally:
        for server in servers.values():
            server.stop()

    rate = {name: statistics.median(values) for name, values in rates.items()}
    n = args.requests
    idle_ms, after_ms = statistics.median(idle) * 1000, statistics.median(after) * 1000
    print(f"tiny preset, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {args.threads} torch "
          f"thread(s) in the engine and the server, torch {torch.__version__}; {args.scenes} cached scenes, greedy, "
          f"ignore_eos, max_new_tokens={args.max_new_tokens}; medians of {args.rounds} interleaved rounds after {args.warmup_rounds} untimed\n")
    print("| measure | value | baseline | ratio | target |")
    print("|---|---|---|---|---|")
    print(f"| tokens/s in-process, {n} concurrent | `max_running={n}`: {rate[f'engine {n}']:.0f} | "
          f"`max_running=1`: {rate['engine 1']:.0f} | {rate[f'engine {n}'] / rate['engine 1']:.1f}× | ≥ 8× |")
    print(f"| tokens/s through HTTP (SSE), {n} concurrent | `--max-running {n}`: {rate[f'http {n}']:.0f} | "
          f"`--max-running 1`: {rate['http 1']:.0f} | {rate[f'http {n}'] / rate['http 1']:.1f}× | ≥ 6× |")
    print(f"| HTTP vs in-process, {n} concurrent | HTTP: {rate[f'http {n}']:.0f} | in-process: "
          f"{rate[f'engine {n}']:.0f} | {rate[f'http {n}'] / rate[f'engine {n}']:.2f} | ≥ 0.9 |")
    if args.one_process:
        one = rate["http one process"]
        print(f"| the same, engine in the server's process (`--no-engine-process`) | HTTP: {one:.0f} | in-process: "
              f"{rate[f'engine {n}']:.0f} | {one / rate[f'engine {n}']:.2f} | |")
    print(f"| cached-scene TTFT via HTTP, ms (median of {args.ttft_trials}) | right after an upload: {after_ms:.0f} | "
          f"idle: {idle_ms:.0f} | {after_ms / idle_ms:.2f}× | ≤ 2× |")


if __name__ == "__main__":
    main()
