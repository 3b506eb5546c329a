"""The running sequences' KV store alone: rows written in place, pads masked, one row moved when one leaves."""

from __future__ import annotations

import torch
from transformers import DynamicCache

from drivepi.service.engine.kv import RunningKV

LAYERS, HEADS, DIM = 2, 2, 4


def joiners_cache(lengths: list[int], width: int, fill: float) -> tuple[DynamicCache, torch.Tensor]:
    """n right-padded rows of ``width`` columns; row r's real tokens hold fill + r, its pads -1."""
    keys = torch.full((len(lengths), HEADS, width, DIM), -1.0)
    for row, length in enumerate(lengths):
        keys[row, :, :length] = fill + row
    real = torch.arange(width)[None] < torch.tensor(lengths)[:, None]
    return DynamicCache(ddp_cache_data=[(keys.clone(), keys.clone() * 10) for _ in range(LAYERS)]), real


def decode_step(kv: RunningKV, value: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One step writing ``value`` for every row; the keys the attention sees and the mask."""
    cache, mask, positions = kv.step_cache()
    new = torch.full((kv.size, HEADS, 1, DIM), value)
    seen = [cache.update(new, new * 10, layer)[0] for layer in range(LAYERS)][0]
    kv.advance()
    return seen, mask, positions


def test_a_step_writes_each_row_at_its_own_length_in_place_and_masks_the_pads():
    kv = RunningKV()
    kv.add(*joiners_cache([3, 5], width=5, fill=1.0))
    storage = kv.keys[0].data_ptr()
    seen, mask, positions = decode_step(kv, 7.0)
    assert kv.keys[0].data_ptr() == storage  # no copy of the store
    assert positions[:, 0].tolist() == [3, 5]  # real tokens so far: the pads do not count
    assert seen.shape == (2, HEADS, 6, DIM)
    assert seen[0, 0, :, 0].tolist() == [1, 1, 1, -1, -1, 7] and seen[1, 0, :, 0].tolist() == [2, 2, 2, 2, 2, 7]
    assert mask[:, 0, 0].tolist() == [[True, True, True, False, False, True], [True] * 6]
    assert kv.values[1][0, 0, 5, 0] == 70.0  # every layer, keys and values


def test_joining_and_leaving_move_single_rows_and_keep_the_others():
    kv = RunningKV()
    kv.add(*joiners_cache([2, 2, 2], width=2, fill=1.0))  # rows hold 1, 2, 3
    decode_step(kv, 9.0)
    kv.add(*joiners_cache([4], width=4, fill=5.0))  # a longer joiner: row 3 holds 5
    assert kv.lengths[: kv.size].tolist() == [3, 3, 3, 4]
    order = kv.keep([1, 2, 3])  # row 0 leaves: the last row takes its place
    assert order == [3, 1, 2] and kv.size == 3
    assert [kv.keys[0][row, 0, 0, 0].item() for row in range(3)] == [5.0, 2.0, 3.0]
    assert kv.lengths[:3].tolist() == [4, 3, 3] and kv.positions[:3].tolist() == [4, 3, 3]
    seen, mask, _ = decode_step(kv, 8.0)
    assert seen[0, 0, :, 0].tolist() == [5, 5, 5, 5, 8] and seen[1, 0, :, 0].tolist()[:4] == [2, 2, 9, 8]
    assert mask[1, 0, 0].tolist() == [True, True, True, True, False]
    assert kv.keep([]) == [] and kv.size == 0 and kv.nbytes == 0  # an idle engine holds no KV


def test_the_store_grows_by_rows_and_column_blocks_keeping_its_contents():
    kv = RunningKV()
    kv.add(*joiners_cache([RunningKV.column_block - 1], width=RunningKV.column_block - 1, fill=1.0))
    for _ in range(3):
        decode_step(kv, 2.0)  # past the first block of columns
    for _ in range(5):
        kv.add(*joiners_cache([1], width=1, fill=3.0))  # past the first rows
    assert kv.valid.shape[0] >= 6 and kv.valid.shape[1] == 2 * RunningKV.column_block
    row = kv.keys[0][0, 0, :, 0]
    assert (row[: RunningKV.column_block - 1] == 1).all() and (row[RunningKV.column_block - 1 : RunningKV.column_block + 2] == 2).all()
    assert kv.lengths[: kv.size].tolist() == [RunningKV.column_block + 2] + [1] * 5
