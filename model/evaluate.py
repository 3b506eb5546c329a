"""Evaluating DrivePI on held-out world scenes: the paper's occupancy/flow, planning and text tables.

Held-out scenes come from a world seed other than training's (training uses seed 0 by default,
evaluation 1000), so no evaluated scene was ever trained on. Each scene is encoded once; the dense
heads and the planner read that prefix, and every question is answered greedily from a copy of it.

- occupancy and flow: RayIoU@1/2/4 m and their mean (rays from the scene's LiDAR origins), mAVE,
  OccScore, and voxel mIoU;
- planning (the action head): L2 and collision rate at 1/2/3 s, ST-P3/VAD averaged over the horizon.
  Obstacles at each future step are the ground-truth agent boxes moved at their constant velocity;
- text: occupancy-status, occupancy-class and action accuracy, flow error from text, trajectory L2 from
  text, and exact match over the short-answer questions (status, class, action), nuScenes-QA style.

Example::

    report = evaluate(load_default(), num_scenes=20)
    print(format_tables(report))
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from drivepi.clients.wire import CLASSES, NUM_WAYPOINTS, WAYPOINT_DT

from . import prompts
from .config import DrivePIConfig
from .drivepi import DrivePI, PrefixState
from .generation import SamplingParams
from .grounding import RowFacts, head_answer_text, plan_action
from .metrics import PlanningAccumulator, QAAccumulator, bev_obstacles_from_boxes
from .metrics.consistency import lidar_consistency, near_returns
from .metrics.objects import (
    AGENT_COUNTS,
    OBJECT_COUNTS,
    agent_check,
    agent_percentages,
    object_matches,
    object_percentages,
)
from .metrics.qa import CAPTION_FACT_KINDS
from .metrics.ray import RayIoUAccumulator
from .metrics.voxel import VoxelIoUAccumulator
from .preprocess import preprocess
from .world import WorldConfig, generate_scene
from .world.dataengine import (
    QAConfig,
    describe,
    expected_class_accuracy,
    expected_status_accuracy,
    generate_qa,
    position_weights,
    seen_agents,
)
from .world.files import scene_seed
from .world.groundtruth import GroundTruth

EVAL_SEED = 1000
CAPTION_TRUTH_RADIUS = 35.0  # m: a caption names agents within 30 m; the truth it is checked against reaches a bit further
TEXT_TASKS = ("status", "class", "action", "trajectory", "caption")
SHORT_ANSWER_TASKS = ("status", "class", "action")

# The paper's nuScenes figures for its 0.5B model, for context only: not the same data.
PAPER_NUSCENES = {"RayIoU": 49.3, "mAVE": 0.509, "status_accuracy": 86.0, "action_accuracy": 83.8, "L2_avg": 0.49}


@dataclass
class EvalConfig:
    num_scenes: int = 50
    seed: int = EVAL_SEED
    num_status: int = 8
    num_class: int = 8
    max_new_tokens: int = 320  # a caption is ~230 tokens
    text: bool = True  # answer the QA questions (the slow part)


STATUS_KINDS = ("free", "occupied_near_returns", "occupied_beyond_returns")


def future_obstacles(truth: GroundTruth) -> np.ndarray:
    """bool [6, 200, 200]: the agents' boxes at each waypoint time, moved at their constant velocity."""
    boxes = truth.boxes.astype(np.float64)
    maps = []
    for step in range(1, NUM_WAYPOINTS + 1):
        centres = boxes[:, :2] + boxes[:, 7:9] * step * WAYPOINT_DT
        maps.append(bev_obstacles_from_boxes(centres, boxes[:, 3:5], boxes[:, 6]))
    return np.stack(maps)


DEFAULT_OBJECT_THRESHOLD = 0.3  # the object head's centres counted as agents where the model names no threshold


def object_threshold(config: DrivePIConfig) -> float:
    """The score from which the object head's centres are agents (``config.object_threshold``, else 0.3)."""
    return DEFAULT_OBJECT_THRESHOLD if config.object_threshold is None else config.object_threshold


