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

FlashInfer's cascade attention and SGLang's shared-prefix decoding do this on GPUs with fused kernels;
no kernel here: a few batched matmuls per scene, which is what this CPU needs.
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
    """The prefixes a decode step's rows read: per scene its KV per layer ([1, kv_heads, P, head_dim]) and
    its rows (long [n]); every row reads exactly one, all of the same length P."""

    keys: list[list[torch.Tensor]]
    values: list[list[torch.Tensor]]
    rows: list[torch.Tensor]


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
    top_pre, sum_pre, out_pre = torch.empty_like(top_own), torch.empty_like(sum_own), torch.empty_like(out_own)
    layer = module.layer_idx
    for keys, values, rows in zip(shared_prefix.keys, shared_prefix.values, shared_prefix.rows):
        n = len(rows)
        q_scene = q[rows].transpose(0, 1).reshape(groups, n * q.shape[2], dim)  # every row of the scene at once
        scores = torch.matmul(q_scene, keys[layer][0].float().transpose(-1, -2))  # (kv, n·G·L, P)
        top, total, out = _partial(scores, values[layer][0].float())
        top_pre[rows] = top.view(groups, n, -1, 1).transpose(0, 1)
        sum_pre[rows] = total.view(groups, n, -1, 1).transpose(0, 1)
        out_pre[rows] = out.view(groups, n, -1, dim).transpose(0, 1)
    top = torch.maximum(top_own, top_pre)
    own_scale, pre_scale = torch.exp(top_own - top), torch.exp(top_pre - top)
    out = (out_own * own_scale + out_pre * pre_scale) / (sum_own * own_scale + sum_pre * pre_scale)
    out = out.to(query.dtype).reshape(batch, heads, length, dim)
    return out.transpose(1, 2).contiguous(), None


AttentionInterface.register(ATTENTION, shared_prefix_attention)
AttentionMaskInterface.register(ATTENTION, sdpa_mask)
