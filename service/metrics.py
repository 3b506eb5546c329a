"""Prometheus metrics (prefix ``drivepi_``), in a registry of the app's own (so tests can build many apps).

:class:`ServiceMetrics` is also the engine's observer: the engine reports stage timings, batch sizes,
TTFT, inter-token latency, cache events and rejections through it.

Every label value comes from a closed set written here (methods, route templates, statuses, stages,
reasons): nothing a client sends becomes a label, so the number of series is bounded whatever arrives.
The registry also carries the process's own metrics (``process_*``: CPU, RSS, open file descriptors)
and the Python platform's, and no ``*_created`` series.
"""

from __future__ import annotations

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    PlatformCollector,
    ProcessCollector,
    disable_created_metrics,
    generate_latest,
)

from drivepi.model.generation import FINISH_EOS, FINISH_LENGTH, FINISH_STOP

from .engine import EngineObserver, EngineStats

# Buckets fitted to what this service sees: milliseconds for a decode step, seconds for a CPU prefill.
_FAST = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
_SLOW = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_BATCH = (1, 2, 4, 8, 16, 32, 64, 128)

# The closed sets label values come from; anything else is counted as "other".
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
FINISH_REASONS = frozenset({FINISH_EOS, FINISH_STOP, FINISH_LENGTH})


class ServiceMetrics(EngineObserver):
    def __init__(self) -> None:
        # A _created series per counter and histogram doubles the series for a timestamp nobody graphs.
        # (The library's switch is process-wide; every registry here wants it off.)
        disable_created_metrics()
        self.registry = CollectorRegistry()
        r = self.registry
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        self.requests = Counter("drivepi_requests", "HTTP requests served", ["endpoint", "status"], registry=r)
        self.request_duration = Histogram("drivepi_request_duration_seconds", "HTTP request duration", ["endpoint"],
                                          buckets=_SLOW, registry=r)
        self.preprocess = Histogram("drivepi_preprocess_seconds", "scene decode, validation and preprocessing",
                                    buckets=_SLOW, registry=r)
        self.queue_time = Histogram("drivepi_queue_time_seconds", "time waiting for the worker", ["stage"],
                                    buckets=_SLOW, registry=r)
        self.batch_duration = Histogram("drivepi_batch_duration_seconds", "time of one batch on the worker", ["stage"],
                                        buckets=_SLOW, registry=r)
        self.batch_size = Histogram("drivepi_batch_size", "requests per batch", ["stage"], buckets=_BATCH, registry=r)
        self.queue_depth = Gauge("drivepi_queue_depth", "requests waiting", ["queue"], registry=r)
        self.running = Gauge("drivepi_running_sequences", "answers in the decode batch", registry=r)
        self.ttft = Histogram("drivepi_time_to_first_token_seconds", "time to first token", buckets=_SLOW, registry=r)
        self.itl = Histogram("drivepi_inter_token_latency_seconds", "time between tokens", buckets=_FAST, registry=r)
        self.tokens = Counter("drivepi_generated_tokens", "tokens sampled, each answer's end-of-answer token included", registry=r)
        self.prompt_tokens = Counter("drivepi_prompt_tokens", "prompt tokens (scene prefix and question) of finished answers",
                                     registry=r)
        self.answers = Counter("drivepi_answers", "finished answers by finish reason", ["finish_reason"], registry=r)
        self.cache_bytes = Gauge("drivepi_scene_cache_bytes", "bytes held by the scene cache", registry=r)
        self.cache_scenes = Gauge("drivepi_scene_cache_scenes", "scenes held by the scene cache", registry=r)
        self.cache_events = {
            event: Counter(f"drivepi_scene_cache_{name}", f"scene cache {name}", registry=r)
            for event, name in (("hit", "hits"), ("miss", "misses"), ("eviction", "evictions"))
        }
        self.rejections = Counter("drivepi_rejections", "requests refused or expired", ["reason"], registry=r)
        self.cancellations = Counter("drivepi_cancellations", "requests cancelled by the client", ["kind"], registry=r)
        self.model_info = Info("drivepi_model", "the loaded model", registry=r)

    # ---------------------------------------------------------------------- the service's own events

    def on_request(self, method: str, route: str | None, status: int, seconds: float) -> None:
        """One HTTP request: ``route`` is the matched route's template (None when no route matched)."""
        endpoint = f"{method if method in METHODS else 'OTHER'} {route or 'unmatched'}"
        self.requests.labels(endpoint, str(status) if 100 <= status <= 599 else "other").inc()
        self.request_duration.labels(endpoint).observe(seconds)

    def on_answer(self, prompt_tokens: int, finish_reason: str) -> None:
        self.prompt_tokens.inc(prompt_tokens)
        self.answers.labels(finish_reason if finish_reason in FINISH_REASONS else "other").inc()

    # ---------------------------------------------------------------------- engine observer hooks

    def on_queue_time(self, kind: str, seconds: float) -> None:
        self.queue_time.labels(kind).observe(seconds)

    def on_batch(self, kind: str, size: int, seconds: float) -> None:
        self.batch_size.labels(kind).observe(size)
        self.batch_duration.labels(kind).observe(seconds)

    def on_first_token(self, seconds: float) -> None:
        self.ttft.observe(seconds)

    def on_inter_token(self, seconds: float) -> None:
        self.itl.observe(seconds)

    def on_tokens(self, count: int) -> None:
        self.tokens.inc(count)

    def on_rejection(self, reason: str) -> None:
        self.rejections.labels(reason).inc()

    def on_cancel(self, kind: str) -> None:
        self.cancellations.labels(kind).inc()

    def on_cache(self, event: str) -> None:
        self.cache_events[event].inc()

    # ---------------------------------------------------------------------- exposition

    def render(self, stats: EngineStats | None) -> bytes:
        """Prometheus text format; gauges are read from the engine at scrape time."""
        if stats is not None:
            for queue, depth in stats.queue_depths.items():
                self.queue_depth.labels(queue).set(depth)
            self.running.set(stats.running)
            self.cache_bytes.set(stats.cache_bytes)
            self.cache_scenes.set(stats.cache_entries)
        return generate_latest(self.registry)
