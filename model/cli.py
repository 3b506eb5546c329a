"""The model-side ``drivepi`` subcommands: demo, world, init, train, dataset, eval, calibrate."""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from drivepi.clients.wire import CLASSES, FREE_LABEL, MOVABLE_CLASSES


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

    train = subparsers.add_parser("train", help="train DrivePI on the synthetic world (resumes from OUT's checkpoint)")
    train.add_argument("--out", default="runs/drivepi-tiny", help="run directory: checkpoint/, losses.jsonl, loss.png")
    train.add_argument("--init", default=None, help="checkpoint to start from (default: a fresh tiny model)")
    train.add_argument("--init-set", default="", metavar="FIELD=VALUE,…",
                       help="config fields to change on --init, e.g. use_feature_grounding=true (new parts start at zero)")
    train.add_argument("--seed", type=int, default=0, help="seed of the weights and of the training scenes")
    train.add_argument("--steps", default="encoder=300,align=30,finetune=470",
                       help="steps per stage, e.g. encoder=300,align=30,finetune=470 (0 or absent skips a stage)")
    train.add_argument("--lr", default="", metavar="STAGE=RATE,…",
                       help="peak learning rates by stage, e.g. heads=3e-4 (the other stages keep their defaults)")
    train.add_argument("--batch-size", type=int, default=2, help="scenes per step")
    train.add_argument("--questions", type=int, default=12, help="QA pairs per scene and step")
    train.add_argument("--text-scenes", type=int, default=400, help="the text stage: scenes in its prefix cache")
    train.add_argument("--text-batch-size", type=int, default=4, help="the text stage: cached scenes per step")
    train.add_argument("--consistency", type=float, default=1.0,
                       help="the text stage: weight of the heads' own answers against the truth's")
    train.add_argument("--heads-scenes", type=int, default=1200, help="the heads stage: scenes in its prefix cache")
    train.add_argument("--heads-batch-size", type=int, default=4, help="the heads stage: cached scenes per step")
    train.add_argument("--heads-parts", default="neck,occupancy,flow",
                       help="the heads stage: what it trains, some of neck, occupancy, flow, objects (the object head)")
    train.add_argument("--object-targets", default="all", choices=("all", "seen"),
                       help="the heads stage: the agent boxes the object head learns (seen: those the newest sweep hit)")
    train.add_argument("--plan-scenes", type=int, default=1200, help="the plan stage: scenes in its prefix cache")
    train.add_argument("--plan-batch-size", type=int, default=16, help="the plan stage: cached scenes per step")
    train.add_argument("--checkpoint-every", type=int, default=25, help="steps between checkpoints")
    train.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    train.add_argument("--device", default="cpu", help="where to train: cpu, cuda, cuda:1 (fp32)")
    train.add_argument("--loader-workers", type=int, default=1, help="processes generating scenes (a GPU needs several)")
    train.add_argument("--data", default=None, metavar="DIR",
                       help="read the world stages' scenes from a shard dataset (drivepi dataset) instead of generating them")
    train.set_defaults(func=run_train)

    dataset = subparsers.add_parser("dataset", help="write training scenes once, as shards for drivepi train --data")
    dataset.add_argument("--out", required=True, help="dataset directory (a killed run resumes where it stopped)")
    dataset.add_argument("--scenes", type=int, required=True, help="scenes 0 … N−1 of the training world")
    dataset.add_argument("--seed", type=int, default=0, help="world seed: the one drivepi train --seed will use")
    dataset.add_argument("--shard-size", type=int, default=64, help="scenes per shard file")
    dataset.add_argument("--workers", type=int, default=1, help="processes generating scenes")
    dataset.add_argument("--model", default=None, help="checkpoint whose preprocessing (image size) the shards fit "
                                                      "(default: the embedded model's)")
    dataset.set_defaults(func=run_dataset)

    evaluate = subparsers.add_parser("eval", help="the paper's tables on held-out world scenes")
    evaluate.add_argument("--model", default=None, help="checkpoint directory (default: the embedded model)")
    evaluate.add_argument("--scenes", type=int, default=50, help="number of held-out scenes")
    evaluate.add_argument("--seed", type=int, default=1000, help="world seed of the held-out scenes (training uses 0)")
    evaluate.add_argument("--no-text", action="store_true", help="skip the QA answers (dense heads and planning only)")
    evaluate.add_argument("--frame", default=None, metavar="FRAME",
                          help="instead: a real frame (nuScenes frame.json or its folder); print the LiDAR consistency")
    evaluate.add_argument("--json", default=None, metavar="PATH", help="also write the full report as JSON ('-': stdout)")
    evaluate.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    evaluate.add_argument("--device", default="cpu", help="where to run the model: cpu, cuda, …")
    evaluate.set_defaults(func=run_eval)

    calibrate = subparsers.add_parser("calibrate", help="measure the object head's count chances on world scenes "
                                                        "and write them into the checkpoint's config")
    calibrate.add_argument("--model", required=True, help="checkpoint directory with an object head (its config.json "
                                                         "gains object_count_bins and object_count_chances)")
    calibrate.add_argument("--scenes", type=int, default=200, help="number of calibration scenes")
    calibrate.add_argument("--seed", type=int, default=None,
                           help="world seed of the calibration scenes (default 3000: neither training's nor the eval's)")
    calibrate.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    calibrate.set_defaults(func=run_calibrate)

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


