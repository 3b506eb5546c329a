"""The model-side ``drivepi`` subcommands: demo, world, init."""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivepi.clients.wire import CLASSES, FREE_LABEL


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser("demo", help="run the default model on a generated scene and print what it sees")
    demo.add_argument("--seed", type=int, default=0, help="world seed of the generated scene")
    demo.add_argument("--question", default="What is the safe action of the ego car?")
    demo.add_argument("--model", default=None, help="checkpoint directory (default: the embedded model)")
    demo.set_defaults(func=run_demo)

    init = subparsers.add_parser("init", help="build a DrivePI checkpoint from a local Qwen2.5 checkpoint")
    init.add_argument("--llm", required=True, help="local Qwen2.5 checkpoint directory (safetensors)")
    init.add_argument("--out", required=True, help="output DrivePI checkpoint directory")
    init.add_argument("--seed", type=int, default=0, help="seed of the fresh vision parts and heads")
    init.set_defaults(func=run_init)

    from .world.files import add_world_arguments, run_world

    world = subparsers.add_parser("world", help="generate synthetic driving scenes with ground truth and QA")
    add_world_arguments(world)
    world.set_defaults(func=run_world)


def occupancy_summary(labels: np.ndarray) -> str:
    counts = np.bincount(labels.ravel(), minlength=len(CLASSES))
    occupied = [(CLASSES[c], int(counts[c])) for c in np.argsort(-counts) if c != FREE_LABEL and counts[c]]
    total = int(counts.sum() - counts[FREE_LABEL])
    top = ", ".join(f"{name} {n}" for name, n in occupied[:6])
    return f"{total} occupied voxels of {labels.size} ({top})"


def run_demo(args: argparse.Namespace) -> None:
    from .checkpoint import load_default, load_model
    from .world import generate_scene

    model = load_model(args.model) if args.model else load_default()
    scene, truth = generate_scene(args.seed)
    start = time.perf_counter()
    prediction = model.predict([scene], [args.question])[0]
    elapsed = time.perf_counter() - start
    status = "trained" if model.config.trained else "untrained (seeded init: answers are well-formed, not meaningful)"
    print(f"model: DrivePI {model.config.preset}, {status}")
    print(f"scene: world seed {args.seed}, {len(scene.lidar_points)} LiDAR points, {len(scene.cameras)} cameras")
    print(f"question: {args.question}")
    print(f"answer: {prediction.answer}")
    print(f"occupancy: {occupancy_summary(prediction.occupancy)}")
    print(f"  ground truth: {occupancy_summary(truth.labels)}")
    print("trajectory (x, y) m: " + " ".join(f"({x:.2f}, {y:.2f})" for x, y in prediction.trajectory))
    print("  ground truth:       " + " ".join(f"({x:.2f}, {y:.2f})" for x, y in truth.trajectory))
    print(f"time: {elapsed:.2f} s for encode + heads + answer on {model.device}")


def run_init(args: argparse.Namespace) -> None:
    from .checkpoint import init_from_qwen

    model = init_from_qwen(args.llm, args.out, seed=args.seed)
    llm_params = sum(p.numel() for p in model.llm.parameters())
    print(f"wrote {args.out}: Qwen2 backbone {llm_params / 1e6:.1f}M parameters, {len(model.tokenizer)} tokens")
