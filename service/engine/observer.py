"""Observability hooks: the engine reports events here; the service's Prometheus layer implements them.

Every hook is a no-op by default (as LitServe's callbacks), so the engine runs and is tested without
any metrics library, and a failing hook never breaks serving (the engine guards each call).
"""

from __future__ import annotations


class EngineObserver:
    def on_queue_time(self, kind: str, seconds: float) -> None:
        """A request of ``kind`` (prefill, heads, decode) left its queue after ``seconds``."""

    def on_batch(self, kind: str, size: int, seconds: float) -> None:
        """A batch of ``size`` ran for ``seconds`` (stage prefill, heads or decode)."""

    def on_first_token(self, seconds: float) -> None:
        """Time to first token of one answer, from submission."""

    def on_inter_token(self, seconds: float) -> None:
        """Gap between consecutive tokens of one answer."""

    def on_tokens(self, count: int) -> None:
        """Tokens generated (all sequences of one step)."""

    def on_rejection(self, reason: str) -> None:
        """A request refused at admission or expired (overloaded, draining, deadline)."""

    def on_cancel(self, kind: str) -> None:
        """A request cancelled by its caller (client gone)."""

    def on_cache(self, event: str) -> None:
        """Scene cache ``hit``, ``miss`` or ``eviction``."""