def load_for_command(path: str | None, device: str = "cpu"):
    """The model of ``--model`` (default: the embedded one) on ``device``; a checkpoint or device that does
    not load is one ``error:`` line and exit status 1, not a traceback."""
    from .checkpoint import load_default, load_model

    try:
        return load_model(path, device=device) if path else load_default(device=device)
    except (OSError, ValueError, RuntimeError, KeyError) as exc:
        flag = "--model" if path else f"--device {device}"
        raise SystemExit(f"drivepi: error: {flag}: {exc}") from None


def run_demo(args: argparse.Namespace) -> None:
    from .world import generate_scene

    model = load_for_command(args.model)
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


def parse_steps(text: str) -> dict[str, int]:
    """``encoder=300,align=30`` → {"encoder": 300, "align": 30}; a clear error for anything else."""
    steps = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, count = item.partition("=")
        if not count.isdigit():
            raise SystemExit(f"--steps: {item!r} is not STAGE=COUNT")
        steps[name] = int(count)
    return steps


def parse_rates(text: str) -> dict[str, float]:
    """``heads=3e-4`` → {"heads": 0.0003}; a clear error for anything else."""
    rates = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, value = item.partition("=")
        try:
            rates[name] = float(value)
        except ValueError:
            raise SystemExit(f"--lr: {item!r} is not STAGE=RATE") from None
        if not rates[name] > 0:
            raise SystemExit(f"--lr: {item!r}: the rate must be positive")
    return rates


def parse_overrides(text: str) -> dict[str, object]:
    """``use_bev_skip=true,patch_size=5`` → {"use_bev_skip": True, "patch_size": 5} (values read as JSON)."""
    overrides: dict[str, object] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--init-set: {item!r} is not FIELD=VALUE")
        try:
            overrides[name] = json.loads(value)
        except json.JSONDecodeError:
            overrides[name] = value
    return overrides


def run_train(args: argparse.Namespace) -> None:
    from .train import DEFAULT_LR, TrainConfig, Trainer

    try:
        config = TrainConfig(out_dir=args.out, init=args.init, init_overrides=parse_overrides(args.init_set),
                             seed=args.seed, steps=parse_steps(args.steps), lr={**DEFAULT_LR, **parse_rates(args.lr)},
                             batch_size=args.batch_size, questions_per_scene=args.questions,
                             checkpoint_every=args.checkpoint_every, threads=args.threads, device=args.device,
                             loader_workers=args.loader_workers, text_scenes=args.text_scenes,
                             text_batch_size=args.text_batch_size, plan_scenes=args.plan_scenes,
                             plan_batch_size=args.plan_batch_size, heads_scenes=args.heads_scenes,
                             heads_batch_size=args.heads_batch_size, heads_parts=args.heads_parts.split(","),
                             object_targets=args.object_targets,
                             consistency_weight=args.consistency, data=args.data)
        trainer = Trainer(config)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    if trainer.state["step"]:
        print(f"resuming {args.out} at step {trainer.state['step']} of {config.total_steps}", file=sys.stderr)
    trainer.train()
    print(f"wrote {trainer.checkpoint_dir} and {trainer.out_dir / 'loss.png'}")


def run_dataset(args: argparse.Namespace) -> None:
    from .checkpoint import DEFAULT_DIR
    from .config import DrivePIConfig
    from .dataset import write_shards

    if args.scenes < 1 or args.shard_size < 1:
        raise SystemExit("--scenes and --shard-size must be at least 1")
    try:
        config = DrivePIConfig.from_pretrained(args.model or DEFAULT_DIR)
        out = write_shards(config, args.out, args.scenes, args.seed, args.shard_size, args.workers)
    except (ValueError, OSError) as error:
        raise SystemExit(f"dataset: {error}") from None
    print(f"wrote {args.scenes} scenes to {out}")


