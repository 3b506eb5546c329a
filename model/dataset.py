"""Training data: world scenes generated on the fly, or written once as shards and read many times.

On the fly, a loader worker runs the world generator (:class:`WorldStream`). With shards, training never
waits on it (:class:`ShardStream`, ``drivepi dataset``).

A shard is one safetensors file of ``shard_size`` training samples, each as the trainer consumes it
(preprocessed sensor tensors, the labels, the flow of its moving voxels, the trajectory
steps) with its QA records in the file's metadata. Scene ``g`` of a dataset is scene ``g`` of the world
seeded by the dataset's seed, so a run reading the shards sees exactly what a run generating on the
fly would see (tested), until it wraps around for another epoch.

Example::

    write_shards(config, "data/world", num_scenes=2000, seed=0, shard_size=64, workers=2)
    stream = ShardStream("data/world", start=0)       # then DataLoader(stream, workers=…)
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from .config import DrivePIConfig
from .preprocess import SceneBatch, preprocess
from .world import WorldConfig, generate_scene
from .world.dataengine import QAConfig, generate_qa, trajectory_steps
from .world.files import scene_seed


@dataclass
class Sample:
    """One scene's model input and targets."""

    batch: SceneBatch
    labels: torch.Tensor  # uint8 [X, Y, Z]
    flow: torch.Tensor  # float32 [X, Y, Z, 2]
    steps: torch.Tensor  # float32 [6, 2] per-step displacements
    qa: list[dict]


def world_sample(config: DrivePIConfig, seed: int, index: int, qa: QAConfig) -> Sample:
    """Scene ``index`` of the world seeded by ``seed``, with QA from its own rng."""
    scene_rng_seed = scene_seed(seed, index)
    scene, truth = generate_scene(scene_rng_seed, WorldConfig(), name=f"train_{index:06d}")
    records = generate_qa(truth, np.random.default_rng(scene_rng_seed), qa)
    return Sample(preprocess([scene], config), torch.from_numpy(truth.labels), torch.from_numpy(truth.flow),
                  torch.tensor(trajectory_steps(truth.trajectory)), records)


