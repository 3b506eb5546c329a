"""Helpers the reliability tests import (a module of its own: every folder's conftest is named conftest)."""

from __future__ import annotations

import asyncio

import httpx

QUESTION = "What is the safe action of the ego car?"


def asgi_client(app) -> httpx.AsyncClient:
    """An httpx client calling the app in process (no lifespan: the ``app_runtime`` fixture did its work)."""
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test", timeout=60)


def run(coroutine):
    return asyncio.run(coroutine)