def run_frame_check(model, frame: str) -> None:
    """The label-free LiDAR consistency of the model's occupancy on a real frame (nuScenes frame.json layout)."""
    from drivepi.clients.nuscenes import boxes_from_frame, scene_from_frame

    from .evaluate import object_threshold
    from .metrics.consistency import lidar_consistency
    from .metrics.objects import agent_check, in_boxes, object_matches, object_percentages
    from .preprocess import preprocess

    try:
        scene = scene_from_frame(frame)
        boxes, names = boxes_from_frame(frame)
    except (OSError, ValueError) as error:
        raise SystemExit(f"--frame: {error}") from None
    if scene.lidar_points is None or not len(scene.lidar_points):
        raise SystemExit("--frame: the frame has no LiDAR points to check the occupancy against")
    prefix = model.encode(preprocess([scene], model.config))  # once: the occupancy and the object head read it
    labels = model.dense_heads(prefix)[0][0].cpu().numpy()
    figures = lidar_consistency(labels, scene.lidar_points)
    print(f"{frame}: LiDAR recall {figures['recall']:.1f} % of {int(figures['returns'])} returns above 0.3 m; "
          f"violation {figures['violation']:.1f} % of {int(figures['occupied_voxels'])} predicted occupied voxels")
    if len(boxes):
        agents = agent_check(labels, boxes, names, scene.lidar_points)
        print(f"annotated agents (≥ 5 returns, in the grid): {agents['found']:.1f} % of {int(agents['boxes'])} found, "
              f"{agents['named']:.1f} % of those named right; {agents['phantoms']:.1f} % of the "
              f"{int(agents['agents_drawn'])} agents the occupancy draws stand where no agent is annotated")
        objects = model.objects(prefix)
        if objects is not None:  # against the agents the LiDAR hits, as the world's captions and nuScenes' benchmark
            hit = in_boxes(scene.lidar_points[:, :3], np.asarray(boxes, dtype=np.float64)[:, :7]).any(axis=1)
            agent = [i for i, name in enumerate(names) if name in MOVABLE_CLASSES and hit[i]]
            found = object_percentages(object_matches(
                objects[0].float().cpu().numpy(), np.asarray(boxes)[agent],
                np.array([MOVABLE_CLASSES.index(names[i]) for i in agent]), object_threshold(model.config)))
            print(f"the object head: {found['recall']:.1f} % of the {len(agent)} annotated agents with a LiDAR return "
                  f"found (a centre of their class within 2 m), {found['precision']:.1f} % of its centres on one")


def run_calibrate(args: argparse.Namespace) -> None:
    import torch

    from .calibration import CALIBRATION_SEED, COUNT_BINS, fit_count_chances
    from .config import DrivePIConfig

    seed = CALIBRATION_SEED if args.seed is None else args.seed
    if args.scenes < 1:
        raise SystemExit("--scenes: want 1 or more calibration scenes")
    if seed in (1000, 2000):
        raise SystemExit(f"--seed: {seed} is the eval's or the tuning scenes' world seed; calibrate on another")
    torch.set_num_threads(args.threads)
    model = load_for_command(args.model)
    try:
        chances = fit_count_chances(model, seed, args.scenes, progress=True)
    except ValueError as error:
        raise SystemExit(f"--model: {error}") from None
    config = DrivePIConfig.from_pretrained(args.model)
    config.object_count_bins, config.object_count_chances = list(COUNT_BINS), chances
    config.save_pretrained(args.model)
    print(f"wrote object_count_bins and object_count_chances ({args.scenes} scenes of world seed {seed}) "
          f"to {args.model}/config.json")
    for name, row in zip(MOVABLE_CLASSES, chances):
        print(f"  {name:>20}: " + " ".join(f"{chance:.2f}" for chance in row))


def run_eval(args: argparse.Namespace) -> None:
    import torch

    from .evaluate import EvalConfig, evaluate, format_tables

    torch.set_num_threads(args.threads)
    model = load_for_command(args.model, args.device)
    if args.frame is not None:
        run_frame_check(model, args.frame)
        return
    report = evaluate(model, EvalConfig(num_scenes=args.scenes, seed=args.seed, text=not args.no_text), progress=True)
    if args.json == "-":
        print(json.dumps(report, indent=2))
        return
    print(format_tables(report))
    if args.json:
        with open(args.json, "w") as out:
            json.dump(report, out, indent=2)