def world_truth(seed: int, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occupancy labels uint8 [X, Y, Z], flow float32 [X, Y, Z, 2], agent boxes float32 [M, 9] and their classes
    uint8 [M] of scene ``index`` (cameras not rendered: the world and the LiDAR draw from their own streams, so
    the truth is :func:`world_sample`'s)."""
    _, truth = generate_scene(scene_seed(seed, index), WorldConfig(with_cameras=False))
    return (torch.from_numpy(truth.labels), torch.from_numpy(truth.flow), torch.from_numpy(truth.boxes),
            torch.from_numpy(truth.box_labels))


class TruthIndices(Dataset):
    """The world's ground truth at given indices (map-style, for a loader with workers)."""

    def __init__(self, seed: int, indices: list[int]) -> None:
        self.seed, self.indices = seed, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> tuple[int, dict[str, torch.Tensor]]:
        torch.set_num_threads(1)
        index = self.indices[position]
        return index, truth_tensors(*world_truth(self.seed, index))


def process_indices(start: int, stride: int) -> Iterator[int]:
    """Scene indices ``start, start+stride, …`` as this loader worker's share (each worker every W-th of them)."""
    info = get_worker_info()
    workers, worker = (info.num_workers, info.id) if info is not None else (1, 0)
    torch.set_num_threads(1)
    return itertools.count(start + worker * stride, workers * stride)


class WorldStream(IterableDataset):
    """Scenes ``start, start+stride, start+2·stride, …`` of the world seeded by ``seed``.

    With ``stride`` = the number of training processes and ``start`` = first scene + rank, every
    process draws its own scenes; the loader's workers split the process's scenes between them.
    """

    def __init__(self, config: DrivePIConfig, seed: int, start: int, qa: QAConfig, stride: int = 1) -> None:
        self.config, self.seed, self.start, self.qa, self.stride = config, seed, start, qa, stride

    def __iter__(self) -> Iterator[Sample]:
        return (world_sample(self.config, self.seed, index, self.qa) for index in process_indices(self.start, self.stride))


class SceneIndices(Dataset):
    """The world's scenes at given indices (map-style, for a loader with workers)."""

    def __init__(self, config: DrivePIConfig, seed: int, indices: list[int], qa: QAConfig) -> None:
        self.config, self.seed, self.indices, self.qa = config, seed, indices, qa

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> tuple[int, Sample]:
        torch.set_num_threads(1)
        index = self.indices[position]
        return index, world_sample(self.config, self.seed, index, self.qa)


INFO = "dataset.json"
BATCH_FIELDS = ("points", "intrinsics", "cam_to_ego", "camera_mask", "ego", "ego_mask", "command")


def truth_tensors(labels: torch.Tensor, flow: torch.Tensor, boxes: torch.Tensor | None = None,
                  box_labels: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Labels [X, Y, Z] and flow [X, Y, Z, 2] as stored (the flow only where it moves), with the agent boxes when given."""
    moving = flow.abs().sum(dim=-1).flatten().nonzero().flatten()
    tensors = {"labels": labels, "flow_index": moving.to(torch.int32), "flow_values": flow.reshape(-1, 2)[moving]}
    if boxes is not None and box_labels is not None:
        tensors.update(boxes=boxes, box_labels=box_labels)
    return tensors


def truth_from_tensors(labels: torch.Tensor, flow_index: torch.Tensor,
                       flow_values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of :func:`truth_tensors` for the grids: labels and the dense float32 flow."""
    flow = torch.zeros(labels.numel(), 2, dtype=torch.float32)
    flow[flow_index.long()] = flow_values
    return labels, flow.view(*labels.shape, 2)


def sample_tensors(sample: Sample, prefix: str) -> dict[str, torch.Tensor]:
    """One sample as named tensors (images are uint8 already), the flow only where it moves."""
    batch = sample.batch
    tensors = {f"{prefix}.{name}": getattr(batch, name)[0] if name != "points" else batch.points
               for name in BATCH_FIELDS}
    tensors[f"{prefix}.images"] = batch.images[0]
    tensors.update({f"{prefix}.{name}": t for name, t in truth_tensors(sample.labels, sample.flow).items()})
    tensors[f"{prefix}.steps"] = sample.steps
    return {name: t.contiguous() for name, t in tensors.items()}


def sample_from_tensors(tensors: dict[str, torch.Tensor], prefix: str, qa: list[dict]) -> Sample:
    def get(name: str) -> torch.Tensor:
        return tensors[f"{prefix}.{name}"]

    points = get("points")
    batch = SceneBatch(
        points=points, point_batch=torch.zeros(len(points), dtype=torch.long),
        images=get("images")[None],
        **{name: get(name)[None] for name in BATCH_FIELDS if name != "points"},
    )
    labels, flow = truth_from_tensors(get("labels"), get("flow_index"), get("flow_values"))
    return Sample(batch, labels, flow, get("steps"), qa)


def shard_path(directory: Path, shard: int) -> Path:
    return directory / f"shard_{shard:05d}.safetensors"


def write_shards(config: DrivePIConfig, directory: str | Path, num_scenes: int, seed: int = 0, shard_size: int = 64,
                 workers: int = 1) -> Path:
    """Generate scenes ``0 … num_scenes−1`` of the world seeded by ``seed`` into shards (skipping shards already
    written, so a killed run resumes); ``workers`` processes generate, this one writes."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    info = {"format": "drivepi.shards/1", "seed": seed, "num_scenes": num_scenes, "shard_size": shard_size,
            "image_size": config.image_size}
    info_path = directory / INFO
    if info_path.is_file() and json.loads(info_path.read_text()) != info:
        raise ValueError(f"{directory} holds another dataset ({info_path.read_text()}); use a new directory")
    info_path.write_text(json.dumps(info, indent=2))
    shards = [s for s in range(-(-num_scenes // shard_size)) if not shard_path(directory, s).is_file()]
    indices = [i for s in shards for i in range(s * shard_size, min((s + 1) * shard_size, num_scenes))]
    loader = DataLoader(SceneIndices(config, seed, indices, QAConfig()), batch_size=None, num_workers=workers,
                        prefetch_factor=4 if workers else None)
    pending: dict[str, torch.Tensor] = {}
    records: dict[str, list[dict]] = {}
    for done, (index, sample) in enumerate(loader, 1):
        pending.update(sample_tensors(sample, str(index)))
        records[str(index)] = sample.qa
        last = index == num_scenes - 1 or (index + 1) % shard_size == 0
        if last:
            path = shard_path(directory, index // shard_size)
            partial = path.with_suffix(".partial")
            save_file(pending, str(partial), metadata={"qa": json.dumps(records)})
            partial.rename(path)
            pending, records = {}, {}
        print(f"\rdataset: {done}/{len(indices)} scenes", end="", file=sys.stderr, flush=True)
    if indices:
        print(file=sys.stderr)
    return directory


class ShardStream(IterableDataset):
    """Scenes ``start, start+stride, …`` of a shard dataset, as :class:`train.WorldStream` gives them, wrapping
    around at the end (an epoch); the loader's workers split them as they do the world's."""

    def __init__(self, directory: str | Path, start: int, stride: int = 1) -> None:
        self.directory = Path(directory)
        info_path = self.directory / INFO
        if not info_path.is_file():
            raise ValueError(f"{self.directory} is not a shard dataset (no {INFO}); write one with drivepi dataset")
        self.info = json.loads(info_path.read_text())
        self.start, self.stride = start, stride
        self._records: tuple[int, dict] = (-1, {})
        missing = [s for s in range(-(-self.info["num_scenes"] // self.info["shard_size"]))
                   if not shard_path(self.directory, s).is_file()]
        if missing:
            raise ValueError(f"{self.directory}: shards {missing[:5]} are missing; finish it with drivepi dataset")

    def __len__(self) -> int:
        return self.info["num_scenes"]

    def __iter__(self) -> Iterator[Sample]:
        return (self.sample(index % len(self)) for index in process_indices(self.start, self.stride))

    def sample(self, index: int) -> Sample:
        shard = index // self.info["shard_size"]
        prefix = str(index)
        with safe_open(str(shard_path(self.directory, shard)), framework="pt") as handle:
            if self._records[0] != shard:  # a shard's QA is one JSON document: parse it once per shard
                self._records = (shard, json.loads(handle.metadata()["qa"]))
            tensors = {name: handle.get_tensor(name) for name in handle.keys() if name.split(".", 1)[0] == prefix}
        return sample_from_tensors(tensors, prefix, self._records[1][prefix])


def scenes_per_second(stream: IterableDataset, count: int, workers: int) -> float:
    """How fast a training loader gets ``count`` scenes from ``stream`` with ``workers`` processes."""
    loader = DataLoader(stream, batch_size=None, num_workers=workers, prefetch_factor=4 if workers else None)
    iterator = iter(loader)
    next(iterator)  # the workers' start-up is not the data path
    started = time.perf_counter()
    for _ in range(count):
        next(iterator)
    return count / (time.perf_counter() - started)


def dataset_config_matches(info: dict, config: DrivePIConfig) -> bool:
    """Whether shards were preprocessed for this model's image size (the one preprocessing choice they fix)."""
    return list(info["image_size"]) == list(config.image_size)


