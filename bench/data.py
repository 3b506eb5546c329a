"""Benchmark: training data throughput (scenes/s), generated on the fly against read from shards.

    .venv/bin/python bench/data.py --scenes 64 --count 48 --workers 0 1 2

Writes a shard dataset of ``--scenes`` training scenes (or reuses ``--dir``), then, for each worker
count, times how fast a training loader delivers ``--count`` scenes from the world generator and from
the shards, in one run, interleaved, so the ratio holds on a noisy machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile

from drivepi.model.checkpoint import DEFAULT_DIR
from drivepi.model.config import DrivePIConfig
from drivepi.model.dataset import ShardStream, WorldStream, scenes_per_second, write_shards
from drivepi.model.world import QAConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=64, help="scenes in the dataset")
    parser.add_argument("--count", type=int, default=48, help="scenes timed per measurement")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--dir", default=None, help="dataset directory (default: a temporary one)")
    args = parser.parse_args()
    config = DrivePIConfig.from_pretrained(DEFAULT_DIR)
    directory = args.dir or tempfile.mkdtemp(prefix="drivepi-shards-")
    write_shards(config, directory, args.scenes, seed=0, workers=max(args.workers))
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; {args.count} scenes per measurement\n")
    print("| loader workers | on the fly (scenes/s) | shards (scenes/s) | ratio |")
    print("|---:|---:|---:|---:|")
    for workers in args.workers:
        fly = scenes_per_second(WorldStream(config, 0, 0, QAConfig()), args.count, workers)
        disk = scenes_per_second(ShardStream(directory, 0), args.count, workers)
        print(f"| {workers} | {fly:.2f} | {disk:.1f} | {disk / fly:.0f}× |")


if __name__ == "__main__":
    main()
