"""Benchmark the serving engine on one machine, in one run, and print a markdown table of ratios.

    .venv/bin/python bench/engine.py                         # tiny preset on the CPU, as in docs/engine.md
    .venv/bin/python bench/engine.py --requests 64 --max-new-tokens 16 --threads 1

Measured, each against its baseline on the same model and scenes (synthetic world: six cameras and
multi-sweep LiDAR each), with the scene prefixes already cached unless said otherwise:

- QA throughput (generated tokens/s) with ``--requests`` concurrent greedy questions of
  ``--max-new-tokens`` tokens (no stop strings): continuous batching (``max_running`` = requests) vs
  the same engine with one decode slot (``EngineConfig(max_running=1)``), vs the reference
  ``DrivePI.generate`` one request at a time (copies the cached prefix KV, like the engine), and vs
  ``transformers`` ``generate()`` one request at a time on a ``Qwen2ForCausalLM`` holding the same
  LLM weights, fed ``inputs_embeds`` = prefix (system + vision) + question embeddings, so it
  recomputes the 520-token LLM prefix per request as plain transformers would (the vision encoder
  is not rerun: its output is computed once per scene and excluded).
- Time to first token of a question on a scene whose prefix is cached vs on a freshly uploaded
  scene (the prefill runs first), median of ``--ttft-trials``, measured by the caller from
  ``generate()`` to the first streamed token.
- Dense heads (occupancy + flow) scenes/s for ``--heads-scenes`` concurrent requests on cached
  prefixes: ``max_batch_size=8`` vs ``max_batch_size=1``.

The throughput and heads runs repeat ``--rounds`` times, the modes interleaved within each round so a
burst of load from a neighbour on a shared machine hits them alike; the table gives medians.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import statistics
import time
from collections import defaultdict

import torch
from stock_generate import continue_prefix, question_embeddings, transformers_llm
from transformers import Qwen2ForCausalLM

from drivepi.clients.wire import Scene
from drivepi.model import DrivePI, load_default
from drivepi.model.drivepi import PrefixState
from drivepi.model.generation import SamplingParams
from drivepi.model.grounding import WRITTEN
from drivepi.model.preprocess import preprocess
from drivepi.model.world import generate_scene
from drivepi.service.engine import Engine, EngineConfig

QUESTIONS = (
    "What is the safe action of the ego car?",
    "Is the position <OCC>(83, 99, 5)</OCC> occupied?",
    "Describe the driving scene.",
    "Predict the future 6-frame trajectory of the ego car in the last.",
)


def jobs(scene_ids: list[str], count: int) -> list[tuple[str, str]]:
    """``count`` (scene, question) pairs cycling over scenes and questions."""
    return [(scene_ids[i % len(scene_ids)], QUESTIONS[(i // len(scene_ids) + i) % len(QUESTIONS)]) for i in range(count)]


async def ready_engine(model: DrivePI, config: EngineConfig, scenes: dict[str, Scene], heads: bool = False) -> Engine:
    """A started engine holding ``scenes`` with their prefixes computed (and, with ``heads``, their occupancy,
    which a caption's surroundings read), after one warm-up answer."""
    engine = Engine(model, config)
    engine.start()
    for scene_id, scene in scenes.items():
        engine.add_scene(scene_id, scene)
    await asyncio.gather(*(engine.prefix(scene_id) for scene_id in scenes))
    if heads:
        await asyncio.gather(*(engine.occupancy(scene_id) for scene_id in scenes))
    await engine.answer(next(iter(scenes)), QUESTIONS[0], SamplingParams(max_new_tokens=4))
    return engine


async def engine_throughput(engine: Engine, work: list[tuple[str, str]], params: SamplingParams) -> tuple[float, int]:
    """(seconds, generated tokens) for ``work`` submitted all at once."""
    started = time.perf_counter()
    results = await asyncio.gather(*(engine.answer(scene_id, question, params) for scene_id, question in work))
    return time.perf_counter() - started, sum(result.generated_tokens for result in results)


def reference_throughput(model: DrivePI, prefixes: dict, work: list[tuple[str, str]],
                         params: SamplingParams) -> tuple[float, int, dict]:
    """Sequential ``DrivePI.generate`` from cached prefixes; also returns the answers' tokens."""
    model.generate(prefixes[work[0][0]], work[0][1], SamplingParams(max_new_tokens=4))  # warm-up
    tokens, answers = 0, {}
    started = time.perf_counter()
    for scene_id, question in work:
        result = model.generate(prefixes[scene_id], question, params)
        tokens += result.generated_tokens
        answers[scene_id, question] = result.token_ids
    return time.perf_counter() - started, tokens, answers


@torch.inference_mode()
def transformers_throughput(model: DrivePI, llm: Qwen2ForCausalLM, prefixes: dict[str, PrefixState],
                            work: list[tuple[str, str]], max_new_tokens: int, reference: dict) -> tuple[float, int, int]:
    """Sequential ``generate()`` continuing each scene's cached prefix with the grounded question embeddings:
    (seconds, tokens, answers equal to the reference up to where the heads write their numbers)."""
    def run(scene_id: str, question: str, new_tokens: int) -> list[int]:
        prefix = prefixes[scene_id]
        embeds = question_embeddings(model, prefix, question)
        embeds = torch.cat([embeds.new_zeros(1, prefix.length, embeds.shape[2]), embeds], dim=1)  # placeholders
        mask = torch.ones(1, embeds.shape[1], dtype=torch.long, device=model.device)
        return continue_prefix(model, llm, embeds, prefix.cache(), mask, new_tokens)[0].tolist()

    run(*work[0], 4)  # warm-up
    tokens = same = 0
    started = time.perf_counter()
    for scene_id, question in work:
        ids = run(scene_id, question, max_new_tokens)
        tokens += len(ids)
        expected = reference[scene_id, question]
        written = len(expected)  # transformers writes no head numbers: compare up to the writer's cue
        text = model.tokenizer.decode(expected)
        for cue, _ in WRITTEN:
            if cue in text:
                found = next(n for n in range(len(expected) + 1) if cue in model.tokenizer.decode(expected[:n]))
                written = min(written, found)
        same += ids[:written] == expected[:written]
    return time.perf_counter() - started, tokens, same


async def ttft(model: DrivePI, scenes: list[Scene], trials: int) -> tuple[float, float]:
    """Median time to first token (s): (question on a cached scene, question on a fresh scene)."""
    engine = Engine(model, EngineConfig())
    engine.start()
    params = SamplingParams(max_new_tokens=4)

    async def first_token(scene_id: str, question: str) -> float:
        started = time.perf_counter()
        elapsed = None
        async for _event in await engine.generate(scene_id, question, params):
            elapsed = elapsed or time.perf_counter() - started  # read to the end, so the next trial starts idle
        return elapsed

    try:
        engine.add_scene("warm-up", scenes[0])
        await first_token("warm-up", QUESTIONS[0])
        fresh, cached = [], []
        for trial in range(trials):
            scene_id = f"ttft-{trial}"
            engine.add_scene(scene_id, scenes[trial % len(scenes)])  # upload (preprocessing) is not timed
            fresh.append(await first_token(scene_id, QUESTIONS[0]))
            cached.append(await first_token(scene_id, QUESTIONS[1]))
        return statistics.median(cached), statistics.median(fresh)
    finally:
        await engine.drain()


async def heads_throughput(engine: Engine, scene_ids: list[str]) -> float:
    """Dense heads scenes/s for concurrent occupancy requests on cached prefixes (cached results cleared)."""
    for scene_id in scene_ids:
        entry = engine.entry(scene_id)
        entry.occupancy = entry.flow = None
    started = time.perf_counter()
    await asyncio.gather(*(engine.occupancy(scene_id) for scene_id in scene_ids))
    return len(scene_ids) / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=32)
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--scenes", type=int, default=4, help="distinct synthetic scenes")
    parser.add_argument("--ttft-trials", type=int, default=5)
    parser.add_argument("--heads-scenes", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved repetitions of the throughput runs")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    model = load_default()
    world = [generate_scene(seed)[0] for seed in range(args.scenes)]
    scenes = {f"scene-{i}": scene for i, scene in enumerate(world)}
    with torch.inference_mode():
        batches = {scene_id: preprocess([scene], model.config) for scene_id, scene in scenes.items()}
        prefixes = {scene_id: model.encode(batch) for scene_id, batch in batches.items()}
    work = jobs(list(scenes), args.requests)
    # Fixed answer lengths (as vLLM's ignore_eos): the trained model ends most answers within a few tokens.
    params = SamplingParams(max_new_tokens=args.max_new_tokens, ignore_eos=True)
    llm = transformers_llm(model)
    heads_scenes = {f"heads-{i}": world[i % len(world)] for i in range(args.heads_scenes)}
    engines = {
        "batched": asyncio.run(ready_engine(model, EngineConfig(max_running=args.requests), scenes)),
        "single": asyncio.run(ready_engine(model, EngineConfig(max_running=1), scenes)),
        "heads 8": asyncio.run(ready_engine(model, EngineConfig(max_batch_size=8), heads_scenes)),
        "heads 1": asyncio.run(ready_engine(model, EngineConfig(max_batch_size=1), heads_scenes)),
    }
    for name in ("heads 8", "heads 1"):  # warm the heads up once
        asyncio.run(engines[name].occupancy(next(iter(heads_scenes))))

    # Rounds interleave the modes, so a burst of load from a neighbour hits them all alike.
    rates: dict[str, list[float]] = defaultdict(list)
    tokens: dict[str, int] = {}
    hf_same = 0
    for _ in range(args.rounds):
        for name in ("batched", "single"):
            seconds, tokens[name] = asyncio.run(engine_throughput(engines[name], work, params))
            rates[name].append(tokens[name] / seconds)
        seconds, tokens["reference"], reference = reference_throughput(model, prefixes, work, params)
        rates["reference"].append(tokens["reference"] / seconds)
        seconds, tokens["transformers"], hf_same = transformers_throughput(model, llm, prefixes, work,
                                                                           args.max_new_tokens, reference)
        rates["transformers"].append(tokens["transformers"] / seconds)
        for name in ("heads 8", "heads 1"):
            rates[name].append(asyncio.run(heads_throughput(engines[name], list(heads_scenes))))
    for engine in engines.values():
        asyncio.run(engine.drain())
    cached_ttft, fresh_ttft = asyncio.run(ttft(model, world, args.ttft_trials))

    rate = {name: statistics.median(values) for name, values in rates.items()}
    batched = rate["batched"]
    rows = [
        (f"QA tokens/s, {args.requests} concurrent", f"continuous batching: {batched:.0f}",
         f"`max_running=1`: {rate['single']:.0f}", batched / rate["single"], "≥ 4×"),
        ("", "", f"sequential `DrivePI.generate`: {rate['reference']:.0f}", batched / rate["reference"], ""),
        ("", "", f"sequential transformers `generate()`: {rate['transformers']:.0f}",
         batched / rate["transformers"], "≥ 3×"),
        ("TTFT, ms (median)", f"cached scene: {cached_ttft * 1000:.0f}", f"fresh scene: {fresh_ttft * 1000:.0f}",
         fresh_ttft / cached_ttft, "≥ 5×"),
        (f"dense heads, scenes/s ({args.heads_scenes} concurrent)", f"`max_batch_size=8`: {rate['heads 8']:.2f}",
         f"`max_batch_size=1`: {rate['heads 1']:.2f}", rate["heads 8"] / rate["heads 1"], ""),
    ]
    print(f"tiny preset, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}; {args.scenes} synthetic scenes, "
          f"greedy, max_new_tokens={args.max_new_tokens}, no stop strings\n")
    print("| measure | engine | baseline | ratio | target |")
    print("|---|---|---|---|---|")
    for measure, engine, baseline, ratio, target in rows:
        print(f"| {measure} | {engine} | {baseline} | {ratio:.1f}× | {target} |")
    print(f"\nmedians of {args.rounds} interleaved rounds (TTFT: of {args.ttft_trials} trials); tokens per round: "
          + ", ".join(f"{name} {count}" for name, count in tokens.items())
          + f"; transformers greedy answers equal to the reference: {hf_same}/{len(work)}")


if __name__ == "__main__":
    main()
