"""Choose a model's object-head thresholds on tuning scenes (a world seed the eval does not use).

    .venv/bin/python bench/object_thresholds.py --model runs/obj1/checkpoint --scenes 24 --seed 2000

For each agent fill threshold (``config.agent_fill_threshold``; "none" leaves the occupancy as the occupancy
head draws it; either way then filled behind and carved as the model's config says: ``DrivePI.completed_maps``,
the route's own chain) it prints status and class accuracy at the data engine's asked voxels, as the answers read them,
the status and class accuracy over every voxel it could ask (``dataengine.position_weights``, without the draws' noise), with RayIoU, mAVE and mIoU of the
completed map (its filled voxels moving with their boxes). For each caption threshold
(``config.object_threshold``: the score an agent needs to be named) it prints the caption facts about agents (the objects named and the per-class
counts, ``metrics.qa.caption_facts_by_kind``) against the occupancy's connected groups, and the object head's recall
and precision at it (``metrics.objects.object_matches``); the counts, from every centre's score
(``dataengine.expected_counts``, or with ``config.object_count_chances`` its calibrated counts), do not depend on it. The heads run once per scene; only the thresholds vary.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch

from drivepi.clients.wire import FREE_LABEL
from drivepi.model import prompts
from drivepi.model.checkpoint import load_model
from drivepi.model.evaluate import CAPTION_TRUTH_RADIUS, EvalConfig, held_out_scenes
from drivepi.model.metrics.objects import OBJECT_COUNTS, object_matches, object_percentages
from drivepi.model.metrics.qa import caption_facts_by_kind
from drivepi.model.metrics.ray import RayIoUAccumulator
from drivepi.model.metrics.voxel import VoxelIoUAccumulator
from drivepi.model.preprocess import preprocess
from drivepi.model.world.dataengine import (
    Caption,
    QAConfig,
    describe,
    describe_detections,
    describe_occupancy,
    expected_class_accuracy,
    expected_status_accuracy,
    generate_qa,
    position_weights,
    seen_agents,
)

FILL_THRESHOLDS = (None, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7)
CAPTION_THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7)


def agent_facts(objects: tuple, counts: dict, truth: Caption) -> list[bool]:
    """The facts a caption with these agents states about them (its objects named, its counts)."""
    caption = Caption(truth.ego_speed, truth.layout, truth.action, objects, counts, truth.cones, truth.barriers)
    facts = caption_facts_by_kind(caption, truth)
    return facts["objects"] + facts["counts"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="checkpoint directory with an object head")
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--seed", type=int, default=2000, help="world seed of the tuning scenes (the eval's is 1000)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.model).eval()
    if not model.config.use_object_head:
        raise SystemExit(f"--model: {args.model} has no object head (use_object_head)")
    status, classes = defaultdict(list), defaultdict(list)
    expected_status, expected_class = defaultdict(list), defaultdict(list)
    rays = {fill: RayIoUAccumulator() for fill in FILL_THRESHOLDS}
    voxels = {fill: VoxelIoUAccumulator() for fill in FILL_THRESHOLDS}
    facts, found = defaultdict(list), defaultdict(lambda: defaultdict(float))
    with torch.no_grad():
        for seed, scene, truth in held_out_scenes(EvalConfig(num_scenes=args.scenes, seed=args.seed)):
            inputs = model.head_inputs(model.encode(preprocess([scene], model.config)))
            drawn, flow_all = model.drawn_maps(inputs)
            agents = model.agents(inputs, drawn, flow_all)
            counts = None if inputs.agent_counts is None else inputs.agent_counts[0].numpy()  # config.object_count_chances
            records = [r for r in generate_qa(truth, np.random.default_rng(seed), QAConfig(num_status=8, num_class=8))
                       if r["task"] in ("status", "class")]
            seen = seen_agents(truth)
            seen_truth = describe(truth, radius=CAPTION_TRUTH_RADIUS, max_objects=len(truth.boxes))
            weights = position_weights(truth.labels)  # the truth's alone: one for every threshold
            for fill in FILL_THRESHOLDS:
                labels, moving = model.completed_maps(inputs, drawn, flow_all, fill)  # the route's, at this threshold
                grid, flow = labels[0].numpy(), moving[0].numpy()
                rays[fill].update(grid, truth.labels, origins=truth.lidar_origins, pred_flow=flow, gt_flow=truth.flow)
                voxels[fill].update(grid, truth.labels)
                expected_status[fill].append(expected_status_accuracy(grid, truth.labels, weights))
                expected_class[fill].append(expected_class_accuracy(grid, truth.labels, weights))
                for record in records:
                    (position,) = prompts.parse_positions(record["question"])
                    if record["task"] == "status":
                        status[fill].append((grid[position] != FREE_LABEL) == prompts.parse_status(record["answer"]))
                    else:
                        classes[fill].append(int(grid[position]) == prompts.parse_class(record["answer"]).label)
                if fill is None:
                    facts["groups"] += agent_facts(*describe_occupancy(grid, flow)[:2], seen_truth)
                    for threshold in CAPTION_THRESHOLDS:
                        named = describe_detections(agents[0].numpy(), grid, threshold, counts=counts)
                        facts[threshold] += agent_facts(*named[:2], seen_truth)
                        matches = object_matches(agents[0].numpy(), truth.boxes[seen], truth.box_labels[seen], threshold,
                                                 counts=counts)
                        for key in OBJECT_COUNTS:
                            found[threshold][key] += matches[key]
    print(f"{args.scenes} scenes of world seed {args.seed}\n")
    print("| agent fill threshold | status % | expected status % | class % | expected class % | RayIoU | mAVE | mIoU |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|")
    for fill in FILL_THRESHOLDS:
        ray, voxel = rays[fill].compute(), voxels[fill].compute()
        print(f"| {fill or 'none'} | {100 * np.mean(status[fill]):.1f} | {np.mean(expected_status[fill]):.2f} "
              f"| {100 * np.mean(classes[fill]):.1f} | {np.mean(expected_class[fill]):.2f} "
              f"| {ray['RayIoU']:.1f} | {ray['mAVE']:.3f} | {voxel['mIoU']:.1f} |")
    print(f"\ncaption facts about agents from the occupancy's groups: {100 * np.mean(facts['groups']):.1f} %\n")
    print("| caption threshold | facts about agents % | recall % | precision % | counts exact % |\n|---|---:|---:|---:|---:|")
    for threshold in CAPTION_THRESHOLDS:
        shares = object_percentages(found[threshold])
        print(f"| {threshold} | {100 * np.mean(facts[threshold]):.1f} | {shares['recall']:.1f} | {shares['precision']:.1f} "
              f"| {shares['counts']:.1f} |")


if __name__ == "__main__":
    main()
