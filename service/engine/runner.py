"""The model runner: executes what the scheduler chose, on the worker thread that owns the model.

Decode keeps one batched KV cache for all running sequences, left-padded to a common length with an
attention mask, so sequences of different lengths step together (position ids carry each one's true
length). Joining pads and concatenates; leaving selects the remaining rows. Paged attention would
avoid those copies; on a CPU with a tiny model they are cheap next to a forward (docs/engine.md).
"""

from __future__ import annotations

import numpy as np
import torch
from transformers import DynamicCache

from drivepi.model.drivepi import DrivePI, PrefixState
from drivepi.model.generation import plan_seed
from drivepi.model.grounding import RowFacts
from drivepi.model.preprocess import SceneBatch

from .requests import HeadsItem, PrefillItem, Sequence


class DecodeBatch:
    """The running sequences and their batched, left-padded KV cache."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.sequences: list[Sequence] = []
        self.keys: list[torch.Tensor] = []  # per layer [B, kv_heads, L, head_dim]
        self.values: list[torch.Tensor] = []
        self.mask = torch.zeros(0, 0, dtype=torch.long)  # [B, L], 1 where a real token sits

    def __len__(self) -> int:
        return len(self.sequences)

    @property
    def length(self) -> int:
        return self.mask.shape[1]

    def add(self, sequence: Sequence, cache: DynamicCache) -> None:
        keys = [layer.keys for layer in cache.layers]
        values = [layer.values for layer in cache.layers]
        new_length = keys[0].shape[2]
        if not self.sequences:
            self.keys, self.values = keys, values
            self.mask = torch.ones(1, new_length, dtype=torch.long, device=keys[0].device)
        else:
            target = max(self.length, new_length)
            self.keys = [torch.cat([_pad_left(a, target), _pad_left(b, target)]) for a, b in zip(self.keys, keys)]
            self.values = [torch.cat([_pad_left(a, target), _pad_left(b, target)]) for a, b in zip(self.values, values)]
            ones = torch.ones(1, new_length, dtype=torch.long, device=self.mask.device)
            self.mask = torch.cat([_pad_left(self.mask, target, dim=1), _pad_left(ones, target, dim=1)])
        self.sequences.append(sequence)

    def keep(self, rows: list[int]) -> None:
        """Drop every sequence not in ``rows``, then trim padding columns nobody needs any more."""
        if not rows:
            self.clear()
            return
        self.sequences = [self.sequences[i] for i in rows]
        index = torch.tensor(rows, device=self.mask.device)
        self.mask = self.mask.index_select(0, index)
        first_used = int((self.mask.sum(dim=0) > 0).nonzero()[0])
        self.mask = self.mask[:, first_used:]
        self.keys = [k.index_select(0, index)[:, :, first_used:] for k in self.keys]
        self.values = [v.index_select(0, index)[:, :, first_used:] for v in self.values]

    def step(self, model: DrivePI) -> torch.Tensor:
        """Feed every sequence its last token; next-token logits [B, V]."""
        device = self.mask.device
        tokens = torch.tensor([[s.last_token] for s in self.sequences], device=device)  # (B, 1)
        positions = self.mask.sum(dim=1, keepdim=True)  # (B, 1) true length = next position
        self.mask = torch.cat([self.mask, torch.ones(len(self), 1, dtype=torch.long, device=device)], dim=1)
        cache = DynamicCache(ddp_cache_data=list(zip(self.keys, self.values)))
        context = None if self.sequences[0].context is None else torch.stack([s.context for s in self.sequences])
        logits = model.decode_tokens(tokens, cache, attention_mask=self.mask, position_ids=positions, context=context)
        self.keys = [layer.keys for layer in cache.layers]
        self.values = [layer.values for layer in cache.layers]
        return logits


def _pad_left(tensor: torch.Tensor, length: int, dim: int = 2) -> torch.Tensor:
    missing = length - tensor.shape[dim]
    if missing == 0:
        return tensor
    shape = list(tensor.shape)
    shape[dim] = missing
    return torch.cat([tensor.new_zeros(shape), tensor], dim=dim)


class ModelRunner:
    """Runs prefill, heads and decode work on the model; knows nothing of queues or HTTP."""

    def __init__(self, model: DrivePI) -> None:
        self.model = model

    @torch.inference_mode()
    def prefill(self, items: list[PrefillItem]) -> list[PrefixState]:
        """One batched prefix forward for distinct scenes; one single-scene state each."""
        batch = SceneBatch.collate([item.batch for item in items])
        state = self.model.encode(batch)
        return [state.select(i) for i in range(len(items))]

    @torch.inference_mode()
    def dense_heads(self, items: list[HeadsItem]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Occupancy and flow for several scenes in one batch."""
        prefix = PrefixState.concat([item.prefix for item in items])
        labels, flow = self.model.dense_heads(prefix)
        labels_np, flow_np = labels.cpu().numpy(), flow.to(torch.float16).cpu().numpy()
        return [(labels_np[i], flow_np[i]) for i in range(len(items))]

    @torch.inference_mode()
    def plan(self, item: HeadsItem) -> np.ndarray:
        """Trajectory samples [S, 6, 2] for one request (its own seed, so not batched with others)."""
        return self.model.plan(item.prefix, item.num_samples, item.seed)[0].float().cpu().numpy()

    @torch.inference_mode()
    def start(self, sequence: Sequence) -> tuple[DynamicCache, torch.Tensor, RowFacts]:
        """The question's forward over a copy of its scene's prefix KV: the cache, first-token logits [V] and
        what the heads say about the question (for the numbers they write into the answer); the answer's
        context goes on the sequence, for its decode steps."""
        cache = sequence.prefix.cache()
        logits, facts = self.model.start_answer(sequence.prefix, sequence.question_ids, cache,
                                                plan_seed(sequence.params))
        sequence.context = None if facts.context is None else facts.context[0]
        return cache, logits, facts.row(0)

    @torch.inference_mode()
    def decode(self, batch: DecodeBatch) -> torch.Tensor:
        return batch.step(self.model)
