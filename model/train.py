"""Training DrivePI on the synthetic world: the paper's two stages, after a stage that trains our encoder.

Stages (DESIGN §2; the paper starts from a pretrained UniLION encoder, ours starts from scratch):

- ``encoder`` — everything but the LM head learns the dense tasks (occupancy, flow, action), so the
  BEV encoder, projector and heads start from something that sees the scene;
- ``align`` — the paper's stage 1: only the projector (and our ego token) learns, on scene captions;
- ``finetune`` — the paper's stage 2: all but the vision encoder, on every task, λ = 1 for each loss.

Scenes come from the world generator on the fly (a loader worker process), seeded from ``seed`` and
the scene's index, so a run is reproducible and a resumed run sees the same scenes it would have.
Every QA pair of a scene shares one prefix forward: the prefix KV is repeated for the K questions, which
then run as one batch — the same layout the engine uses at inference.

Example::

    run = Trainer(TrainConfig(out_dir="runs/tiny", steps={"encoder": 300, "align": 30, "finetune": 470}))
    run.train()      # checkpoints in runs/tiny/checkpoint, the loss log and loss.png beside it
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from drivepi.clients.wire import FREE_LABEL, NUM_WAYPOINTS, VOXEL_SIZE

from . import prompts
from .checkpoint import DEFAULT_DIR, build_model, load_model
from .config import DrivePIConfig
from .dataset import (
    Sample,
    SceneIndices,
    ShardStream,
    TruthIndices,
    WorldStream,
    dataset_config_matches,
    truth_from_tensors,
)
from .drivepi import DrivePI, DrivePIOutput, PrefixState, TextOutput, row_scenes
from .grounding import NEARBY_CUE, plan_action
from .heads import DenseTargets, voxel_centres
from .losses import LM_IGNORE_INDEX, total_loss
from .metrics.objects import in_boxes
from .preprocess import SceneBatch
from .tokenizer import load_tokenizer
from .world.dataengine import QAConfig

STAGES = ("encoder", "align", "finetune", "heads", "plan", "text")
CACHED_STAGES = frozenset({"heads", "plan", "text"})  # stages that train from the prefix cache, after the world stages
ALL_TASKS = frozenset({"dense", "status", "class", "action", "trajectory", "caption"})
STAGE_TASKS = {"encoder": frozenset({"dense"}), "align": frozenset({"caption"}), "finetune": ALL_TASKS,
               "heads": frozenset({"dense"}), "plan": frozenset({"dense"}), "text": ALL_TASKS - {"dense"}}


HEADS_PARTS = ("neck", "occupancy", "flow", "objects")  # what the heads stage can train
OBJECT_TARGETS = ("all", "seen")  # which agent boxes the object head learns (TrainConfig.object_targets)
DEFAULT_LR = {"encoder": 2e-3, "align": 1e-3, "finetune": 1e-3, "heads": 1e-3, "plan": 1e-3, "text": 1e-3}


@dataclass
class TrainConfig:
    """One training run; saved beside its checkpoints so ``resume`` continues the same run."""

    out_dir: str = "runs/drivepi-tiny"
    init: str | None = None  # checkpoint to start from; None: a fresh tiny model with the default tokenizer
    init_overrides: dict[str, Any] = field(default_factory=dict)  # config fields changed on ``init`` (load_model)
    seed: int = 0
    steps: dict[str, int] = field(default_factory=lambda: {"encoder": 300, "align": 30, "finetune": 470})
    batch_size: int = 2
    lr: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_LR))  # peak rate by stage
    warmup_steps: int = 20
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    questions_per_scene: int = 12  # QA pairs trained per scene and step (status and class mostly)
    # The text stage: cached prefixes of this many training scenes, rows per scene and step by task
    # (plus the heads' answer where it differs from the truth), scenes per step.
    text_scenes: int = 400
    text_mix: dict[str, int] = field(default_factory=lambda: {"status": 6, "class": 6, "action": 2,
                                                              "trajectory": 1, "caption": 1})
    text_batch_size: int = 4
    consistency_weight: float = 1.0  # weight of the heads' answer rows against the truth's (text-vs-head term)
    # The heads stage: the dense neck and the occupancy and flow heads, from cached prefixes and their truth.
    heads_scenes: int = 1200
    heads_batch_size: int = 4
    heads_parts: list[str] = field(default_factory=lambda: ["neck", "occupancy", "flow"])  # what the heads stage trains (HEADS_PARTS)
    # The agent boxes the object head learns: "all", or "seen", those holding a return of the newest sweep (as
    # detectors on nuScenes drop the boxes without LiDAR points): no sensor shows the others, and learning them
    # spreads the heatmap over every place one could hide.
    object_targets: str = "all"
    # The share of the heads stage's scenes whose motion image keeps its newest bin alone, as a frame of one sweep
    # (nuScenes' keyframe as served) gives it: the flow head learns not to read motion into a missing history.
    single_sweep_share: float = 0.2
    # The plan stage: the planner alone, from cached prefixes; half of each step's scenes are turns.
    plan_scenes: int = 1200
    plan_batch_size: int = 16
    plan_draws: int = 8  # noise draws per scene and step
    checkpoint_every: int = 50
    threads: int = 1
    loader_workers: int = 1
    data: str | None = None  # a shard dataset (drivepi dataset) to read the world stages' scenes from
    device: str = "cpu"  # "cuda" trains on a GPU (fp32); the scenes are still generated by CPU workers

    def __post_init__(self) -> None:
        if not self.heads_parts or set(self.heads_parts) - set(HEADS_PARTS):
            raise ValueError(f"heads_parts: {self.heads_parts} must be some of {', '.join(HEADS_PARTS)}")
        if self.object_targets not in OBJECT_TARGETS:
            raise ValueError(f"object_targets: {self.object_targets!r} must be one of {', '.join(OBJECT_TARGETS)}")
        for name, given in (("steps", self.steps), ("lr", self.lr)):
            unknown = set(given) - set(STAGES)
            if unknown:
                raise ValueError(f"{name}: unknown stages {sorted(unknown)}; expected some of {list(STAGES)}")
        try:
            device = torch.device(self.device)
        except RuntimeError:
            raise ValueError(f"device: {self.device!r} is not a torch device (cpu, cuda, cuda:1, …)") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {self.device!r} asked for, but this machine has no CUDA device")

    @property
    def stages(self) -> list[tuple[str, int]]:
        return [(name, self.steps[name]) for name in STAGES if self.steps.get(name, 0) > 0]

    @property
    def total_steps(self) -> int:
        return sum(n for _, n in self.stages)


# ---------------------------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Processes:
    """Where this process stands among the training processes of a ``torchrun`` launch (alone: 0 of 1).

    torch's own distributed stack does the work: ``init_process_group`` (gloo on the CPU, NCCL on CUDA)
    from torchrun's environment, DistributedDataParallel for the gradients.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environment(cls, device: str) -> Processes:
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size == 1:
            return cls()
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group(backend)
        return cls(torch.distributed.get_rank(), world_size, int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            torch.distributed.barrier()

    def mean(self, value: torch.Tensor) -> float:
        """The mean of a scalar over the processes (for the log)."""
        if self.world_size == 1:
            return value.item()
        value = value.detach().clone().float()
        torch.distributed.all_reduce(value)
        return value.item() / self.world_size


def collate(samples: list[Sample]) -> list[Sample]:
    return samples  # scenes are joined in the step, with SceneBatch.collate


@dataclass
class TextRow:
    """One question + answer row to train on; ``weight`` scales its answer's loss (class balance)."""

    question: str
    answer: str
    weight: float = 1.0


def encode_rows(model: DrivePI, rows: list[TextRow]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows → right-padded token ids [R, L], labels (answers only) [R, L], answer slots [R] and weights [R].

    Answers are tokenised as the model meets them at inference (``PromptLayout.answer_ids``: cut where the
    heads write), so a trajectory's cue ends a token exactly where the writer takes over.
    """
    layout, pad = model.layout, model.tokenizer.pad_token_id
    ids_rows, targets, slots = [], [], []
    for row in rows:
        question, answer = layout.question_ids(row.question), layout.answer_ids(row.answer)
        ids_rows.append(question + answer)
        targets.append([LM_IGNORE_INDEX] * len(question) + answer)
        slots.append(len(question) - 1)
    length = max(len(r) for r in ids_rows)
    ids = torch.full((len(rows), length), pad, dtype=torch.long)
    labels = torch.full((len(rows), length), LM_IGNORE_INDEX, dtype=torch.long)
    for i, (row, target) in enumerate(zip(ids_rows, targets)):
        ids[i, : len(row)], labels[i, : len(target)] = torch.tensor(row), torch.tensor(target)
    return ids, labels, torch.tensor(slots), torch.tensor([row.weight for row in rows])


def sequence_lm_loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy averaged per answer, then over answers (weighted): a "Yes." weighs as much as a caption."""
    shift_logits, shift_labels = logits[:, :-1].float(), labels[:, 1:]
    per_token = F.cross_entropy(shift_logits.transpose(1, 2), shift_labels, ignore_index=LM_IGNORE_INDEX,
                                reduction="none")  # (K, L−1)
    supervised = (shift_labels != LM_IGNORE_INDEX).float()
    per_answer = (per_token * supervised).sum(1) / supervised.sum(1).clamp(min=1)
    if weights is None:
        return per_answer.mean()
    weights = weights.to(per_answer)
    return (per_answer * weights).sum() / weights.sum()


def sample_rows(records: list[dict], tasks: frozenset[str], count: int, rng: np.random.Generator) -> list[TextRow]:
    """``count`` reference rows of one scene's QA records of ``tasks`` (with replacement when there are fewer)."""
    chosen = [r for r in records if r["task"] in tasks]
    picks = rng.choice(len(chosen), size=count, replace=len(chosen) < count)
    return [TextRow(chosen[i]["question"], chosen[i]["answer"]) for i in picks]


# ---------------------------------------------------------------------------------------------- steps


def training_step(model: DrivePI, samples: list[Sample], tasks: frozenset[str], questions: int,
                  rng: np.random.Generator, dense_through_llm: bool = True,
                  forward: Callable[..., DrivePIOutput] | None = None) -> dict[str, torch.Tensor]:
    """Loss terms of one batch of world scenes: ``DrivePI.forward`` with the dense targets and K answers per scene.

    ``dense_through_llm=False`` stops the dense losses' gradients at the LLM's vision hidden states;
    ``forward`` is the model's DistributedDataParallel wrapper when training on several processes.
    """
    device = model.device
    batch = SceneBatch.collate([s.batch for s in samples]).to(device)
    targets = None
    if "dense" in tasks:
        targets = DenseTargets(torch.stack([s.labels for s in samples]).long().to(device),
                               torch.stack([s.flow for s in samples]).to(device),
                               torch.stack([s.steps for s in samples]).to(device))
    text_tasks = tasks - {"dense"}
    ids = slots = labels = None
    if text_tasks:
        rows = [row for s in samples for row in sample_rows(s.qa, text_tasks, questions, rng)]
        ids, labels, slots, _ = encode_rows(model, rows)
        ids, labels, slots = ids.to(device), labels.to(device), slots.to(device)
    output = (forward or model)(batch, ids, slots, targets, detach_dense=not dense_through_llm)
    terms = dict(output.losses)
    if text_tasks:
        terms["lm"] = sequence_lm_loss(output.lm_logits, labels)
        grounding = grounding_loss(output.text[0], torch.stack([s.labels for s in samples]).long().to(device))
        if grounding is not None:
            terms["ground"] = grounding
    return terms


def grounding_loss(text: TextOutput, labels: torch.Tensor) -> torch.Tensor | None:
    """Cross-entropy of the voxel's class, probed from the hidden state at each written position's ``</OCC>``.

    ``text`` is a forward's group of question rows, ``labels`` [S, X, Y, Z] their scenes' truth (rows
    scene by scene, as :func:`row_scenes` reads them). Without
    it the answer has to learn, at once, to compute the answer at ``</OCC>`` and to read it from there,
    and neither gets a gradient until the other exists: the status answers sat at "Yes." for 900 steps.
    """
    if text.probe is None:
        return None
    i, j, k = text.probe_voxels.unbind(dim=1)
    scenes = row_scenes(text.probe_rows, text.lm_logits.shape[0], labels.shape[0])
    return F.cross_entropy(text.probe.float(), labels[scenes, i, j, k])


# ---------------------------------------------------------------------------------------------- text stage


class PrefixCache:
    """World scenes' prefix states on disk (safetensors, one file per scene, with its QA records beside it).

    The text stage trains only text-side parts, so a scene's prefix never changes during it: it is
    computed once, here, and every epoch then costs only the question rows' forward and backward.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def path(self, index: int) -> Path:
        return self.directory / f"scene_{index:06d}.safetensors"

    def __len__(self) -> int:
        return len(list(self.directory.glob("scene_*.safetensors"))) if self.directory.is_dir() else 0

    def build(self, model: DrivePI, seed: int, count: int, workers: int, processes: Processes = Processes()) -> None:
        """Encode scenes ``0 … count−1`` of the training world, each process its share (resuming where a killed
        build stopped); every process returns once all are written."""
        self.directory.mkdir(parents=True, exist_ok=True)
        missing = [i for i in range(processes.rank, count, processes.world_size) if not self.path(i).is_file()]
        loader = DataLoader(SceneIndices(model.config, seed, missing, TEXT_QA), batch_size=None, num_workers=workers,
                            prefetch_factor=2 if workers else None)
        for done, (index, sample) in enumerate(loader, 1):
            prefix = model.encode(sample.batch)
            nearby = model.describe_scene(prefix).surroundings  # the caption's head-written part, fixed while the heads are
            tensors = {"vision_hidden": prefix.vision_hidden, "ego": prefix.ego, "ego_mask": prefix.ego_mask,
                       "command": prefix.command,
                       **{name: t for name, t in (("bev", prefix.bev), ("motion", prefix.motion), ("returns", prefix.returns),
                                                    ("seen", prefix.seen))
                          if t is not None}}
            for layer, (k, v) in enumerate(zip(prefix.keys, prefix.values)):
                tensors[f"keys.{layer}"], tensors[f"values.{layer}"] = k, v
            partial = self.path(index).with_suffix(".partial")
            save_file({name: t.contiguous().cpu() for name, t in tensors.items()}, str(partial),
                      metadata={"qa": json.dumps(sample.qa), "nearby": nearby, "steps": json.dumps(sample.steps.tolist())})
            partial.rename(self.path(index))
            print(f"\rprefix cache: {done}/{len(missing)} scenes", end="", file=sys.stderr, flush=True)
        if missing:
            print(file=sys.stderr)
        processes.barrier()

    def truth_path(self, index: int) -> Path:
        return self.directory / f"truth_{index:06d}.safetensors"

    def has_truth(self, index: int, boxes: bool = False) -> bool:
        """Whether scene ``index``'s truth is stored (with its agent boxes, when ``boxes``: a cache built before the
        object head has none)."""
        path = self.truth_path(index)
        if not path.is_file() or not boxes:
            return path.is_file()
        with safe_open(str(path), framework="pt") as handle:
            return "boxes" in handle.keys()

    def build_truth(self, seed: int, count: int, workers: int, processes: Processes = Processes(),
                    boxes: bool = False) -> None:
        """The ground truth (labels, moving voxels' flow, agent boxes) of scenes ``0 … count−1`` beside their
        prefixes, for the heads stage; each process its share, resuming where a killed build stopped (and
        writing again a scene stored without the boxes that ``boxes`` asks for)."""
        missing = [i for i in range(processes.rank, count, processes.world_size) if not self.has_truth(i, boxes)]
        loader = DataLoader(TruthIndices(seed, missing), batch_size=None, num_workers=workers,
                            prefetch_factor=2 if workers else None)
        for done, (index, tensors) in enumerate(loader, 1):
            partial = self.truth_path(index).with_suffix(".partial")
            save_file({name: t.contiguous() for name, t in tensors.items()}, str(partial))
            partial.rename(self.truth_path(index))
            print(f"\rtruth cache: {done}/{len(missing)} scenes", end="", file=sys.stderr, flush=True)
        if missing:
            print(file=sys.stderr)
        processes.barrier()

    def load_truth(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """A scene's labels uint8 [X, Y, Z] and flow float32 [X, Y, Z, 2]."""
        tensors = load_file(str(self.truth_path(index)))
        return truth_from_tensors(tensors["labels"], tensors["flow_index"], tensors["flow_values"])

    def load_boxes(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """A scene's agent boxes float32 [M, 9] and their classes uint8 [M]."""
        with safe_open(str(self.truth_path(index)), framework="pt") as handle:
            return handle.get_tensor("boxes"), handle.get_tensor("box_labels")

    def load_records(self, index: int) -> tuple[list[dict], list[list[float]]]:
        """A scene's QA records (captions ending as its heads describe it) and its true per-step displacements."""
        with safe_open(str(self.path(index)), framework="pt") as handle:
            metadata = handle.metadata()
        qa = [heads_caption(r, metadata["nearby"]) if r["task"] == "caption" else r for r in json.loads(metadata["qa"])]
        return qa, json.loads(metadata["steps"])

    def tensor_names(self, index: int) -> set[str]:
        """The names of the tensors a scene's file holds (its header alone is read)."""
        with safe_open(str(self.path(index)), framework="pt") as handle:
            return set(handle.keys())

    def load(self, index: int, device: torch.device) -> PrefixState:
        """A scene's prefix state (its records: :meth:`load_records`, read once per run, not every step)."""
        with safe_open(str(self.path(index)), framework="pt") as handle:
            t = {name: handle.get_tensor(name).to(device) for name in handle.keys()}
        layers = range(sum(name.startswith("keys.") for name in t))
        return PrefixState([t[f"keys.{i}"] for i in layers], [t[f"values.{i}"] for i in layers], t["vision_hidden"],
                           t["ego"], t["ego_mask"], t["command"], t.get("bev"), t.get("motion"), t.get("returns"),
                           t.get("seen"))


def boxes_hit(boxes: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """bool [M] on ``boxes``' device: which agent boxes [M, ≥7] (x, y, z, length, width, height, yaw) hold a return
    of ``returns`` [Z, X, Y] (the newest sweep's, per voxel), a return standing at its voxel's centre, so a box
    reaches half a voxel further."""
    z, x, y = torch.nonzero(returns.cpu(), as_tuple=True)
    centres = voxel_centres(torch.stack([x, y, z], dim=1)).numpy()
    hit = in_boxes(centres, boxes[:, :7].cpu().double().numpy(), margin=VOXEL_SIZE / 2).any(axis=1)
    return torch.from_numpy(hit).to(boxes.device)


def without_history(motion: torch.Tensor, scenes: np.ndarray) -> torch.Tensor:
    """Motion images [B, T, X, Y] with every bin but the newest emptied in ``scenes`` (bool [B])."""
    motion = motion.clone()
    motion[torch.from_numpy(scenes).to(motion.device), 1:] = 0
    return motion


def heads_caption(record: dict, nearby: str) -> dict:
    """A caption record whose account of the surroundings is the heads' (what the writer puts there at inference)."""
    opening = record["answer"].split(NEARBY_CUE, 1)[0]
    return {**record, "answer": opening + nearby}


# QA drawn per cached scene: many positions, so epochs over the same scenes still ask new questions.
TEXT_QA = QAConfig(num_status=32, num_class=32)
SHORT_TASKS = ("status", "class", "action")  # answers of a few tokens, batched apart from the long ones
LONG_TASKS = ("trajectory", "caption")


def action_weights(counts: np.ndarray) -> np.ndarray:
    """Per-action loss weights from label counts: inverse frequency, mean 1 over the data, clipped to [0.25, 8]."""
    frequency = counts / max(1, counts.sum())
    weights = np.where(counts > 0, 1.0 / np.maximum(frequency * len(counts), 1e-9), 1.0)
    return np.clip(weights, 0.25, 8.0)


def text_stage_rows(model: DrivePI, prefix: PrefixState, qa: list[list[dict]], mix: dict[str, int],
                    weights: np.ndarray, noise: torch.Tensor, rng: np.random.Generator,
                    consistency: float = 1.0) -> tuple[list[TextRow], list[TextRow]]:
    """Short and long rows for B cached scenes: the data engine's answers, and the heads' own where they differ.

    The head rows are the text-vs-head consistency term: trained on the truth alone, the text would learn
    where the heads tend to be wrong and contradict the occupancy route; with both, its greedy answer
    follows the heads (each disagreement counts ``consistency`` for the heads' answer against 1 for the truth).
    Trajectory answers are the plan's own (the writer puts the plan's numbers there at inference), and
    a class answer's velocity is the flow head's, for the same reason.
    """
    with torch.no_grad():
        inputs = model.head_inputs(prefix)
        steps = model.heads["action"](inputs, 1, noise=noise)[:, 0].float()  # (B, 6, 2)
        implied = plan_action(steps.cumsum(dim=1)).tolist()
    picks = []
    for scene, records in enumerate(qa):
        for task, count in mix.items():
            chosen = [r for r in records if r["task"] == task]
            if chosen and count:
                picks += [(scene, chosen[i]) for i in rng.choice(len(chosen), size=count, replace=len(chosen) < count)]
    positioned = [(scene, record) for scene, record in picks if record["task"] in ("status", "class")]
    readout = None
    if positioned:
        voxels = torch.tensor([prompts.parse_positions(r["question"])[-1] for _, r in positioned], device=model.device)
        scenes = torch.tensor([scene for scene, _ in positioned], device=model.device)
        with torch.no_grad():
            readout = model.read_voxels(inputs, scenes, voxels)
    at = {id(record): n for n, (_, record) in enumerate(positioned)}
    short: list[list[TextRow]] = [[] for _ in qa]
    long: list[list[TextRow]] = [[] for _ in qa]
    for scene, record in picks:
        task, question = record["task"], record["question"]
        if task == "trajectory":
            long[scene].append(TextRow(question, prompts.format_trajectory(
                [(float(dx), float(dy)) for dx, dy in steps[scene].tolist()])))
            continue
        if task == "caption":
            long[scene].append(TextRow(question, record["answer"]))
            continue
        if task == "action":
            truth, head = prompts.parse_action(record["answer"]), implied[scene]
            rows = [TextRow(question, record["answer"], float(weights[truth]))]
            if head != truth:
                rows.append(TextRow(question, prompts.format_action(head), float(weights[head]) * consistency))
        else:
            n = at[id(record)]
            label, flow = int(readout.label[n]), tuple(float(v) for v in readout.flow[n].tolist())
            if task == "status":
                truth_text, head_text = record["answer"], prompts.format_status(label != FREE_LABEL)
            else:
                truth_label = prompts.parse_class(record["answer"]).label
                truth_text, head_text = prompts.format_class(truth_label, *flow), prompts.format_class(label, *flow)
            rows = [TextRow(question, truth_text)] + ([TextRow(question, head_text, consistency)]
                                                      if head_text != truth_text else [])
        short[scene] += rows
    # Every scene needs as many rows as the others (row layout scene by scene): repeat some of its own.
    def even(groups: list[list[TextRow]]) -> list[TextRow]:
        size = max(len(g) for g in groups)
        return [row for g in groups for row in g + [g[i] for i in rng.integers(len(g), size=size - len(g))]] if size else []

    return even(short), even(long)


def text_stage_step(model: DrivePI, prefix: PrefixState, qa: list[list[dict]], mix: dict[str, int],
                    weights: np.ndarray, rng: np.random.Generator,
                    forward: Callable[..., DrivePIOutput] | None = None, consistency: float = 1.0) -> dict[str, torch.Tensor]:
    """Loss terms of one text-stage batch of cached scenes: one forward, a row group per answer length."""
    noise = torch.randn(prefix.batch_size, 1, NUM_WAYPOINTS, 2, device=model.device)
    groups = [encode_rows(model, rows)
              for rows in text_stage_rows(model, prefix, qa, mix, weights, noise, rng, consistency) if rows]
    groups = [[t.to(model.device) for t in group] for group in groups]
    output = (forward or model)(prefix, [ids for ids, *_ in groups], [slots for _, _, slots, _ in groups], noise=noise)
    total_rows = sum(len(ids) for ids, *_ in groups)
    # Each group's share of the rows, so the LM term is the mean over all rows of the step.
    lm = sum(sequence_lm_loss(text.lm_logits, labels, row_weights) * (len(ids) / total_rows)
             for text, (ids, labels, _, row_weights) in zip(output.text, groups))
    return {"lm": lm}


def trainable_parameters(model: DrivePI, stage: str,
                         parts: Sequence[str] = ("neck", "occupancy", "flow")) -> list[torch.nn.Parameter]:
    """What each stage trains; everything else is frozen (requires_grad off, so no gradients are kept).
    ``parts``: what the heads stage trains of the neck and the occupancy and flow heads."""
    if stage == "encoder":
        frozen = {id(model.lm_head.weight)} | {id(p) for p in model.llm.embed_tokens.parameters()}
        chosen = [p for p in model.parameters() if id(p) not in frozen]
    elif stage == "align":
        chosen = list(model.projector.parameters())
        if model.ego_embed is not None:
            chosen += list(model.ego_embed.parameters())
    elif stage == "heads":  # the dense neck and heads: the prefix, F_out and the planner stay as they were
        modules = {"neck": model.dense_neck, "occupancy": model.heads["occupancy"], "flow": model.heads["flow"],
                   "objects": model.heads["objects"] if "objects" in model.heads else None}
        if "objects" in parts and modules["objects"] is None:
            raise ValueError("heads_parts: objects needs a model with an object head (use_object_head)")
        chosen = [p for name in parts for p in (modules[name].parameters() if modules[name] is not None else [])]
    elif stage == "plan":  # the planner alone: occupancy and flow stay exactly what they were
        chosen = list(model.heads["action"].parameters())
    elif stage == "text":  # the text side only: every dense output stays exactly what it was
        parts = [model.text_adapter, model.head_readout, model.answer_slot, model.grounding]
        chosen = [p for part in parts if part is not None for p in part.parameters()]
    else:
        encoder = {id(p) for p in model.encoder.parameters()}
        chosen = [p for p in model.parameters() if id(p) not in encoder]
    chosen_ids = {id(p) for p in chosen}
    for p in model.parameters():
        p.requires_grad_(id(p) in chosen_ids)
    return chosen


def learning_rate(step: int, total: int, peak: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 10% of the peak, within a stage."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


# ---------------------------------------------------------------------------------------------- trainer


class Trainer:
    """Runs the stages, checkpointing (model, optimizer, position) every ``checkpoint_every`` steps.

    Under ``torchrun --nproc-per-node N`` (or torchrun's multi-node rendezvous) every process trains on
    its own scenes through DistributedDataParallel, so a step sees N × ``batch_size`` scenes; process 0
    alone writes the log, the plot and the checkpoints. The checkpoint records the next scene to draw,
    so a run resumes with any number of processes without seeing a scene twice.
    """

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.processes = Processes.from_environment(config.device)
        self.out_dir = Path(config.out_dir)
        self.checkpoint_dir = self.out_dir / "checkpoint"
        self.log_path = self.out_dir / "losses.jsonl"
        torch.set_num_threads(config.threads)
        state_path = self.checkpoint_dir / "trainer_state.json"
        self.state = json.loads(state_path.read_text()) if state_path.is_file() else {"step": 0}
        # Checkpoints from before multi-process training were single-process: batch_size scenes a step.
        self.next_scene = self.state.get("next_scene", self.state["step"] * config.batch_size)
        if self.state["step"]:
            self.model = load_model(self.checkpoint_dir)
        elif config.init is not None:
            self.model = load_model(config.init, **config.init_overrides)
        else:
            model_config = DrivePIConfig.from_pretrained(DEFAULT_DIR)
            self.model = build_model(model_config, load_tokenizer(DEFAULT_DIR), seed=config.seed)
        device = torch.device(config.device)
        if device.type == "cuda" and device.index is None and self.processes.world_size > 1:
            device = torch.device("cuda", self.processes.local_rank)
        self.model.to(device)

    def stage_at(self, step: int) -> tuple[str, int, int]:
        """(stage, step within it, its length) of global ``step``."""
        start = 0
        for name, length in self.config.stages:
            if step < start + length:
                return name, step - start, length
            start += length
        raise ValueError(f"step {step} is past the last stage")

    def train(self) -> DrivePI:
        config, model, processes = self.config, self.model, self.processes
        main = processes.is_main
        if main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "train_config.json").write_text(json.dumps(asdict(config), indent=2))
        start = self.state["step"]
        if main:
            self._forget_steps_after(start)
        progress = _progress_bar(config.total_steps, start) if main else lambda stage, record: None
        optimizer, current_stage, forward = None, None, None
        model.train()
        step = start
        for samples in self._batches(start):
            stage, stage_step, stage_length = self.stage_at(step)
            if stage != current_stage:
                chosen = trainable_parameters(model, stage, config.heads_parts)
                optimizer = torch.optim.AdamW(chosen, lr=config.lr[stage], weight_decay=config.weight_decay)
                if stage_step > 0:
                    _load_optimizer(optimizer, model, self.checkpoint_dir / "optimizer.safetensors")
                # DistributedDataParallel syncs what requires a gradient when it is made: one per stage.
                forward = None if processes.world_size == 1 else DistributedDataParallel(
                    model, find_unused_parameters=True)
                current_stage = stage
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(stage_step, stage_length, config.lr[stage], config.warmup_steps)
            rng = np.random.default_rng([config.seed, step] + ([processes.rank] if processes.rank else []))
            # The action head draws its diffusion timesteps and noise from torch's global RNG: seed it per
            # step too, or a resumed run would not repeat the uninterrupted one.
            torch.manual_seed(int(rng.integers(1 << 62)))
            started = time.perf_counter()
            if stage == "text":
                prefix, qa = samples
                terms = text_stage_step(model, prefix, qa, config.text_mix, self.action_weights, rng, forward,
                                        config.consistency_weight)
            elif stage == "plan":
                prefix, steps = samples
                targets = DenseTargets(None, None, steps, draws=config.plan_draws)
                terms = dict((forward or model)(prefix, targets=targets).losses)
            elif stage == "heads":
                prefix, targets = samples
                if prefix.motion is not None:
                    prefix.motion = without_history(prefix.motion, rng.random(prefix.batch_size) < config.single_sweep_share)
                heads = [name for name in ("occupancy", "flow", "objects") if name in config.heads_parts or
                         (name == "occupancy" and "neck" in config.heads_parts)]  # the neck learns through occupancy
                terms = dict((forward or model)(prefix, targets=targets, loss_heads=heads).losses)
            else:
                terms = training_step(model, samples, STAGE_TASKS[stage], config.questions_per_scene, rng,
                                      forward=forward)
                self.next_scene += config.batch_size * processes.world_size
            loss = total_loss(terms)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], config.grad_clip)
            optimizer.step()
            step += 1
            # "loss" is the mean over the processes; the terms are process 0's own.
            record = {"step": step, "stage": stage, "loss": processes.mean(loss),
                      "seconds": time.perf_counter() - started, **{k: v.item() for k, v in terms.items()}}
            if main:
                with self.log_path.open("a") as log:
                    log.write(json.dumps(record) + "\n")
            progress(stage, record)
            last_of_stage = stage_step + 1 == stage_length
            if main and (step % config.checkpoint_every == 0 or last_of_stage or step == config.total_steps):
                self.save(step, optimizer)
        processes.barrier()
        if main:
            plot_losses(self.log_path, self.out_dir / "loss.png")
        model.eval()
        return model

    def _batches(self, start: int) -> Iterator[Any]:
        """Each step's input from ``start`` on: world scenes for the world stages, then cached prefixes."""
        config, processes = self.config, self.processes
        world_steps = sum(n for name, n in config.stages if name not in CACHED_STAGES)
        if start < world_steps:
            first = self.next_scene + processes.rank
            if config.data is None:
                stream = WorldStream(self.model.config, config.seed, first, QAConfig(), stride=processes.world_size)
            else:
                stream = ShardStream(config.data, first, stride=processes.world_size)
                if stream.info["seed"] != config.seed or not dataset_config_matches(stream.info, self.model.config):
                    raise ValueError(f"data: {config.data} holds world seed {stream.info['seed']} at image size "
                                     f"{stream.info['image_size']}; this run trains seed {config.seed} at "
                                     f"{self.model.config.image_size}")
            loader = DataLoader(stream, batch_size=config.batch_size, collate_fn=collate,
                                num_workers=config.loader_workers,
                                prefetch_factor=2 if config.loader_workers else None, persistent_workers=False)
            yield from (samples for _, samples in zip(range(start, world_steps), loader))
        if config.total_steps <= max(start, world_steps):
            return
        stages = {name for name, _ in config.stages}
        sizes = {"text": (config.text_scenes, config.text_batch_size), "plan": (config.plan_scenes, config.plan_batch_size),
                 "heads": (config.heads_scenes, config.heads_batch_size)}
        for name in stages & CACHED_STAGES:
            scenes, batch = sizes[name]
            if batch * processes.world_size > scenes:
                raise ValueError(f"{name}_scenes: {scenes} cached scenes cannot fill {processes.world_size} "
                                 f"processes × {batch} distinct scenes a step")
        count = max(sizes[name][0] for name in stages & CACHED_STAGES)
        cache = PrefixCache(self.out_dir / "prefixes")
        with torch.no_grad():  # scenes of their own (seed + 1), so the heads' readouts are as on unseen scenes
            cache.build(self.model, config.seed + 1, count, config.loader_workers, processes)
        if "heads" in stages:
            cache.build_truth(config.seed + 1, config.heads_scenes, config.loader_workers, processes,
                              boxes="objects" in config.heads_parts)
        held = cache.tensor_names(0)
        for name, wanted in (("motion", self.model.config.motion_time_bins), ("returns", self.model.config.use_voxel_returns)):
            if wanted and name not in held:
                raise ValueError(f"{cache.directory}: the prefix cache holds no {name} images, which this model's "
                                 "heads read; build it again in a new --out")
        scene_qa, scene_steps = zip(*(cache.load_records(index) for index in range(count)))
        if "text" in stages:
            counts = np.zeros(len(prompts.ACTIONS))
            for records in scene_qa[: config.text_scenes]:
                counts[[prompts.parse_action(r["answer"]) for r in records if r["task"] == "action"]] += 1
            self.action_weights = action_weights(counts)
        turns = np.array([any(r["task"] == "action" and r["answer"] in prompts.ACTIONS[1:3] for r in records)
                          for records in scene_qa[: config.plan_scenes]])
        for step in range(max(start, world_steps), config.total_steps):
            stage = self.stage_at(step)[0]
            rng = np.random.default_rng([config.seed, step, 1])
            scenes, batch = sizes[stage]
            if stage == "plan":  # half turns: the world is mostly straight driving, and turns are what is missed
                half = batch * processes.world_size // 2
                picks = np.concatenate([rng.choice(np.flatnonzero(turns), half, replace=half > turns.sum()),
                                        rng.choice(np.flatnonzero(~turns), batch * processes.world_size - half,
                                                   replace=False)])
                picks = rng.permutation(picks)
            else:
                picks = rng.choice(scenes, batch * processes.world_size, replace=False)
            picks = picks[processes.rank * batch :][:batch]
            prefix = PrefixState.concat([cache.load(int(index), self.model.device) for index in picks])
            if stage == "plan":
                yield prefix, torch.tensor([scene_steps[int(index)] for index in picks], device=self.model.device)
            elif stage == "heads":
                device = self.model.device
                labels, flow = zip(*(cache.load_truth(int(index)) for index in picks))
                boxes = ([[t.to(device) for t in cache.load_boxes(int(index))] for index in picks]
                         if "objects" in config.heads_parts else None)
                if boxes is not None and config.object_targets == "seen":
                    hit = [boxes_hit(b, prefix.returns[i]) for i, (b, _) in enumerate(boxes)]
                    boxes = [(b[keep], c[keep]) for (b, c), keep in zip(boxes, hit)]
                yield (prefix, DenseTargets(torch.stack(labels).to(device), torch.stack(flow).to(device), None,
                                            boxes=None if boxes is None else [b for b, _ in boxes],
                                            box_labels=None if boxes is None else [c for _, c in boxes]))
            else:
                yield prefix, [scene_qa[int(index)] for index in picks]

    def _forget_steps_after(self, step: int) -> None:
        """Drop log records past the checkpoint: a killed run logged steps it will now train again."""
        if not self.log_path.is_file():
            return
        lines = [line for line in self.log_path.read_text().splitlines() if line.strip()]
        kept = [line for line in lines if json.loads(line)["step"] <= step]
        if len(kept) != len(lines):
            self.log_path.write_text("".join(line + "\n" for line in kept))

    def save(self, step: int, optimizer: torch.optim.Optimizer) -> None:
        """Model, optimizer state (safetensors, never pickle) and position, written then swapped in."""
        partial = self.checkpoint_dir.with_name("checkpoint.partial")
        self.model.config.trained = True
        self.model.save_pretrained(partial)
        _save_optimizer(optimizer, self.model, partial / "optimizer.safetensors")
        (partial / "trainer_state.json").write_text(json.dumps({"step": step, "next_scene": self.next_scene}))
        if self.checkpoint_dir.exists():
            old = self.checkpoint_dir.with_name("checkpoint.old")
            self.checkpoint_dir.rename(old)
            partial.rename(self.checkpoint_dir)
            for path in old.iterdir():
                path.unlink()
            old.rmdir()
        else:
            partial.rename(self.checkpoint_dir)


def _save_optimizer(optimizer: torch.optim.Optimizer, model: DrivePI, path: Path) -> None:
    names = {id(p): n for n, p in model.named_parameters()}
    tensors = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                tensors[f"{names[id(p)]}::{key}"] = torch.as_tensor(value).detach().cpu().contiguous()
    save_file(tensors, str(path))


def _load_optimizer(optimizer: torch.optim.Optimizer, model: DrivePI, path: Path) -> None:
    if not path.is_file():
        return
    saved = load_file(str(path))
    for name, p in model.named_parameters():
        # Moments go where their parameter is; AdamW keeps its scalar step count on the CPU.
        state = {key.split("::", 1)[1]: value.to(p.device) if value.dim() else value
                 for key, value in saved.items() if key.split("::", 1)[0] == name}
        if state and p.requires_grad:
            optimizer.state[p] = state


def _progress_bar(total: int, start: int):
    """A tqdm bar with the latest losses when tqdm is installed, else one line per step on stderr."""
    try:
        from tqdm import tqdm
    except ImportError:
        def report(stage: str, record: dict) -> None:
            print(f"step {record['step']}/{total} {stage} loss {record['loss']:.3f}", file=sys.stderr, flush=True)
        return report
    bar = tqdm(total=total, initial=start, unit="step", file=sys.stderr, dynamic_ncols=True)

    def update(stage: str, record: dict) -> None:
        shown = {k: f"{record[k]:.3f}" for k in ("loss", "lm", "ground", "occ", "flow", "action") if k in record}
        bar.set_description(stage)
        bar.set_postfix(shown, refresh=False)
        bar.update(1)
    return update


def plot_losses(log_path: Path, out_path: Path) -> None:
    """Loss curves per term over the steps (smoothed), one colour band per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    if not records:
        return
    steps = np.array([r["step"] for r in records])
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for term in ("loss", "lm", "ground", "occ", "flow", "action"):
        values = np.array([r.get(term, np.nan) for r in records], dtype=float)
        if np.isfinite(values).any():
            ax.plot(steps, _smooth(values), label=term)
    for stage, colour in zip(STAGES, ("#eef", "#efe", "#fee", "#fef", "#eff", "#ffe")):
        at = steps[[r["stage"] == stage for r in records]]
        if len(at):
            ax.axvspan(at.min() - 1, at.max(), color=colour, zorder=0)
            ax.text(at.min(), ax.get_ylim()[1], stage, va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (smoothed)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def _smooth(values: np.ndarray, window: int = 15) -> np.ndarray:
    """Running mean over finite values (NaN where a term was absent stays NaN)."""
    out = np.full_like(values, np.nan)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        chunk = chunk[np.isfinite(chunk)]
        if len(chunk) and np.isfinite(values[i]):
            out[i] = chunk.mean()
    return out

