"""Shared-prefix (cascade) attention equals attention over each row's whole sequence."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from transformers.integrations.sdpa_attention import repeat_kv

from drivepi.model.attention import SharedPrefix, group_size, shared_prefix_attention


@pytest.mark.parametrize("rows_of", [[[0, 2, 3], [1]], [[0, 1, 3, 4, 5, 6, 7], [2]], [[3, 1], [0, 2]]])
@pytest.mark.parametrize("length", [1, 4])  # a decode step; a joiners' question forward
def test_shared_prefix_attention_equals_full_attention_over_prefix_and_own_tokens(length, rows_of):
    generator = torch.Generator().manual_seed(0)
    heads, groups, dim, prefix_length, own_length = 6, 2, 8, 11, 5

    def randn(*shape):
        return torch.randn(*shape, generator=generator)

    scenes = [(randn(1, groups, prefix_length, dim), randn(1, groups, prefix_length, dim)) for _ in range(2)]
    batch = sum(len(rows) for rows in rows_of)
    query = randn(batch, heads, length, dim)
    own_keys, own_values = randn(batch, groups, own_length, dim), randn(batch, groups, own_length, dim)
    # Query l sits at own column own_length − length + l and sees the columns up to it (causal).
    queries_at = torch.arange(own_length - length, own_length)[:, None]
    mask = (torch.arange(own_length)[None] <= queries_at).expand(batch, 1, length, own_length).clone()
    mask[2, ..., 1:3] = False  # a joiner's pads
    module = nn.Module()
    module.layer_idx = 0
    shared = SharedPrefix.build([[k] for k, _ in scenes], [[v] for _, v in scenes], rows_of)
    out, _ = shared_prefix_attention(module, query, own_keys, own_values, mask, scaling=dim ** -0.5,
                                     shared_prefix=shared)
    assert out.shape == (batch, length, heads, dim)
    for scene, rows in enumerate(rows_of):
        for row in rows:
            keys = torch.cat([scenes[scene][0][0], own_keys[row]], dim=1)[None]
            values = torch.cat([scenes[scene][1][0], own_values[row]], dim=1)[None]
            full_mask = torch.cat([torch.ones(1, 1, length, prefix_length, dtype=torch.bool), mask[row : row + 1]], dim=-1)
            expected = nn.functional.scaled_dot_product_attention(
                query[row : row + 1], repeat_kv(keys, heads // groups), repeat_kv(values, heads // groups),
                attn_mask=full_mask, scale=dim ** -0.5)
            torch.testing.assert_close(out[row], expected[0].transpose(0, 1), atol=1e-5, rtol=1e-5)


def test_rows_are_grouped_by_scene_so_no_group_computes_many_pads():
    assert group_size([8, 8, 8, 8]) == 8  # one group per scene
    assert group_size([3, 1]) == 3  # a 2-row pad costs less than reading the first scene's prefix 3 times
    assert group_size([25, 1, 1, 1, 1, 1, 1, 1]) == 2  # not 25 rows' work for every one-row scene
