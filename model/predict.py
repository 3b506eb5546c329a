"""``predict``: everything DrivePI says about a few scenes, as numpy, in one call (no engine, no server).

Example::

    prediction = predict(load_default(), [scene], ["What is the safe action of the ego car?"])[0]
    prediction.answer, prediction.occupancy.shape, prediction.trajectory
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from drivepi.clients.wire import Scene

from .generation import DEFAULT_PLAN_SEED, SamplingParams, generate
from .preprocess import preprocess

if TYPE_CHECKING:
    from .drivepi import DrivePI


@dataclass
class Prediction:
    """Everything DrivePI says about one scene (numpy, CPU)."""

    occupancy: np.ndarray  # uint8 [200, 200, 16], free = 16
    flow: np.ndarray  # float32 [200, 200, 16, 2]
    trajectory: np.ndarray  # float32 [6, 2], cumulative (x, y) in the ego frame
    answer: str | None = None


@torch.no_grad()
def predict(model: DrivePI, scenes: Sequence[Scene], questions: Sequence[str | None] | None = None,
            max_new_tokens: int = 64) -> list[Prediction]:
    """All heads for each scene (the plan for the default seed), plus a greedy answer where a question is given."""
    questions = list(questions) if questions is not None else [None] * len(scenes)
    if len(questions) != len(scenes):
        raise ValueError("questions: give one (or None) per scene")
    prefix = model.encode(preprocess(list(scenes), model.config))
    heads = model.run_heads(prefix, seed=DEFAULT_PLAN_SEED)
    predictions = []
    for i, question in enumerate(questions):
        answer = None
        if question is not None:
            answer = generate(model, prefix.select(i), question, SamplingParams(max_new_tokens=max_new_tokens)).text
        predictions.append(Prediction(
            occupancy=heads.occupancy[i].cpu().numpy(),
            flow=heads.flow[i].cpu().numpy().astype(np.float32),
            trajectory=heads.trajectory[i, 0].cpu().numpy().astype(np.float32),
            answer=answer,
        ))
    return predictions
