"""Reading what a server sends back: Prometheus text, TGI server-sent events, error bodies; and waiting
for a condition instead of sleeping a fixed time."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable, Iterator

import httpx
from prometheus_client.parser import text_string_to_metric_families


def metrics(client: httpx.Client) -> dict[tuple[str, frozenset], float]:
    """``{(sample name, frozenset(labels)): value}`` from ``/metrics``."""
    response = client.get("/metrics")
    assert response.status_code == 200
    return {
        (sample.name, frozenset(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
    }


def metric(samples: dict[tuple[str, frozenset], float], name: str, **labels: str) -> float:
    """The sum of ``name`` over every sample whose labels include ``labels`` (0 if none)."""
    wanted = set(labels.items())
    return sum(value for (sample, have), value in samples.items() if sample == name and wanted <= have)


def sse_events(lines: Iterator[str]) -> Iterator[dict]:
    """The JSON of each ``data:`` line of a server-sent event stream."""
    for line in lines:
        if line.startswith("data:"):
            yield json.loads(line[len("data:"):])


def error_of(response: httpx.Response, status: int, field: str | None = None) -> dict:
    """Assert ``response`` is the error model with ``status`` (and a message naming ``field``)."""
    assert response.status_code == status, (response.status_code, response.text)
    assert response.headers["content-type"].startswith("application/json")
    error = response.json()["error"]
    assert set(error) == {"type", "message"} and error["type"] and error["message"]
    if field is not None:
        assert field in error["message"], error
    return error


def wait_for(condition: Callable[[], object], timeout: float = 20.0, interval: float = 0.05) -> bool:
    """Poll ``condition`` until it is true or ``timeout`` s pass; its last value as a bool."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return bool(condition())


async def until(condition: Callable[[], object], timeout: float = 20.0, interval: float = 0.01) -> bool:
    """``wait_for`` inside an event loop: polls without blocking the loop (an in-process app runs on it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        await asyncio.sleep(interval)
    return bool(condition())
