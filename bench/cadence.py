"""Benchmark: does decode keep its cadence while scenes are prefilled and planned beside it?

    .venv/bin/python bench/cadence.py --streams 8 --tokens 64 --uploads 4 --rounds 3 [--ask question]

In process, tiny preset. Each round streams ``--streams`` answers on cached scenes (fixed length,
``ignore_eos``) and records every inter-token gap, once on an otherwise idle engine and once while
``--uploads`` new scenes are uploaded and their trajectories asked (``--ask question``: a status question
about each, which joins the running streams on the decode lane), for an engine with the background
lane (prefill and heads on their own thread) and one without; rounds interleave the engines so load
from elsewhere hits both alike. Prints median and p99 ITL per engine and condition, the ratios, and the median
time from an upload to its answer.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np
import torch

from drivepi.model import load_default
from drivepi.model.generation import SamplingParams
from drivepi.model.prompts import STATUS_QUESTION, format_position
from drivepi.model.world import generate_scene
from drivepi.service.engine import Engine, EngineConfig

QUESTION = "Predict the future 6-frame trajectory of the ego car in the last."
FRESH_QUESTION = STATUS_QUESTION.format(pos=format_position(100, 100, 8))


async def gaps(engine: Engine, scene_ids: list[str], tokens: int, uploads: list[tuple[str, object]],
               ask: str = "trajectory") -> tuple[list[float], list[float]]:
    """Inter-token gaps (s) of the streams, with the uploads (if any) started as the streams run, and each
    upload's time (s) to its answer."""
    params = SamplingParams(max_new_tokens=tokens, ignore_eos=True)
    seen: list[float] = []
    answered: list[float] = []

    async def stream(scene_id: str) -> None:
        last = None
        async for _ in await engine.generate(scene_id, QUESTION, params):
            now = time.perf_counter()
            if last is not None:
                seen.append(now - last)
            last = now

    async def upload(scene_id: str, scene) -> None:
        await asyncio.sleep(0.05)
        start = time.perf_counter()
        await asyncio.to_thread(engine.add_scene, scene_id, scene)
        if ask == "question":
            await engine.answer(scene_id, FRESH_QUESTION, SamplingParams(max_new_tokens=2))
        else:
            await engine.trajectory(scene_id)
        answered.append(time.perf_counter() - start)

    await asyncio.gather(*(stream(s) for s in scene_ids), *(upload(s, scene) for s, scene in uploads))
    return seen, answered


async def main(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    model = load_default()
    cached = {f"cached-{i}": generate_scene(i)[0] for i in range(args.streams)}
    engines = {"background lane": Engine(model, EngineConfig()),
               "one worker": Engine(model, EngineConfig(background_lane=False))}
    fresh = [generate_scene(100 + i)[0] for i in range(args.uploads * args.rounds * len(engines))]
    for engine in engines.values():
        engine.start()
        for scene_id, scene in cached.items():
            engine.add_scene(scene_id, scene)
        await asyncio.gather(*(engine.prefix(s) for s in cached))
        await gaps(engine, list(cached)[:1], 4, [])  # warm-up
    samples: dict[tuple[str, str], list[float]] = {}
    uploaded = 0
    for round_index in range(args.rounds):
        for name, engine in engines.items():
            samples.setdefault((name, "idle"), []).extend((await gaps(engine, list(cached), args.tokens, []))[0])
            batch = [(f"fresh-{round_index}-{i}", fresh[uploaded + i]) for i in range(args.uploads)]
            uploaded += args.uploads
            busy, answered = await gaps(engine, list(cached), args.tokens, batch, args.ask)
            samples.setdefault((name, "uploads"), []).extend(busy)
            samples.setdefault((name, "answered"), []).extend(answered)
    for engine in engines.values():
        await engine.drain()
    print(f"tiny preset, {args.streams} streams × {args.tokens} tokens, {args.uploads} uploads + {args.ask}s per "
          f"round, {args.rounds} rounds, {args.threads} torch thread(s)\n")
    print("| engine | ITL median, idle | p99, idle | median, uploads | p99, uploads | p99 uploads / idle "
          "| upload to answer, median |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in engines:
        idle, busy, answered = (np.array(samples[name, c]) * 1000 for c in ("idle", "uploads", "answered"))
        print(f"| {name} | {np.median(idle):.1f} ms | {np.percentile(idle, 99):.1f} ms | {np.median(busy):.1f} ms | "
              f"{np.percentile(busy, 99):.1f} ms | {np.percentile(busy, 99) / np.percentile(idle, 99):.2f}× "
              f"| {np.median(answered):.0f} ms |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--streams", type=int, default=8)
    parser.add_argument("--tokens", type=int, default=64)
    parser.add_argument("--uploads", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--ask", choices=("trajectory", "question"), default="trajectory",
                        help="what each upload asks: its plan (background lane) or a status question (decode lane)")
    asyncio.run(main(parser.parse_args()))
