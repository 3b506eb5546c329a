"""Server-side engine settings (the service fills them from its Settings)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EngineConfig:
    """Server-side engine settings (the service fills them from its Settings).

    Example::

        EngineConfig(max_batch_size=8, max_batch_wait_ms=5, max_running=32, max_queue=256)
    """

    max_batch_size: int = 8  # scenes per prefill or heads batch
    max_batch_wait_ms: float = 5.0  # how long a prefill waits for company
    max_running: int = 32  # decode slots
    max_queue: int = 256  # waiting requests per queue before refusing
    step_token_budget: int = 512  # tokens per decode step: running sequences + joiners' questions
    cache_bytes: int = 1 << 30
    stall_timeout_s: float = 300.0  # a step running longer than this means a hung worker (0: never)
    # Prefill and heads on a thread of their own beside the decode loop (engine.py), so they never stall it.
    background_lane: bool = True

    def __post_init__(self) -> None:
        for name in ("max_batch_size", "max_running", "max_queue", "step_token_budget", "cache_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be at least 1")
        if self.max_batch_wait_ms < 0:
            raise ValueError("max_batch_wait_ms: must be ≥ 0")
        if self.stall_timeout_s < 0:
            raise ValueError("stall_timeout_s: must be ≥ 0")
