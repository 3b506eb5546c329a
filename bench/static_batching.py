"""The baseline a user would write without a serving engine: static batches of transformers ``generate()``.

``bench/load.py --workload data-engine --compare-static`` replays its request plan (the same arrival
times, questions and lengths as the HTTP run) through :class:`StaticBatcher`, in the client process
after the server has stopped. One loop, oldest request first:

- an upload is encoded alone (``preprocess`` + ``DrivePI.encode``: the scene's prefill);
- otherwise up to ``batch_size`` waiting questions make one batch: each scene's cached prefix KV
  (encoded before the clock starts, like the server's pool) concatenated along the batch, the
  grounded question embeddings left-padded after it with an attention mask (position ids follow the
  mask, so each row's question continues its prefix), and one greedy ``generate()`` of the batch's
  longest ``max_new_tokens`` on the ``Qwen2ForCausalLM`` sharing DrivePI's LLM weights.

Attribution: a streamer stamps the time generate() hands out each step's tokens. A request's k-th token
is the batch's k-th step, so its TTFT is the first step's stamp minus its arrival (queueing included)
and its ITLs the gaps between the stamps of its own tokens; it finishes (E2E) when generate() returns,
since only then does the caller have its answer. Steps past a request's own length are computed and
thrown away. No HTTP, no wire decoding: the baseline gets that for free.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np
import torch
from stock_generate import continue_prefix, question_embeddings, transformers_llm
from transformers.generation.streamers import BaseStreamer

from drivepi.clients.wire import Scene
from drivepi.model import DrivePI
from drivepi.model.drivepi import PrefixState
from drivepi.model.preprocess import preprocess


class Planned(Protocol):
    """What the baseline reads of a planned request (bench/load.py's frozen ``PlannedRequest``)."""

    @property
    def at(self) -> float: ...  # seconds after the start

    @property
    def kind(self) -> str: ...  # "upload" or a data-engine task

    @property
    def scene(self) -> int: ...  # questions: index into the pool of cached scenes

    @property
    def question(self) -> str: ...

    @property
    def max_new_tokens(self) -> int: ...


class Served(NamedTuple):
    e2e: float  # seconds from arrival to the end
    ttft: float | None  # questions: seconds from arrival to the batch's first step
    itl: list[float]  # questions: gaps between the steps that made its own tokens
    output_tokens: int


class StepClock(BaseStreamer):
    """Stamps each step's tokens as generate() hands them out (its first ``put`` is the prompt: skipped)."""

    def __init__(self) -> None:
        self.stamps: list[float] = []
        self._prompt_seen = False

    def put(self, value: torch.Tensor) -> None:
        if self._prompt_seen:
            self.stamps.append(time.perf_counter())
        self._prompt_seen = True

    def end(self) -> None:
        pass


class StaticBatcher:
    """Serves a plan in real time with static ``generate()`` batches of at most ``batch_size``."""

    def __init__(self, model: DrivePI, pool_scenes: Sequence[Scene], upload_scenes: Sequence[Scene],
                 batch_size: int = 32) -> None:
        self.model, self.llm = model, transformers_llm(model)
        self.upload_scenes, self.batch_size = upload_scenes, batch_size
        self.prefixes = [self.encode(scene) for scene in pool_scenes]

    @torch.inference_mode()
    def encode(self, scene: Scene) -> PrefixState:
        return self.model.encode(preprocess([scene], self.model.config))

    @torch.inference_mode()
    def generate_batch(self, questions: Sequence[tuple[int, str]], max_new_tokens: int) -> list[float]:
        """One padded generate() over (pool scene, question) rows; the perf_counter stamp of each step."""
        prefixes = [self.prefixes[scene] for scene, _ in questions]
        rows = [question_embeddings(self.model, prefix, question)[0]
                for (_, question), prefix in zip(questions, prefixes)]  # [L_i, C_l] each
        length, width = prefixes[0].length, max(len(row) for row in rows)
        embeds = rows[0].new_zeros(len(rows), length + width, rows[0].shape[1])
        mask = torch.zeros(len(rows), length + width, dtype=torch.long, device=self.model.device)
        mask[:, :length] = 1
        for index, row in enumerate(rows):  # left padding: [prefix][pad][question]
            embeds[index, length + width - len(row):] = row
            mask[index, length + width - len(row):] = 1
        clock = StepClock()
        continue_prefix(self.model, self.llm, embeds, PrefixState.concat(prefixes).cache(), mask, max_new_tokens, clock)
        return clock.stamps

    def warm_up(self, question: str) -> None:
        """A small batch before the clock starts (first-call allocations)."""
        self.generate_batch([(0, question), (0, question)], 2)

    def serve(self, plan: Sequence[Planned]) -> tuple[list[Served], float]:
        """Each planned request's outcome (in plan order) and the wall time from the start to the last end."""
        arrivals = deque(sorted(range(len(plan)), key=lambda i: plan[i].at))
        waiting: list[int] = []
        served: dict[int, Served] = {}
        uploads = 0
        t0 = time.perf_counter()
        while arrivals or waiting:
            now = time.perf_counter() - t0
            while arrivals and plan[arrivals[0]].at <= now:
                waiting.append(arrivals.popleft())
            if not waiting:
                time.sleep(max(0.0, plan[arrivals[0]].at - now))
                continue
            if plan[waiting[0]].kind == "upload":
                index = waiting.pop(0)
                self.encode(self.upload_scenes[uploads % len(self.upload_scenes)])
                uploads += 1
                served[index] = Served(time.perf_counter() - t0 - plan[index].at, None, [], 0)
                continue
            batch = [i for i in waiting if plan[i].kind != "upload"][: self.batch_size]
            waiting = [i for i in waiting if i not in batch]
            stamps = self.generate_batch([(plan[i].scene, plan[i].question) for i in batch],
                                         max(plan[i].max_new_tokens for i in batch))
            stamps = [stamp - t0 for stamp in stamps]
            end = time.perf_counter() - t0
            for index in batch:
                own = stamps[: plan[index].max_new_tokens]
                served[index] = Served(end - plan[index].at, own[0] - plan[index].at, np.diff(own).tolist(), len(own))
        return [served[i] for i in range(len(plan))], time.perf_counter() - t0
