"""Time the model's three kinds of work per preset: prefill (encode), heads, and one decode step.

    .venv/bin/python bench/model.py                          # tiny and qwen2.5-0.5b on the CPU
    .venv/bin/python bench/model.py --threads 1 --presets qwen2.5-3b --iters 1
    .venv/bin/python bench/model.py --presets tiny qwen2.5-0.5b qwen2.5-3b --device cuda --dtype bfloat16

Every preset but ``tiny`` (the embedded default) is a seeded random init at its real size, with the tiny
tokenizer attached (timings do not depend on the weights or on which tokens exist). One scene from the
synthetic world (six cameras, multi-sweep LiDAR) is timed at batch 1:

- preprocess: JPEG decode + resize and point cropping (CPU, not on the model's device);
- prefill: ``DrivePI.encode`` — BEV encoder, projector and the LLM over [system][<|vision|>×N];
- heads: occupancy and flow (``dense_heads``) plus one trajectory sample (``plan``);
- decode step: one token through the LLM after the question, over a ~520-token KV cache.

Prints a markdown table (milliseconds, median of ``--iters`` runs after one warm-up). A preset whose
first prefill alone would take longer than ``--max-seconds`` is reported as not measured.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from drivepi.model import DrivePI, DrivePIConfig, load_default
from drivepi.model.checkpoint import DEFAULT_DIR, build_model
from drivepi.model.drivepi import PrefixState
from drivepi.model.preprocess import preprocess
from drivepi.model.tokenizer import load_tokenizer
from drivepi.model.world import generate_scene

QUESTION = "What is the safe action of the ego car?"


@dataclass
class Row:
    preset: str
    llm_params: int
    prefix_tokens: int
    build_s: float
    preprocess_ms: float | None = None
    prefill_ms: float | None = None
    heads_ms: float | None = None
    decode_ms: float | None = None
    iters: int = 0
    note: str = ""


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux); a large number where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 1 << 50


def timed(device: torch.device, fn: Callable[..., Any], *args: Any) -> tuple[float, Any]:
    """(seconds, result) of one call, with the device synchronised on both sides."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    result = fn(*args)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start, result


def heads(model: DrivePI, prefix: PrefixState) -> None:
    model.dense_heads(prefix)
    model.plan(prefix, 1, seed=0)


def build(preset: str, device: torch.device, dtype: torch.dtype) -> DrivePI:
    if preset == "tiny":
        return load_default(device, dtype)
    return build_model(DrivePIConfig.from_preset(preset), load_tokenizer(DEFAULT_DIR)).to(device, dtype)


def bench_preset(preset: str, device: torch.device, dtype: torch.dtype, iters: int, max_seconds: float) -> Row:
    config = DrivePIConfig.from_preset(preset)
    with torch.device("meta"):
        skeleton = DrivePI(config)
    llm_params = sum(p.numel() for p in skeleton.llm.parameters())
    needed = sum(p.numel() for p in skeleton.parameters()) * dtype.itemsize * 1.3  # weights + working memory
    if device.type == "cpu" and needed > available_memory_bytes():
        return Row(preset, llm_params, 0, 0.0, note=f"not measured: needs ~{needed / 2**30:.0f} GiB, not available")

    start = time.perf_counter()
    model = build(preset, device, dtype)
    build_s = time.perf_counter() - start
    row = Row(preset, llm_params, model.layout.prefix_ids.numel(), build_s)
    scene, _ = generate_scene(0)
    question = model.layout.question_ids(QUESTION)
    token = torch.tensor([[question[-1]]], device=device)

    samples: dict[str, list[float]] = {"preprocess": [], "prefill": [], "heads": [], "decode": []}
    with torch.inference_mode():
        for i in range(iters + 1):  # the first round is a warm-up
            t_pre, batch = timed(device, preprocess, [scene], model.config)
            t_prefill, prefix = timed(device, model.encode, batch)
            if i == 0 and t_prefill > max_seconds:
                row.note = f"not measured: one prefill took {t_prefill:.0f} s (> {max_seconds:.0f} s)"
                break
            t_heads, _ = timed(device, heads, model, prefix)
            cache = prefix.cache()
            model.start_answer(prefix, question, cache)
            t_decode, _ = timed(device, model.decode_tokens, token, cache)
            if i > 0:
                for name, value in zip(samples, (t_pre, t_prefill, t_heads, t_decode)):
                    samples[name].append(value * 1000)
    if samples["prefill"]:
        row.preprocess_ms, row.prefill_ms, row.heads_ms, row.decode_ms = (
            statistics.median(samples[name]) for name in samples
        )
        row.iters = len(samples["prefill"])
    del model
    gc.collect()
    return row


def markdown(rows: list[Row], device: str, dtype: str, threads: int) -> str:
    def ms(value: float | None) -> str:
        return "—" if value is None else f"{value:,.0f}" if value >= 100 else f"{value:.1f}"

    lines = [
        f"device: {device}, {dtype}, {threads} torch threads; batch 1; ms, median of the timed runs",
        "",
        "| preset | LLM params | prefix tokens | preprocess | prefill | heads | decode step | runs | note |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        params = f"{r.llm_params / 1e9:.2f}B" if r.llm_params >= 1e9 else f"{r.llm_params / 1e6:.1f}M"
        lines.append(
            f"| {r.preset} | {params} | {r.prefix_tokens or '—'} | {ms(r.preprocess_ms)} | {ms(r.prefill_ms)} | "
            f"{ms(r.heads_ms)} | {ms(r.decode_ms)} | {r.iters} | {r.note} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "qwen2.5-0.5b"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--iters", type=int, default=None, help="timed runs per preset (default: 5 tiny, 2 others)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--max-seconds", type=float, default=120.0, help="skip a preset whose warm-up prefill is slower")
    args = parser.parse_args()

    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rows = []
    for preset in args.presets:
        iters = args.iters if args.iters is not None else (5 if preset == "tiny" else 2)
        row = bench_preset(preset, device, dtype, iters, args.max_seconds)
        rows.append(row)
        print(f"{preset}: built in {row.build_s:.1f} s {row.note}", flush=True)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print()
    print(markdown(rows, name, args.dtype, torch.get_num_threads()))


if __name__ == "__main__":
    main()
