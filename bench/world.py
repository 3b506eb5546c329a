"""Benchmark: synthetic scene generation time at default settings, end to end and per stage.

    .venv/bin/python bench/world.py --n 20

Prints one line per stage (median and 90th percentile over the scenes, milliseconds) and the mean
number of LiDAR points and JPEG bytes. Target: under 0.5 s per scene on a 2-core CPU. The CPU-time
column is what the process itself used: on a shared machine it stays put while wall time grows with
the other jobs' load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from drivepi.clients.wire import encode_scene
from drivepi.model.world import WorldConfig, generate_scene
from drivepi.model.world.builder import build_world
from drivepi.model.world.cameras import render_cameras
from drivepi.model.world.groundtruth import build_ground_truth
from drivepi.model.world.lidar import cast_lidar


def _timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, time.perf_counter() - start


def _cpu_timed(function, *args):
    start = time.process_time()
    result = function(*args)
    return result, time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20, help="scenes to time")
    parser.add_argument("--seed", type=int, default=1000, help="first seed")
    args = parser.parse_args()
    config = WorldConfig()
    generate_scene(args.seed - 1, config)  # warm caches (camera rig) and imports

    stages: dict[str, list[float]] = {name: [] for name in ("world", "lidar", "cameras", "ground_truth", "total")}
    points, jpeg_bytes, cpu = [], [], []
    for seed in range(args.seed, args.seed + args.n):
        rng = np.random.default_rng(seed)
        world, t_world = _timed(build_world, rng, config)
        scan, t_lidar = _timed(cast_lidar, world, config.lidar, np.random.default_rng([seed, 1]))
        cameras, t_cameras = _timed(render_cameras, world, config.cameras)
        _, t_truth = _timed(build_ground_truth, world, "bench", seed, scan.origins)
        (scene, _), t_total = _timed(generate_scene, seed, config)
        _, cpu_total = _cpu_timed(generate_scene, seed, config)
        for name, value in zip(stages, (t_world, t_lidar, t_cameras, t_truth, t_total)):
            stages[name].append(value)
        cpu.append(cpu_total)
        points.append(len(scene.lidar_points))
        jpeg_bytes.append(sum(len(camera.image) for camera in scene.cameras))
        assert len(encode_scene(scene)) > 0

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"generate_scene at default settings, {args.n} scenes, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {load:.1f}")
    for name, values in stages.items():
        ms = np.array(values) * 1000
        print(f"  {name:<13} median {np.median(ms):7.1f} ms   p90 {np.percentile(ms, 90):7.1f} ms")
    summary = {
        "scenes": args.n,
        "median_s": round(float(np.median(stages["total"])), 4),
        "p90_s": round(float(np.percentile(stages["total"], 90)), 4),
        "median_cpu_s": round(float(np.median(cpu)), 4),
        "mean_points": int(np.mean(points)),
        "mean_jpeg_bytes": int(np.mean(jpeg_bytes)),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
