"""Measure what one replica needs: weights, memory per cached scene, per running answer, process RSS.

    .venv/bin/python bench/sizing.py                                   # tiny fp32 + qwen2.5-0.5b fp32/bf16
    .venv/bin/python bench/sizing.py --runs tiny:float32 --json sizing.json

Each run (a preset and a dtype) goes in its own process so its RSS is its own. The tiny preset is the
embedded default model; other presets are built from their config with random weights (the sizes do
not depend on the values) and the tiny tokenizer, since no Qwen2.5 checkpoint is on this machine —
a real Qwen2.5 tokenizer splits the system prompt differently, so its prefix length (and the KV bytes,
which scale with it) differs somewhat; the table gives the bytes per prefix token to rescale.

A scene from the synthetic world (six small camera JPEGs + multi-sweep LiDAR, a 2.4 MB upload) goes
through the real engine — upload preprocessing, prefill, dense heads, trajectory — and the bytes are
read from its scene-cache entry, i.e. exactly what the cache bound counts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import time

DEFAULT_RUNS = ("tiny:float32", "qwen2.5-0.5b:float32", "qwen2.5-0.5b:bfloat16")
MIB = 1 << 20


def rss_mib() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MiB, from /proc."""
    fields = {}
    with open("/proc/self/status") as status:
        for line in status:
            key, _, value = line.partition(":")
            fields[key] = value.strip()
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def build(preset: str, dtype_name: str):
    import torch

    from drivepi.model import load_default
    from drivepi.model.checkpoint import DEFAULT_DIR, build_model
    from drivepi.model.config import DrivePIConfig
    from drivepi.model.tokenizer import load_tokenizer

    dtype = getattr(torch, dtype_name)
    if preset == "tiny":
        return load_default("cpu", dtype)
    return build_model(DrivePIConfig.from_preset(preset), load_tokenizer(DEFAULT_DIR)).to("cpu", dtype)


async def measure_scene(model, seed: int) -> dict:
    from drivepi.clients.wire import encode_scene, scene_id
    from drivepi.model.drivepi import head_maps_nbytes
    from drivepi.model.world import generate_scene
    from drivepi.service.engine import Engine, EngineConfig

    scene, _ = generate_scene(seed)
    body = encode_scene(scene)
    sid = scene_id(body)
    engine = Engine(model, EngineConfig(cache_bytes=1 << 40))
    engine.start()
    try:
        started = time.perf_counter()
        await asyncio.to_thread(engine.add_scene, sid, scene)
        preprocess_s = time.perf_counter() - started
        entry = engine.cache.get(sid, count=False)
        uploaded = entry.nbytes  # what the cache holds before the prefill
        started = time.perf_counter()
        prefix = await engine.prefix(sid)
        prefill_s = time.perf_counter() - started
        started = time.perf_counter()
        await engine.occupancy(sid)
        await engine.trajectory(sid, seed=0)
        heads_s = time.perf_counter() - started
        entry = engine.cache.get(sid, count=False)
    finally:
        engine.stop()
    def size(tensors) -> int:
        return sum(t.numel() * t.element_size() for t in tensors if t is not None)

    kv = size((*prefix.keys, *prefix.values))
    heads = sum(a.nbytes for a in (entry.occupancy, entry.flow) if a is not None)
    return {
        "scene_body_bytes": len(body),
        "lidar_points": 0 if scene.lidar_points is None else int(len(scene.lidar_points)),
        "cameras": len(scene.cameras),
        "prefix_tokens": prefix.length,
        "entry_bytes": entry.nbytes,
        "uploaded_entry_bytes": uploaded,
        "prefix_bytes": prefix.nbytes,
        "kv_bytes": kv,
        "kv_bytes_per_token": kv // prefix.length,
        "vision_hidden_bytes": size((prefix.vision_hidden,)),
        "bev_bytes": size((prefix.bev,)),
        "lidar_image_bytes": size(prefix.lidar_images.values()),
        "head_map_bytes": 0 if prefix.heads is None else head_maps_nbytes(prefix.heads),
        "heads_bytes": heads,
        "preprocess_s": round(preprocess_s, 3),
        "prefill_s": round(prefill_s, 3),
        "heads_s": round(heads_s, 3),
    }