def held_out_scenes(config: EvalConfig) -> Iterator[tuple[int, object, GroundTruth]]:
    for index in range(config.num_scenes):
        seed = scene_seed(config.seed, index)
        scene, truth = generate_scene(seed, WorldConfig(), name=f"eval_{index:05d}")
        yield seed, scene, truth


@torch.no_grad()
def evaluate(model: DrivePI, config: EvalConfig = EvalConfig(), progress: bool = False) -> dict[str, dict[str, float]]:
    """The three tables as ``{"occupancy": {...}, "planning": {...}, "text": {...}}``."""
    model.eval()
    rays, voxels, planning, qa = RayIoUAccumulator(), VoxelIoUAccumulator(), PlanningAccumulator(), QAAccumulator()
    by_manoeuvre = {"turn": PlanningAccumulator(), "straight": PlanningAccumulator()}
    consistency: list[dict[str, float]] = []
    expected: dict[str, list[float]] = {"status": [], "class": []}  # the map's, over every voxel the engine could ask
    agent_counts: dict[str, float] = {}  # agent_check's counts, summed over the scenes
    object_counts: dict[str, float] = {}  # object_matches' counts, with an object head
    # Status answers right or wrong by the asked voxel: free, or occupied with a LiDAR return within a voxel
    # of it or without (an object's far side or inside).
    status_by_kind: dict[str, list[bool]] = {kind: [] for kind in STATUS_KINDS}
    params = SamplingParams(max_new_tokens=config.max_new_tokens)
    for done, (seed, scene, truth) in enumerate(held_out_scenes(config), 1):
        prefix = model.encode(preprocess([scene], model.config))
        heads = model.run_heads(prefix, seed=0)
        labels = heads.occupancy[0].cpu().numpy()
        flow = heads.flow[0].float().cpu().numpy()
        rays.update(labels, truth.labels, origins=truth.lidar_origins, pred_flow=flow, gt_flow=truth.flow)
        voxels.update(labels, truth.labels)
        weights = {count: position_weights(truth.labels, count) for count in {config.num_status, config.num_class}}
        expected["status"].append(expected_status_accuracy(labels, truth.labels, weights[config.num_status]))
        expected["class"].append(expected_class_accuracy(labels, truth.labels, weights[config.num_class]))
        consistency.append(lidar_consistency(labels, scene.lidar_points, tuple(truth.lidar_origins[0])))
        agents = agent_check(labels, truth.boxes, [CLASSES[i] for i in truth.box_labels], scene.lidar_points)
        for key in AGENT_COUNTS:
            agent_counts[key] = agent_counts.get(key, 0.0) + agents[key]
        objects, seen = model.objects(prefix), seen_agents(truth)
        if objects is not None:
            counts = model.agent_counts(prefix)
            found = object_matches(objects[0].float().cpu().numpy(), truth.boxes[seen], truth.box_labels[seen],
                                   object_threshold(model.config), counts=None if counts is None else counts[0].cpu().numpy())
            for key in OBJECT_COUNTS:
                object_counts[key] = object_counts.get(key, 0.0) + found[key]
        plan, obstacles = heads.trajectory[0, 0].float().cpu().numpy(), future_obstacles(truth)
        planning.update(plan, truth.trajectory, obstacles)
        by_manoeuvre["straight" if truth.command == "straight" else "turn"].update(plan, truth.trajectory, obstacles)
        if config.text:
            qa_config = QAConfig(num_status=config.num_status, num_class=config.num_class)
            records = [r for r in generate_qa(truth, np.random.default_rng(seed), qa_config) if r["task"] in TEXT_TASKS]
            heads_say = head_answers(model, prefix, heads.trajectory[0, 0], records)
            seen_truth = describe(truth, radius=CAPTION_TRUTH_RADIUS, max_objects=len(truth.boxes))
            near = near_returns(scene.lidar_points)
            for record, head in zip(records, heads_say):
                answer = model.generate(prefix, record["question"], params).text
                reference = seen_truth if record["task"] == "caption" else record["answer"]
                qa.update(record["task"], answer, reference, head)
                if record["task"] == "status":
                    (position,) = prompts.parse_positions(record["question"])
                    occupied = prompts.parse_status(record["answer"])
                    kind = ("occupied_near_returns" if near[position] else "occupied_beyond_returns") if occupied else "free"
                    status_by_kind[kind].append(prompts.parse_status(answer) == occupied)
                if record["task"] in SHORT_ANSWER_TASKS:
                    qa.update("exact", answer, record["answer"])
        if progress:
            print(f"\reval: {done}/{config.num_scenes} scenes", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    occupancy = {**rays.compute(), **voxels.compute()}
    report = {
        "occupancy": {**{k: occupancy[k] for k in ("RayIoU", "RayIoU@1", "RayIoU@2", "RayIoU@4", "mAVE", "OccScore",
                                                    "mIoU", "IoU_geo")},
                      **{k: v for k, v in occupancy.items() if k.startswith("AVE/")},
                      **{f"lidar_{k}": float(np.mean([c[k] for c in consistency])) for k in ("recall", "violation")},
                      **{f"{task}_expected": float(np.mean(values)) for task, values in expected.items()},
                      **{f"agents_{k}": v for k, v in agent_percentages(agent_counts).items()},
                      **({f"objects_{k}": v for k, v in object_percentages(object_counts).items()} if object_counts else {})},
        "planning": {**planning.compute(), **{f"{name}/{key}": value for name, accumulator in by_manoeuvre.items()
                                              if accumulator.num_samples for key, value in accumulator.compute().items()
                                              if key in ("L2_avg", "Collision_avg", "num_samples")}},
        "text": {},
        "scenes": {"num_scenes": float(config.num_scenes), "seed": float(config.seed)},
    }
    if config.text:
        asked = sum(len(answers) for answers in status_by_kind.values())
        report["text"] = {**qa.compute(), **{
            key: value for kind, answers in status_by_kind.items() for key, value in (
                (f"status/{kind}_accuracy", float(np.mean(answers) * 100) if answers else math.nan),
                (f"status/{kind}_share", len(answers) / asked * 100 if asked else math.nan))}}
    return report


def head_answers(model: DrivePI, prefix: PrefixState, plan: torch.Tensor, records: list[dict]) -> list[str]:
    """What the heads alone answer to each question: the label and flow at its voxel, the plan and its action.

    ``plan`` [6, 2] is the trajectory route's plan for the default seed, which the answers read too.
    """
    positioned = [prompts.parse_positions(r["question"]) for r in records]
    voxels = [found[-1] for found in positioned if found]
    readout = None
    if voxels:
        inputs = model.head_inputs(prefix)
        readout = model.read_voxels(inputs, torch.zeros(len(voxels), dtype=torch.long, device=model.device),
                                    torch.tensor(voxels, device=model.device))
    steps = [(float(dx), float(dy)) for dx, dy in torch.diff(plan.float(), dim=0, prepend=plan.new_zeros(1, 2)).tolist()]
    action = int(plan_action(plan.float()[None])[0])
    answers, n = [], 0
    for record, found in zip(records, positioned):
        label = flow = None
        if found:
            label, flow = int(readout.label[n]), tuple(float(v) for v in readout.flow[n].tolist())
            n += 1
        answers.append(head_answer_text(record["task"], RowFacts(steps, label, flow), action))
    return answers


def _cell(value: float, digits: int = 1) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def format_tables(report: dict[str, dict[str, float]]) -> str:
    """The paper's three tables in Markdown."""
    occ, plan, text = report["occupancy"], report["planning"], report["text"]
    lines = [
        f"Held-out world scenes: {int(report['scenes']['num_scenes'])} (seed {int(report['scenes']['seed'])})",
        "",
        "| RayIoU | RayIoU@1 | RayIoU@2 | RayIoU@4 | mAVE | OccScore | voxel mIoU | IoU (geometry) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        "| " + " | ".join([_cell(occ["RayIoU"]), _cell(occ["RayIoU@1"]), _cell(occ["RayIoU@2"]), _cell(occ["RayIoU@4"]),
                          _cell(occ["mAVE"], 3), _cell(occ["OccScore"]), _cell(occ["mIoU"]), _cell(occ["IoU_geo"])]) + " |",
        "",
        f"LiDAR consistency (label-free, as for real frames): recall {_cell(occ.get('lidar_recall'))} %, "
        f"violation {_cell(occ.get('lidar_violation'))} %",
        "",
        f"Agents against the boxes (as for the real frame): {_cell(occ.get('agents_found'))} % of the boxes with ≥ 5 "
        f"returns found, {_cell(occ.get('agents_named'))} % of those named right; {_cell(occ.get('agents_phantoms'))} % "
        "of the drawn agents stand where no box is",
        "",
        *([f"Agents as the object head finds them: {_cell(occ['objects_recall'])} % of the boxes found (a centre of "
           f"their class within 2 m), {_cell(occ['objects_precision'])} % of the centres on a box; the count of each "
           f"class right in {_cell(occ['objects_counts'])} % of the cases", ""] if "objects_recall" in occ else []),
        "mAVE by class (m/s): " + "; ".join(f"{key.removeprefix('AVE/')} {_cell(value, 2)}"
                                           for key, value in occ.items() if key.startswith("AVE/")),
        "",
        "| L2@1s | L2@2s | L2@3s | L2 avg | Col@1s | Col@2s | Col@3s | Col avg |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        "| " + " | ".join([_cell(plan.get(k), 2) for k in ("L2@1s", "L2@2s", "L2@3s", "L2_avg")]
                         + [_cell(plan.get(k), 2) for k in ("Collision@1s", "Collision@2s", "Collision@3s", "Collision_avg")]) + " |",
        "",
        "Planning L2 avg by manoeuvre (the command): "
        + "; ".join(f"{name} {_cell(plan.get(f'{name}/L2_avg'), 2)} m over {int(plan.get(f'{name}/num_samples', 0))} scenes"
                    for name in ("turn", "straight")),
    ]
    if text:
        lines += [
            "",
            "| status acc. | class acc. | occupied (class) | flow error (m/s) | action acc. | text traj. L2 avg | traj. parsed | exact match |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
            "| " + " | ".join([_cell(text.get("status_accuracy")), _cell(text.get("class_accuracy")),
                              _cell(text.get("class_occupied_accuracy")),
                              _cell(text.get("flow_error"), 2), _cell(text.get("action_accuracy")),
                              _cell(text.get("trajectory/L2_avg"), 2), _cell(text.get("trajectory/parsed")),
                              _cell(text.get("exact_match"))]) + " |",
            "",
            f"Captions: {_cell(text.get('caption/parsed'))} % parse back to facts; "
            f"{_cell(text.get('caption/facts'))} % of the facts they state are true; by kind (the kind's share of "
            "the facts): " + "; ".join(f"{kind} {_cell(text.get(f'caption/facts/{kind}'))} % "
                                     f"({_cell(text.get(f'caption/share/{kind}'))} %)" for kind in CAPTION_FACT_KINDS),
            "",
            "Status accuracy by the asked voxel: " + "; ".join(
                f"{label} {_cell(text.get(f'status/{kind}_accuracy'))} % ({_cell(text.get(f'status/{kind}_share'))} % "
                "of the questions)" for kind, label in zip(STATUS_KINDS, (
                    "free", "occupied with a LiDAR return within a voxel", "occupied beyond the returns (an object's "
                    "far side or inside)"))),
            f"Accuracy the map would score over every voxel the data engine could ask (each asked as often as it would "
            f"be; the text answers say what the map says): status {_cell(occ.get('status_expected'))} %, class "
            f"{_cell(occ.get('class_expected'))} %",
            "",
            "Action accuracy by true action (straight / left / right / stop): "
            + " / ".join(_cell(text.get(f"action/{name}")) for name in prompts.ACTION_NAMES),
            "",
            "Text vs heads agreement (%): the answer says what the model's own heads say",
            "",
            "| status | class | action | trajectory (≤ 5 cm) | flow |",
            "|---:|---:|---:|---:|---:|",
            "| " + " | ".join(_cell(text.get(f"agreement/{task}"))
                             for task in ("status", "class", "action", "trajectory", "flow")) + " |",
        ]
    return "\n".join(lines)


__all__ = ["EVAL_SEED", "EvalConfig", "PAPER_NUSCENES", "evaluate", "format_tables", "future_obstacles"]
