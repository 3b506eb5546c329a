"""DrivePI, the model: BEV encoder, spatial projector, Qwen2 backbone, heads, checkpoints, tokenizer.

The public names are imported lazily (PEP 562), so ``import drivepi.model.world`` or ``drivepi --help``
does not pay for torch and transformers.

Example::

    from drivepi.model import load_default
    model = load_default()
    prediction = model.predict([scene], ["What is the safe action of the ego car?"])[0]
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DrivePI": "drivepi",
    "Prediction": "drivepi",
    "PrefixState": "drivepi",
    "HeadOutputs": "drivepi",
    "DrivePIConfig": "config",
    "SamplingParams": "generation",
    "build_model": "checkpoint",
    "load_model": "checkpoint",
    "load_default": "checkpoint",
    "init_from_qwen": "checkpoint",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