def one_run(spec: str, seed: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    preset, dtype_name = spec.split(":")
    _, base_peak = rss_mib()
    started = time.perf_counter()
    model = build(preset, dtype_name)
    build_s = time.perf_counter() - started
    loaded_rss, _ = rss_mib()
    # Tied embeddings share one storage: count each storage once.
    storages = {}
    for tensor in [*model.parameters(), *model.buffers()]:
        storages[tensor.untyped_storage().data_ptr()] = tensor.untyped_storage().nbytes()
    result = {
        "run": spec, "preset": preset, "dtype": dtype_name,
        "parameters": sum(p.numel() for p in model.parameters()),
        "weights_bytes": sum(storages.values()),
        "build_s": round(build_s, 2),
        "rss_loaded_mib": round(loaded_rss),
        **asyncio.run(measure_scene(model, seed)),
    }
    result["rss_peak_mib"] = round(rss_mib()[1])
    return result


def table(results: list[dict]) -> str:
    rows = [
        ("parameters", lambda r: f"{r['parameters'] / 1e6:.1f} M"),
        ("weights", lambda r: f"{r['weights_bytes'] / MIB:.0f} MiB"),
        ("process RSS, model loaded", lambda r: f"{r['rss_loaded_mib']} MiB"),
        ("process RSS, peak (after one scene)", lambda r: f"{r['rss_peak_mib']} MiB"),
        ("prefix tokens", lambda r: str(r["prefix_tokens"])),
        ("**cached scene, all of it**", lambda r: f"**{r['entry_bytes'] / MIB:.2f} MiB**"),
        ("… preprocessed scene (at upload)", lambda r: f"{r['uploaded_entry_bytes'] / MIB:.2f} MiB"),
        ("… prefix KV", lambda r: f"{r['kv_bytes'] / MIB:.2f} MiB"),
        ("… vision hidden states + ego", lambda r: f"{(r['prefix_bytes'] - r['kv_bytes'] - r['bev_bytes'] - r['lidar_image_bytes'] - r['head_map_bytes']) / MIB:.2f} MiB"),
        ("… F_bev for the heads (use_bev_skip)", lambda r: f"{r['bev_bytes'] / MIB:.2f} MiB"),
        ("… LiDAR images for the heads' branches", lambda r: f"{r['lidar_image_bytes'] / MIB:.2f} MiB"),
        ("… head maps, kept once asked (F_out, neck, LiDAR branches)", lambda r: f"{r['head_map_bytes'] / MIB:.2f} MiB"),
        ("… occupancy + flow", lambda r: f"{r['heads_bytes'] / MIB:.2f} MiB"),
        ("KV per token (per running answer: prefix copy + its tokens)", lambda r: f"{r['kv_bytes_per_token'] / 1024:.1f} KiB"),
        ("upload preprocessing", lambda r: f"{r['preprocess_s']:.2f} s"),
        ("prefill (1 scene)", lambda r: f"{r['prefill_s']:.2f} s"),
        ("dense heads + trajectory", lambda r: f"{r['heads_s']:.2f} s"),
    ]
    lines = ["| | " + " | ".join(f"{r['preset']} {r['dtype']}" for r in results) + " |",
             "|---|" + "---|" * len(results)]
    lines += [f"| {name} | " + " | ".join(cell(r) for r in results) + " |" for name, cell in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS), help="preset:dtype, e.g. tiny:float32")
    parser.add_argument("--seed", type=int, default=3, help="synthetic world scene")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--json", help="also write the results here")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a child process: one run, JSON on stdout
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_run(args.one, args.seed, args.threads)))
        return
    results = []
    for spec in args.runs:
        child = subprocess.run([sys.executable, __file__, "--one", spec, "--seed", str(args.seed),
                                "--threads", str(args.threads)], capture_output=True, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        if child.returncode != 0:
            sys.exit(f"{spec} failed:\n{child.stderr[-3000:]}")
        results.append(json.loads(child.stdout.strip().splitlines()[-1]))
        print(f"{spec}: done", file=sys.stderr)
    import torch

    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s), "
          f"synthetic world scene seed {args.seed}\n")
    print(table(results))
    if args.json:
        with open(args.json, "w") as out:
            json.dump(results, out, indent=2)


if __name__ == "__main__":
    main()
