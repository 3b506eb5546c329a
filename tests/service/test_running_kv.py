"""The running sequences' KV store alone: rows written in place, pads masked, prefixes shared, one row moved
when one leaves."""

from __future__ import annotations

import torch
from transformers import DynamicCache

from drivepi.model.drivepi import PrefixState
from drivepi.service.engine.kv import RunningKV

LAYERS, HEADS, DIM, PREFIX = 2, 2, 4, 3


def scene_prefix(fill: float) -> PrefixState:
    kv = [torch.full((1, HEADS, PREFIX, DIM), fill) for _ in range(LAYERS)]
    zero = torch.zeros(1)
    return PrefixState(kv, [k * 10 for k in kv], torch.zeros(1, 1, 1), torch.zeros(1, 5), zero.bool(), zero.long())


def joiners(prefixes: list[PrefixState], lengths: list[int], fill: float) -> tuple[DynamicCache, torch.Tensor]:
    """A joiners' cache of their questions alone (``DrivePI.start_answers`` reads the prefixes in place):
    right-padded, row r's tokens fill + r, its pads -1."""
    width = max(lengths)
    keys = torch.full((len(prefixes), HEADS, width, DIM), -1.0)
    for row, length in enumerate(lengths):
        keys[row, :, :length] = fill + row
    real = torch.arange(width)[None] < torch.tensor(lengths)[:, None]
    return DynamicCache(ddp_cache_data=[(keys.clone(), keys.clone() * 10) for _ in range(LAYERS)]), real


def decode_step(kv: RunningKV, value: float, prefixes: list[PrefixState]):
    """One step writing ``value`` for every row: the keys attention sees, the mask, positions and prefixes."""
    cache, mask, positions, shared = kv.step_cache(prefixes)
    new = torch.full((kv.size, HEADS, 1, DIM), value)
    seen = [cache.update(new, new * 10, layer)[0] for layer in range(LAYERS)][0]
    kv.advance()
    return seen, mask, positions, shared


def test_a_step_writes_each_row_at_its_own_length_in_place_masks_pads_and_shares_prefixes():
    kv = RunningKV()
    a, b = scene_prefix(0.5), scene_prefix(0.25)
    kv.add(*joiners([a, b, a], [3, 5, 4], fill=1.0), PREFIX)
    storage = kv.keys[0].data_ptr()
    seen, mask, positions, shared = decode_step(kv, 7.0, [a, b, a])
    assert kv.keys[0].data_ptr() == storage  # no copy of the store
    assert positions[:, 0].tolist() == [PREFIX + 3, PREFIX + 5, PREFIX + 4]  # real tokens: the pads do not count
    # The rows hold their own tokens only (the prefixes stay with the scenes), the new one at their own length.
    assert seen.shape == (3, HEADS, 6, DIM)
    assert seen[0, 0, :, 0].tolist() == [1, 1, 1, -1, -1, 7] and seen[1, 0, :, 0].tolist() == [2, 2, 2, 2, 2, 7]
    assert mask[:, 0, 0].tolist()[0] == [True, True, True, False, False, True]
    assert kv.values[1][0, 0, 5, 0] == 70.0  # every layer, keys and values
    # Each scene's prefix once, stacked, with the rows that read it (b's one row padded to the group size).
    assert shared.slots.tolist() == [[0, 2], [1, 1]] and shared.place.tolist() == [0, 2, 1]
    assert torch.equal(shared.keys[0][0], a.keys[0][0]) and torch.equal(shared.values[1][1], b.values[1][0])
    # The stack is kept while the rows' scenes stay as they are.
    assert decode_step(kv, 8.0, [a, b, a])[3] is shared


def test_joining_and_leaving_move_single_rows_and_keep_the_others():
    kv = RunningKV()
    a, b = scene_prefix(0.5), scene_prefix(0.25)
    kv.add(*joiners([a, a, b], [2, 2, 2], fill=1.0), PREFIX)  # rows hold 1, 2, 3
    decode_step(kv, 9.0, [a, a, b])
    kv.add(*joiners([b], [4], fill=5.0), PREFIX)  # a longer joiner: row 3 holds 5
    assert kv.lengths[: kv.size].tolist() == [3, 3, 3, 4]
    order = kv.keep([1, 2, 3])  # row 0 leaves: the last row takes its place
    prefixes = [[a, a, b, b][row] for row in order]  # the caller's rows follow the same order
    assert order == [3, 1, 2] and kv.size == 3 and prefixes == [b, a, b]
    assert [kv.keys[0][row, 0, 0, 0].item() for row in range(3)] == [5.0, 2.0, 3.0]
    assert kv.lengths[:3].tolist() == [4, 3, 3] and kv.positions[:3].tolist() == [PREFIX + 4, PREFIX + 3, PREFIX + 3]
    seen, mask, _, shared = decode_step(kv, 8.0, prefixes)
    assert seen[0, 0, :, 0].tolist() == [5, 5, 5, 5, 8] and seen[1, 0, :, 0].tolist()[:4] == [2, 2, 9, 8]
    assert mask[1, 0, 0].tolist() == [True, True, True, True, False]
    assert shared.slots.tolist() == [[0, 2], [1, 1]]  # rebuilt for rows b, a, b: b's prefix first
    assert torch.equal(shared.keys[0][0], b.keys[0][0]) and torch.equal(shared.keys[0][1], a.keys[0][0])
    assert kv.keep([]) == [] and kv.size == 0 and kv.nbytes == 0  # an idle engine holds no KV


def test_the_store_grows_by_rows_and_column_blocks_keeping_its_contents():
    kv = RunningKV()
    a = scene_prefix(0.5)
    long = RunningKV.column_block - 1
    kv.add(*joiners([a], [long], fill=1.0), PREFIX)
    for _ in range(3):
        decode_step(kv, 2.0, [a])  # past the first block of columns
    for _ in range(5):
        kv.add(*joiners([a], [1], fill=3.0), PREFIX)  # past the first rows
    assert kv.valid.shape[0] >= 6 and kv.valid.shape[1] == 2 * RunningKV.column_block
    row = kv.keys[0][0, 0, :, 0]
    assert (row[:long] == 1).all() and (row[long : long + 3] == 2).all()
    assert kv.lengths[: kv.size].tolist() == [long + 3] + [1] * 5
