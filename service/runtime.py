"""What one running server holds: settings, metrics, the model and its engine, and its phase."""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import torch

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, MOVABLE_CLASSES, RANGE_MIN, VOXEL_SIZE
from drivepi.model.checkpoint import load_default, load_model
from drivepi.model.drivepi import DrivePI

from .engine import Engine, EngineClient, EngineConfig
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


# glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest: a decode step's tensors all come from the heap
TRIM_THRESHOLD_BYTES = 256 << 20  # free heap kept for the next step, not handed back and faulted in again


def tune_allocator() -> bool:
    """Keep torch's CPU tensors on glibc's heap: by default an allocation above 128 KiB is its own mmap, freed
    with munmap and page-faulted in again the next step, until glibc's adaptive threshold has grown (over
    minutes of serving, so a fresh process runs ~2× slower at first: bench/serving.py, docs/engine.md).
    Fixed thresholds reach the steady state at once, at the cost of up to 256 MiB of freed heap staying
    resident. An operator's own ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` wins (the Docker
    image sets a low one, for flat memory: docs/reliability.md). False when nothing was changed (those
    set, or a C library that is not glibc)."""
    if any(name in os.environ for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
                    and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False


def load_served_model(settings: Settings) -> DrivePI:
    device, dtype = resolve_device(settings)
    return load_model(settings.model, device, dtype) if settings.model else load_default(device, dtype)


def engine_config(settings: Settings) -> EngineConfig:
    s = settings
    return EngineConfig(max_batch_size=s.max_batch_size, max_batch_wait_ms=s.max_batch_wait_ms, max_running=s.max_running,
                        max_queue=s.max_queue, step_token_budget=s.step_token_budget, cache_bytes=s.scene_cache_bytes,
                        stall_timeout_s=s.stall_timeout_s)


def engine_client(settings: Settings, observer: ServiceMetrics | None = None) -> EngineClient:
    """An engine core process for these settings (not started). It gets them all but the secrets: it serves no
    HTTP, and it loads the model itself."""
    core_args = ["--settings", settings.model_dump_json(exclude={"api_key", "cors_origins"})]
    return EngineClient(core_args, observer=observer, stall_timeout_s=settings.stall_timeout_s)


def model_card(model: DrivePI) -> dict:
    """What ``/v1/models`` says about the served model."""
    config = model.config
    text = config.text_config
    return {
        "id": f"drivepi-{config.preset}",
        "preset": config.preset,
        "trained": bool(config.trained),
        "device": str(model.device),
        "dtype": str(model.dtype).removeprefix("torch."),
        "parameters": sum(p.numel() for p in model.parameters()),
        "llm": {"hidden_size": text.hidden_size, "layers": text.num_hidden_layers, "heads": text.num_attention_heads,
                "kv_heads": text.num_key_value_heads, "vocab_size": text.vocab_size},
        "vision_tokens": config.num_vision_tokens,
        "prefix_tokens": int(model.layout.prefix_ids.numel()),
        "grid": {"shape": list(GRID_SHAPE), "voxel_size": VOXEL_SIZE, "range_min": list(RANGE_MIN), "frame": "ego"},
        "classes": list(CLASSES),
        "free_label": FREE_LABEL,
        "trajectory": {"waypoints": 6, "dt": 0.5},
        "objects": object_card(model),
    }


def object_card(model: DrivePI) -> dict | None:
    """What the agents route serves (None: the model has no object head): the movable classes, the score from which
    a caption names an agent, and the weakest score whose boxes carry a velocity (those that fill voxels or are
    named; ``DrivePI.agents``)."""
    config = model.config
    if "objects" not in model.heads:
        return None
    return {"classes": list(MOVABLE_CLASSES), "named_from": config.object_threshold,
            "velocity_from": config.box_velocity_threshold, "calibrated_counts": config.object_count_chances is not None}


@dataclass
class Runtime:
    settings: Settings
    metrics: ServiceMetrics = field(default_factory=ServiceMetrics)
    model: DrivePI | None = None  # in this process only when the engine is (engine_process off)
    engine: Engine | EngineClient | None = None
    core_card: dict | None = None  # the model card the engine core process sent
    phase: str = LOADING
    inflight: int = 0
    registering: dict[str, asyncio.Future] = field(default_factory=dict)  # scene id → its decode, while running
    world_slot: threading.Semaphore = field(default_factory=threading.Semaphore)  # held while generating a world scene
    started: float = field(default_factory=time.time)

    @property
    def card(self) -> dict | None:
        """The served model's card, once it has loaded (here or in the engine core process)."""
        return model_card(self.model) if self.model is not None else self.core_card

    @property
    def is_ready(self) -> bool:
        return self.phase == READY and self.engine is not None and self.engine.is_alive and not self.engine.stalled_for

    def load(self) -> None:
        """Load the model and start the engine, in this process or in one of its own (blocking: run it in a thread)."""
        s = self.settings
        if s.engine_process:  # the core tunes its own allocator
            self.engine = engine_client(s, self.metrics)
            self.engine.start()
            self.core_card = self.engine.card
        else:
            tune_allocator()
            self.model = load_served_model(s)
            self.engine = Engine(self.model, engine_config(s), observer=self.metrics)
            self.engine.start()
        card = self.card
        assert card is not None
        self.metrics.model_info.info({"preset": str(card["preset"]), "trained": str(card["trained"]).lower(),
                                      "device": card["device"], "dtype": card["dtype"]})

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
        await self.engine.delete_scene(warm_id)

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
