"""What one running server holds: settings, metrics, the model and its engine, and its phase."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass, field

import torch

from drivepi.model.checkpoint import load_default, load_model
from drivepi.model.drivepi import DrivePI

from .engine import Engine, EngineConfig
from .metrics import ServiceMetrics
from .settings import Settings

log = logging.getLogger("drivepi.service")

LOADING, WARMING, READY, DRAINING, FAILED = "loading", "warming", "ready", "draining", "failed"


def resolve_device(settings: Settings) -> tuple[str, torch.dtype]:
    device = settings.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device: cuda was asked for but torch sees no CUDA device (is a CUDA build installed?)")
    names = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    dtype = names.get(settings.dtype) or (torch.bfloat16 if device == "cuda" else torch.float32)
    return device, dtype


@dataclass
class Runtime:
    settings: Settings
    metrics: ServiceMetrics = field(default_factory=ServiceMetrics)
    model: DrivePI | None = None
    engine: Engine | None = None
    phase: str = LOADING
    inflight: int = 0
    registering: dict[str, asyncio.Future] = field(default_factory=dict)  # scene id → its decode, while running
    world_slot: threading.Semaphore = field(default_factory=threading.Semaphore)  # held while generating a world scene
    started: float = field(default_factory=time.time)

    @property
    def is_ready(self) -> bool:
        return self.phase == READY and self.engine is not None and self.engine.is_alive and not self.engine.stalled_for

    def load(self) -> None:
        """Load the model and start the engine (blocking: run it in a thread)."""
        device, dtype = resolve_device(self.settings)
        model = load_model(self.settings.model, device, dtype) if self.settings.model else load_default(device, dtype)
        self.model = model
        config = model.config
        self.metrics.model_info.info({
            "preset": str(config.preset), "trained": str(bool(config.trained)).lower(),
            "device": device, "dtype": str(dtype).removeprefix("torch."),
        })
        s = self.settings
        self.engine = Engine(model, EngineConfig(
            max_batch_size=s.max_batch_size, max_batch_wait_ms=s.max_batch_wait_ms, max_running=s.max_running,
            max_queue=s.max_queue, step_token_budget=s.step_token_budget, cache_bytes=s.scene_cache_bytes,
            stall_timeout_s=s.stall_timeout_s,
        ), observer=self.metrics)
        self.engine.start()

    async def warm_up(self) -> None:
        """One generated scene through every stage, so the first user does not pay for lazy init."""
        from drivepi.clients.wire import encode_scene, scene_id
        from drivepi.model.world import generate_scene

        scene, _ = generate_scene(0)
        warm_id = "warmup-" + scene_id(encode_scene(scene))
        await asyncio.to_thread(self.engine.add_scene, warm_id, scene)
        await self.engine.occupancy(warm_id)
        await self.engine.trajectory(warm_id)
        await self.engine.answer(warm_id, "What is the safe action of the ego car?")
        self.engine.cache.delete(warm_id)

    async def drain(self) -> None:
        """Stop taking requests (readiness 503), let in-flight ones finish within the grace period, then the engine."""
        if self.phase == DRAINING:
            return
        self.phase = DRAINING
        deadline = time.monotonic() + self.settings.drain_timeout_s
        # Requests first: one in flight may still submit its next stage (the answer after the prefill it
        # waited for), which a draining engine refuses. New requests already get 503 from get_engine.
        while self.inflight > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        if self.engine is not None:
            await self.engine.drain(max(0.0, deadline - time.monotonic()))
        log.info("drained: %d requests still in flight", self.inflight)
