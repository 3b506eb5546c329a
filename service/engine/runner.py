"""The model runner: executes what the scheduler planned, on the lane thread that owns the work.

Decode keeps the running sequences' own KV in one store written in place, each scene's prefix read once
per step (:class:`~.kv.RunningKV`); its rows follow ``rows``, the running sequences in row order. Joiners
run their questions as one batch over their scenes' prefixes, and their rows are appended; a sequence
that ends frees its row.
"""

from __future__ import annotations

import numpy as np
import torch

from drivepi.model.drivepi import DrivePI, PrefixState
from drivepi.model.generation import plan_seed
from drivepi.model.grounding import RowFacts
from drivepi.model.preprocess import SceneBatch

from .kv import RunningKV
from .requests import OccupancyItem, PrefillItem, Sequence, TrajectoryItem
from .scene_cache import SceneMaps


class ModelRunner:
    """Runs prefill, heads, joins and decode steps on the model; knows nothing of queues or HTTP."""

    def __init__(self, model: DrivePI) -> None:
        self.model = model
        self.kv = RunningKV()
        self.rows: list[Sequence] = []  # the running sequences, in the KV store's row order

    @torch.inference_mode()
    def prefill(self, items: list[PrefillItem]) -> list[PrefixState]:
        """One batched prefix forward for distinct scenes; one single-scene state each, with what answers read
        (its head maps and agents) kept on it: computed here, on the background lane, or the first question's
        join computes them on the decode lane (~0.3 s on the tiny preset's CPU) while every stream waits."""
        batch = SceneBatch.collate([item.batch for item in items])
        state = self.model.encode(batch)
        states = [state.select(i) for i in range(len(items))]
        for single in states:
            self.model.answer_inputs(single)
        return states

    @torch.inference_mode()
    def occupancy(self, items: list[OccupancyItem]) -> list[SceneMaps]:
        """Occupancy, flow, a caption's account of the scene and the object head's agents for several scenes in one
        batch."""
        prefix = PrefixState.concat([item.prefix for item in items])
        labels, flow = self.model.dense_heads(prefix)
        labels_np, flow_np = labels.cpu().numpy(), flow.cpu().numpy()
        accounts = self.model.scene_accounts(prefix, labels_np, flow_np)
        agents, counts = self.model.objects(prefix), self.model.agent_counts(prefix)
        return [SceneMaps(labels_np[i], flow_np[i].astype(np.float16), accounts[i],
                          None if agents is None else agents[i].float().cpu().numpy(),
                          None if counts is None else counts[i].float().cpu().numpy())
                for i in range(len(items))]

    @torch.inference_mode()
    def plan(self, item: TrajectoryItem) -> np.ndarray:
        """Trajectory samples [S, 6, 2] for one request (its own seed, so not batched with others)."""
        return self.model.plan(item.prefix, item.num_samples, item.seed)[0].float().cpu().numpy()

    @torch.inference_mode()
    def join(self, sequences: list[Sequence]) -> tuple[torch.Tensor, list[RowFacts]]:
        """The joiners' questions in one forward, their rows added to the store: first-token logits [n, V] and
        what the heads say about each question; each answer's context goes on its sequence."""
        prefixes = [s.prefix for s in sequences]
        cache, real, logits, facts = self.model.start_answers(prefixes, [s.question_ids for s in sequences],
                                                              [plan_seed(s.params) for s in sequences])
        self.kv.add(cache, real, prefixes[0].length)
        self.rows += sequences
        for row, sequence in enumerate(sequences):
            sequence.context = None if facts.context is None else facts.context[row]
        return logits, [facts.row(row) for row in range(len(sequences))]

    @torch.inference_mode()
    def decode(self) -> torch.Tensor:
        """Feed every running sequence its last token; next-token logits [B, V] in ``rows`` order."""
        device = self.model.device
        tokens = torch.tensor([[s.last_token] for s in self.rows], device=device)  # (B, 1)
        cache, mask, positions, shared = self.kv.step_cache([s.prefix for s in self.rows])
        context = None if self.rows[0].context is None else torch.stack([s.context for s in self.rows])
        logits = self.model.decode_tokens(tokens, cache, attention_mask=mask, position_ids=positions, context=context,
                                          shared_prefix=shared)
        self.kv.advance()
        return logits

    @torch.inference_mode()
    def release(self, sequences: list[Sequence]) -> None:
        """Free the rows of sequences that ended."""
        ended = set(map(id, sequences))
        if not any(id(s) in ended for s in self.rows):
            return
        order = self.kv.keep([row for row, s in enumerate(self.rows) if id(s) not in ended])
        self.rows = [self.rows[row] for row in order]

    def clear(self) -> None:
        self.kv.clear()
        self.rows = []
