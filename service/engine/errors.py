"""Engine errors: each maps to one HTTP status in the service (see service/errors.py)."""

from __future__ import annotations


class EngineError(Exception):
    """Base of every error the engine hands back to a caller."""

    kind = "engine_error"


class Overloaded(EngineError):
    """Refused at admission: a queue is full. Retry after ``retry_after`` seconds."""

    kind = "overloaded"

    def __init__(self, message: str, retry_after: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class Draining(EngineError):
    """The engine stopped admitting work (shutting down)."""

    kind = "draining"


class DeadlineExceeded(EngineError):
    kind = "deadline_exceeded"


class Cancelled(EngineError):
    kind = "cancelled"


class SceneNotFound(EngineError):
    kind = "scene_not_found"


class BatchFailed(EngineError):
    """The batch this request ran in raised; other batches are unaffected."""

    kind = "batch_failed"
