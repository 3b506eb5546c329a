"""The object head's counts, calibrated: each heatmap peak's chance of being an agent the LiDAR sees, by its score.

A caption counts a class as the sum of its peaks' chances (``heads.calibrated_counts``). The focal loss's scores
are no such chances: a world scene holds thousands of peaks scoring 0.01–0.15, and summing the 64 strongest
(``dataengine.expected_counts``) works only because the 64th scores about 0.15–0.2, a floor that moves with the
scene. The chances are measured here on world scenes of a seed that neither training nor ``drivepi eval`` uses:
every peak scoring ``COUNT_BINS[0]`` or more, strongest first, takes the nearest agent of its class the newest
sweep hits (``dataengine.seen_agents``) within 2 m and not yet taken (``metrics.objects.matched_centres``); a bin's
chance is the share of its peaks that took one, shrunk toward that bin's share over every class (a rare class's
strong bins hold a handful of peaks).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from drivepi.clients.wire import MOVABLE_CLASSES

from .drivepi import DrivePI
from .metrics.objects import matched_centres
from .preprocess import preprocess
from .world import WorldConfig, generate_scene
from .world.dataengine import seen_agents
from .world.files import scene_seed

# Score edges of the bins (a peak below the first counts nothing; 1.0 falls in the last). Peaks under 0.1 took an
# agent less than once in fifty on the calibration scenes, and counting them made no count more often right.
COUNT_BINS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)
CALIBRATION_SEED = 3000  # world seed of the calibration scenes: training runs used 0–26, tuning 2000, the eval 1000
SHRINK = 5.0  # peaks' worth of the bin's share over every class that a class's own share starts from


@torch.no_grad()
def fit_count_chances(model: DrivePI, seed: int = CALIBRATION_SEED, num_scenes: int = 200,
                      bins: tuple[float, ...] = COUNT_BINS, progress: bool = False) -> list[list[float]]:
    """[C][len(bins) − 1]: each movable class's chance, per score bin, that a peak of the object head's heatmap
    is an agent the LiDAR sees, on ``num_scenes`` world scenes of ``seed`` (``config.object_count_chances``)."""
    if "objects" not in model.heads:
        raise ValueError("the model has no object head (use_object_head) to calibrate")
    model.eval()
    head = model.heads["objects"]
    shape = (len(MOVABLE_CLASSES), len(bins) - 1)
    took, peaks = np.zeros(shape), np.zeros(shape)
    for index in range(num_scenes):
        scene, truth = generate_scene(scene_seed(seed, index), WorldConfig())
        inputs = model.head_inputs(model.encode(preprocess([scene], model.config)))
        raw = head(inputs)
        strong = int((head.peaks(raw) >= bins[0]).sum())
        found = head.decode(raw, inputs, max_objects=max(strong, 1))[0].float().cpu().numpy()
        found = found[found[:, 3] >= bins[0]]
        seen = seen_agents(truth)
        matched = matched_centres(found, truth.boxes[seen], truth.box_labels[seen])
        cell = (found[:, 2].astype(int), np.clip(np.digitize(found[:, 3], bins) - 1, 0, shape[1] - 1))
        np.add.at(took, cell, matched)
        np.add.at(peaks, cell, 1)
        if progress:
            print(f"\rcalibration: {index + 1}/{num_scenes} scenes", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    pooled = took.sum(axis=0) / np.maximum(peaks.sum(axis=0), 1)
    return ((took + SHRINK * pooled) / (peaks + SHRINK)).round(4).tolist()
