"""Attention for rows that share a scene's prefix (cascade attention) — decode steps and joiners'
question forwards — as a transformers attention function.

Every answer on a scene starts with the same 503-token prefix. Batched as separate rows, a decode step
reads that prefix's KV once per row, and on a CPU the step is bound by those reads (attention was 55 %
of an 11 ms 32-row step). Here a step gets the prefixes once (:class:`SharedPrefix`: each scene's KV and
the rows that read it) and the rows' own tokens as the usual key/value: attention is computed over the
two parts apart — the prefix with every row of its scene as one matrix product — and merged by their
log-sum-exp, which gives the softmax over the whole row exactly (to float rounding). A joiners' question
forward is the same with several queries per row: each reads the whole prefix and, causally, its own
tokens (so no joiner copies its scene's prefix KV to extend it). transformers calls
the function for every attention layer; without a ``shared_prefix`` it is transformers' SDPA path.

The scenes' prefixes are stacked, so one batched product per layer serves every scene: per scene, a
step of 4 scenes spent more in ~20 small ops' dispatch (and the GIL the event loop wants) than in their
arithmetic. FlashInfer's cascade attention and SGLang's shared-prefix decoding do this on GPUs with fused
kernels; no kernel here: a few batched matmuls, which is what this CPU needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from transformers import AttentionInterface, AttentionMaskInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import sdpa_mask

ATTENTION = "drivepi_sdpa"  # the model's attention implementation: SDPA, plus shared prefixes at decode


@dataclass
class SharedPrefix:
    """The prefixes a step's rows read, stacked so that one matrix product serves every scene.

    Rows are cut into groups of one size, each group's rows all on one scene: per layer ``keys`` and
    ``values`` hold each group's scene KV [groups, kv_heads, P, head_dim] (float32), ``slots`` [groups, size]
    the rows of each group (a short group repeats its last row), ``place`` [B] each row's index in
    ``slots`` flattened. Build it with :meth:`build`.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    slots: torch.Tensor
    place: torch.Tensor

    @classmethod
    def build(cls, keys: list[list[torch.Tensor]], values: list[list[torch.Tensor]],
              rows: list[list[int]]) -> SharedPrefix:
        """From each scene's KV per layer ([1, kv_heads, P, head_dim]) and the rows that read it (every row
        reads exactly one scene, all of the same length P)."""
        size = group_size([len(r) for r in rows])
        groups = [(scene, scene_rows[start : start + size]) for scene, scene_rows in enumerate(rows)
                  for start in range(0, len(scene_rows), size)]
        device = keys[0][0].device
        slots = torch.tensor([chunk + chunk[-1:] * (size - len(chunk)) for _, chunk in groups], device=device)
        place = torch.empty(sum(len(r) for r in rows), dtype=torch.long)
        for index, (_, chunk) in enumerate(groups):
            place[chunk] = torch.arange(index * size, index * size + len(chunk))

        def stacked(per_scene: list[list[torch.Tensor]]) -> list[torch.Tensor]:
            layers = [[per_scene[scene][layer] for scene, _ in groups] for layer in range(len(per_scene[0]))]
            return [(parts[0] if len(parts) == 1 else torch.cat(parts)).float() for parts in layers]

        return cls(stacked(keys), stacked(values), slots, place.to(device))

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (*self.keys, *self.values))


def group_size(counts: list[int]) -> int:
    """The group size for scenes read by ``counts`` rows: each group reads its scene's KV once and computes
    ``size`` rows against it, padded or not, so a step costs about groups + slots; the size minimising that
    (one group per scene when their counts are even, smaller groups when one scene holds most rows); of equal
    costs the largest, which copies the fewest prefixes."""
    return min(range(1, max(counts) + 1), key=lambda size: (sum(-(-n // size) * (1 + size) for n in counts), -size))


def _partial(scores: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(max, sum of exp, unnormalised output) of one part of a softmax attention."""
    top = scores.amax(dim=-1, keepdim=True)
    weights = torch.exp(scores - top)
    return top, weights.sum(dim=-1, keepdim=True), torch.matmul(weights, values)


def shared_prefix_attention(module: torch.nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                            attention_mask: torch.Tensor | None, dropout: float = 0.0, scaling: float | None = None,
                            shared_prefix: SharedPrefix | None = None, **kwargs) -> tuple[torch.Tensor, None]:
    """``query`` [B, H, L, D]; ``key``/``value`` [B, kv_heads, W, D] the rows' own tokens after the prefix, with
    ``attention_mask`` [B, 1, L, W] (True: attend; every query attends all of its prefix). Output [B, L, H, D],
    as transformers' functions give."""
    if shared_prefix is None:
        return sdpa_attention_forward(module, query, key, value, attention_mask, dropout=dropout, scaling=scaling,
                                      **kwargs)
    batch, heads, length, dim = query.shape
    groups = key.shape[1]
    scale = dim ** -0.5 if scaling is None else scaling
    # Head h reads KV head h // (heads / groups), as transformers' repeat_kv lays them out.
    q = query.float().reshape(batch, groups, heads // groups * length, dim) * scale
    own = torch.matmul(q, key.float().transpose(-1, -2))  # (B, kv, G·L, W)
    # Query (h, l) of a row sits at h·L + l of its KV head's G·L queries: its mask row is l's.
    mask = attention_mask[:, :, None].expand(-1, -1, heads // groups, -1, -1).reshape(batch, 1, -1, key.shape[2])
    own = own.masked_fill(~mask, float("-inf"))
    top_own, sum_own, out_own = _partial(own, value.float())
    layer, slots = module.layer_idx, shared_prefix.slots
    groups_n, size = slots.shape
    # Every group's rows against its scene's prefix in one batched product: (groups, kv, size·G·L, P).
    grouped = q[slots].transpose(1, 2).reshape(groups_n, groups, size * q.shape[2], dim)
    scores = torch.matmul(grouped, shared_prefix.keys[layer].transpose(-1, -2))
    parts = _partial(scores, shared_prefix.values[layer])

    def by_row(part: torch.Tensor) -> torch.Tensor:
        ungrouped = part.view(groups_n, groups, size, q.shape[2], -1).transpose(1, 2)
        return ungrouped.reshape(groups_n * size, groups, q.shape[2], -1)[shared_prefix.place]

    top_pre, sum_pre, out_pre = (by_row(part) for part in parts)
    top = torch.maximum(top_own, top_pre)
    own_scale, pre_scale = torch.exp(top_own - top), torch.exp(top_pre - top)
    out = (out_own * own_scale + out_pre * pre_scale) / (sum_own * own_scale + sum_pre * pre_scale)
    out = out.to(query.dtype).reshape(batch, heads, length, dim)
    return out.transpose(1, 2).contiguous(), None


AttentionInterface.register(ATTENTION, shared_prefix_attention)
AttentionMaskInterface.register(ATTENTION, sdpa_mask)
