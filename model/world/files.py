"""World directories on disk, and the ``drivepi world`` command that writes them.

A directory holds, per scene, ``scene_XXXXX.msgpack`` (``drivepi.scene/1``, ready to POST) and
``scene_XXXXX.npz`` (ground truth, plain arrays, loaded with ``allow_pickle=False``), optionally
``scene_XXXXX_bev.png`` and ``scene_XXXXX_cameras.png``; then ``qa.jsonl`` (every scene's QA) and
``world.json`` (seed, config, and each scene's content id, the SHA-256 the service gives it).

Example::

    write_world("out/world", n=10, seed=0, png=True)
    world = load_world("out/world")
    world.scenes[0], world.truths[0], world.qa[:3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from drivepi.clients.wire import Scene, decode_scene, encode_scene, scene_id
from drivepi.model.world.config import CameraConfig, LidarConfig, WorldConfig
from drivepi.model.world.dataengine import QAConfig, generate_qa
from drivepi.model.world.generate import generate_scene
from drivepi.model.world.groundtruth import GroundTruth, load_ground_truth, save_ground_truth
from drivepi.model.world.render import bev_image, contact_sheet, save_png

WORLD_FORMAT = "drivepi.world/1"
MANIFEST = "world.json"
QA_FILE = "qa.jsonl"


def scene_seed(seed: int, index: int) -> int:
    """The generator seed of scene ``index`` of a world: independent streams, stable whatever ``n``."""
    return int(np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(1, np.uint64)[0])


def scene_name(index: int) -> str:
    return f"scene_{index:05d}"


def _progress(total: int):
    """A tqdm bar when tqdm is installed, else a counter line on stderr."""
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="scene", desc="world", file=sys.stderr)
        return bar.update, bar.close
    except ImportError:
        done = [0]

        def update(step: int = 1) -> None:
            done[0] += step
            print(f"\rworld: {done[0]}/{total} scenes", end="", file=sys.stderr, flush=True)

        return update, lambda: print(file=sys.stderr)


def write_world(
    out_dir: str | Path,
    n: int,
    seed: int = 0,
    config: WorldConfig = WorldConfig(),
    png: bool = False,
    qa_config: QAConfig = QAConfig(),
    progress: bool = True,
) -> Path:
    """Generate ``n`` scenes with their ground truth and QA into ``out_dir``; returns the directory."""
    if n < 0:
        raise ValueError(f"n must be ≥ 0, got {n}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    update, close = _progress(n) if progress else (lambda step=1: None, lambda: None)
    names, ids = [], []
    with open(out / QA_FILE, "w", encoding="utf-8") as qa_file:
        for index in range(n):
            name, seed_i = scene_name(index), scene_seed(seed, index)
            scene, truth = generate_scene(seed_i, config, name=name)
            body = encode_scene(scene)
            (out / f"{name}.msgpack").write_bytes(body)
            save_ground_truth(out / f"{name}.npz", truth)
            for record in generate_qa(truth, np.random.default_rng([seed_i, 2]), qa_config):
                qa_file.write(json.dumps(record) + "\n")
            if png:
                save_png(out / f"{name}_bev.png", bev_image(truth.labels, truth.flow, truth.trajectory))
                if scene.cameras:
                    save_png(out / f"{name}_cameras.png", contact_sheet(scene))
            names.append(name)
            ids.append(scene_id(body))
            update(1)
    close()
    manifest = {
        "format": WORLD_FORMAT,
        "seed": seed,
        "n": n,
        "scenes": names,
        "scene_ids": ids,
        "config": dataclasses.asdict(config),
        "qa_config": dataclasses.asdict(qa_config),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return out


@dataclasses.dataclass
class WorldFiles:
    """A world directory read back: scene names, scenes, ground truths, QA records and the manifest."""

    directory: Path
    names: list[str]
    scenes: list[Scene]
    truths: list[GroundTruth]
    qa: list[dict]
    manifest: dict


def read_qa(path: str | Path) -> list[dict]:
    with open(path, encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]


def iter_world(directory: str | Path) -> Iterator[tuple[str, Scene, GroundTruth]]:
    """(name, scene, truth) one at a time, for worlds too large to hold in memory."""
    folder = Path(directory)
    manifest = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    if manifest.get("format") != WORLD_FORMAT:
        raise ValueError(f"{folder / MANIFEST} is not a {WORLD_FORMAT} manifest")
    for name in manifest["scenes"]:
        scene = decode_scene((folder / f"{name}.msgpack").read_bytes())
        yield name, scene, load_ground_truth(folder / f"{name}.npz")


def load_world(directory: str | Path) -> WorldFiles:
    """Read a directory written by :func:`write_world`; scenes are validated by ``wire.decode_scene``."""
    folder = Path(directory)
    items = list(iter_world(folder))
    manifest = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    return WorldFiles(
        directory=folder,
        names=[name for name, _, _ in items],
        scenes=[scene for _, scene, _ in items],
        truths=[truth for _, _, truth in items],
        qa=read_qa(folder / QA_FILE),
        manifest=manifest,
    )


# ---------------------------------------------------------------------------------------------- CLI


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``drivepi world`` options, for any argparse (sub)parser."""
    parser.add_argument("--n", type=int, default=100, help="number of scenes (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="world seed; the same seed gives the same files")
    parser.add_argument("--out", type=Path, required=True, help="directory to write into")
    parser.add_argument("--png", action="store_true", help="also write a BEV and a camera contact sheet per scene")
    parser.add_argument("--width", type=int, default=CameraConfig.width, help="camera image width in pixels")
    parser.add_argument("--height", type=int, default=CameraConfig.height, help="camera image height in pixels")
    parser.add_argument("--sweeps", type=int, default=LidarConfig.num_sweeps, help="LiDAR sweeps per frame")
    parser.add_argument("--qa-positions", type=int, default=QAConfig.num_status,
                        help="status and class questions per scene, each")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


def run_world(args: argparse.Namespace) -> int:
    """Run ``drivepi world`` from parsed arguments; returns the exit status."""
    try:
        config = WorldConfig(lidar=LidarConfig(num_sweeps=args.sweeps),
                             cameras=CameraConfig(width=args.width, height=args.height))
        qa_config = QAConfig(num_status=args.qa_positions, num_class=args.qa_positions)
        out = write_world(args.out, args.n, args.seed, config, png=args.png, qa_config=qa_config, progress=not args.quiet)
    except (ValueError, OSError) as exc:
        print(f"drivepi world: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.n} scenes to {out}", file=sys.stderr)
    return 0


def world_command(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m drivepi.model.world --n 10 --out DIR``."""
    parser = argparse.ArgumentParser(prog="drivepi world", description="Write a synthetic driving world to disk.")
    add_world_arguments(parser)
    return run_world(parser.parse_args(argv))
