"""The DrivePI network, checkpoints, tokenizer, synthetic world, data engine, losses and metrics.

Pure PyTorch (the world and metrics are numpy only); knows nothing of HTTP. Heavy imports are lazy,
so ``import drivepi.model.world`` does not load torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DrivePI", "DrivePIConfig", "Prediction", "load_default", "load_model"]


def __getattr__(name: str) -> Any:
    if name in ("load_default", "load_model"):
        from . import checkpoint

        return getattr(checkpoint, name)
    if name in ("DrivePI", "Prediction"):
        from . import drivepi

        return getattr(drivepi, name)
    if name == "DrivePIConfig":
        from .config import DrivePIConfig

        return DrivePIConfig
    raise AttributeError(name)
