"""Helpers the metric modules share."""

from __future__ import annotations

import math

import numpy as np

from drivepi.clients.wire import CLASSES, MOVABLE_CLASSES

MOVABLE_IDS = tuple(CLASSES.index(name) for name in MOVABLE_CLASSES)  # car … pedestrian: 0…7


def nanmean(values: np.ndarray) -> float:
    """Mean over the non-NaN entries; NaN (without numpy's all-NaN warning) when there are none."""
    values = np.asarray(values, dtype=np.float64)
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else math.nan
