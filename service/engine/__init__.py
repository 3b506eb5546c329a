"""The serving engine: batching scheduler, scene cache and the worker that owns the model (DESIGN §8)."""

from .client import EngineClient
from .config import EngineConfig
from .engine import Engine, EngineStats
from .errors import BatchFailed, Cancelled, DeadlineExceeded, Draining, EngineError, Overloaded, SceneNotFound
from .observer import EngineObserver
from .requests import TokenEvent, TokenStream

__all__ = [
    "BatchFailed", "Cancelled", "DeadlineExceeded", "Draining", "Engine", "EngineClient", "EngineConfig", "EngineError",
    "EngineObserver", "EngineStats", "Overloaded", "SceneNotFound", "TokenEvent", "TokenStream",
]
