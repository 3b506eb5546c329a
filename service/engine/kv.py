"""The running sequences' KV cache: each scene's prefix once, each row's own tokens written in place.

A ``DynamicCache`` grows by ``torch.cat``: every decode step copied the whole batch's KV once per layer,
and on the tiny preset at 32 running that copy was two thirds of the step. Then, with the copies gone,
the step was bound by reading the KV: every row held (and read) its own copy of its scene's 503-token
prefix. Here a row holds only what follows the prefix — its question and its answer — in one store per
layer [rows, kv_heads, columns, head_dim], from column 0, and a step writes each row's new token at that
row's own length; the prefixes stay where the scene cache keeps them (``PrefixState``), and each step's
attention reads each one once for all the rows on it (:mod:`drivepi.model.attention`), from one stack of
the running scenes' prefixes, built when the rows' scenes change (a join or a leave), not every step.
Rows grow by doubling and columns by blocks, so the store is copied only when it grows. A sequence that leaves hands its row to the last one (one row moves, not the batch).
Joiners' questions are right-padded to their longest, so a row can hold pads between its question and
its answer: ``valid`` masks them out of attention.
"""

from __future__ import annotations

import torch
from transformers import DynamicCache
from transformers.cache_utils import Cache, CacheLayerMixin

from drivepi.model.attention import SharedPrefix
from drivepi.model.drivepi import PrefixState, share_prefixes


class RunningKV:
    """The store, its rows in the decode batch's order (see the module docstring)."""

    column_block = 128

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.keys: list[torch.Tensor] = []  # per layer [rows, kv_heads, columns, head_dim]: the rows' own tokens
        self.values: list[torch.Tensor] = []
        self.valid = torch.zeros(0, 0, dtype=torch.bool)  # [rows, columns]: a real token sits there
        self.lengths = torch.zeros(0, dtype=torch.long)  # [rows]: columns used (real or pad)
        self.positions = torch.zeros(0, dtype=torch.long)  # [rows]: real tokens with the prefix, the next position
        self.size = 0  # rows in use
        # The last step's prefixes, stacked (SharedPrefix): rebuilt only when the rows' scenes change.
        self.shared: SharedPrefix | None = None
        self._shared_rows: list[PrefixState] = []

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """The store's own bytes and its stacked copy of the prefixes (they belong to the scene cache)."""
        stacked = self.shared.nbytes if self.shared is not None else 0
        return stacked + sum(t.numel() * t.element_size() for t in (*self.keys, *self.values))

    def _reserve(self, rows: int, columns: int, like: list[torch.Tensor] | None = None) -> None:
        """Grow the store (copying what it holds) to at least ``rows`` × ``columns``."""
        have_rows, have_columns = self.valid.shape
        if rows <= have_rows and columns <= have_columns:
            return
        new_rows = have_rows if rows <= have_rows else max(rows, 2 * have_rows, 4)
        new_columns = max(have_columns, -(-columns // self.column_block) * self.column_block)
        templates = like if not self.keys else self.keys
        device = templates[0].device

        def grown(old: torch.Tensor | None, template: torch.Tensor) -> torch.Tensor:
            shape = (new_rows, template.shape[1], new_columns, template.shape[3])
            new = torch.zeros(shape, dtype=template.dtype, device=device)
            if old is not None:
                new[: self.size, :, :have_columns] = old[: self.size]
            return new

        old_keys, old_values = self.keys or [None] * len(templates), self.values or [None] * len(templates)
        self.keys = [grown(old, t) for old, t in zip(old_keys, templates)]
        self.values = [grown(old, t) for old, t in zip(old_values, templates)]
        valid = torch.zeros(new_rows, new_columns, dtype=torch.bool, device=device)
        valid[: self.size, :have_columns] = self.valid[: self.size]
        self.valid = valid
        self.lengths = torch.cat([self.lengths, self.lengths.new_zeros(new_rows - have_rows)]).to(device)
        self.positions = torch.cat([self.positions, self.positions.new_zeros(new_rows - have_rows)]).to(device)

    def add(self, cache: DynamicCache, real: torch.Tensor, prefix_length: int) -> None:
        """Append rows from a joiners' cache of their questions [n, kv_heads, T, head_dim] per layer (after their
        prefixes, all ``prefix_length`` long), with which columns are real [n, T]."""
        count, width = real.shape
        keys = [layer.keys for layer in cache.layers]
        self._reserve(self.size + count, width + 1, like=keys)
        rows = slice(self.size, self.size + count)
        for store, new in zip(self.keys, keys):
            store[rows, :, :width] = new
        for store, new in zip(self.values, (layer.values for layer in cache.layers)):
            store[rows, :, :width] = new
        self.valid[rows] = False
        self.valid[rows, :width] = real
        self.lengths[rows] = width
        self.positions[rows] = prefix_length + real.sum(dim=1)
        self.size += count

    def keep(self, rows: list[int]) -> list[int]:
        """Keep only ``rows`` (indices of rows in use); returns the new row order as old row indices.

        Each row that leaves from below the new size takes a surviving row from above it: one row moves.
        """
        size = len(rows)
        if size == 0:
            self.clear()
            return []
        staying = set(rows)
        holes = [r for r in range(size) if r not in staying]
        movers = [r for r in rows if r >= size]
        order = list(range(size))
        if holes:
            for hole, mover in zip(holes, movers):
                order[hole] = mover
            to, take = torch.tensor(holes, device=self.valid.device), torch.tensor(movers, device=self.valid.device)
            for store in (*self.keys, *self.values, self.valid, self.lengths, self.positions):
                store[to] = store[take]
        self.size = size
        return order

    def step_cache(self, prefixes: list[PrefixState]) -> tuple[Cache, torch.Tensor, torch.Tensor, SharedPrefix]:
        """For one decode step over rows whose scene prefixes are ``prefixes`` (one per row, in row order): a
        cache that writes each row's token in place, the attention mask over the rows' own tokens [B, 1, 1, W],
        the new tokens' positions [B, 1] and the prefixes the rows read, each once. Call :meth:`advance` after
        the forward."""
        size = self.size
        columns = self.lengths[:size]
        width = int(columns.max()) + 1
        self._reserve(size, width)
        rows = torch.arange(size, device=columns.device)
        self.valid[rows, columns] = True
        layers = [_InPlaceLayer(k, v, rows, columns, width) for k, v in zip(self.keys, self.values)]
        if self.shared is None or len(prefixes) != len(self._shared_rows) or any(
                a is not b for a, b in zip(prefixes, self._shared_rows)):
            self.shared, self._shared_rows = share_prefixes(prefixes), list(prefixes)
        return Cache(layers=layers), self.valid[:size, None, None, :width], self.positions[:size, None].clone(), self.shared

    def advance(self) -> None:
        self.lengths[: self.size] += 1
        self.positions[: self.size] += 1


class _InPlaceLayer(CacheLayerMixin):
    """One layer for one decode step: ``update`` writes row r's key and value at column ``columns[r]`` and
    returns views of the store's first ``width`` columns (no copy)."""

    is_sliding = False

    def __init__(self, keys: torch.Tensor, values: torch.Tensor, rows: torch.Tensor, columns: torch.Tensor,
                 width: int) -> None:
        super().__init__()
        self.store_keys, self.store_values = keys, values
        self.rows, self.columns, self.width = rows, columns, width
        self.is_initialized = True

    def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        pass

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
        size = len(self.rows)
        self.store_keys[self.rows, :, self.columns] = key_states[:, :, 0]
        self.store_values[self.rows, :, self.columns] = value_states[:, :, 0]
        return self.store_keys[:size, :, : self.width], self.store_values[:size, :, : self.width]

    def get_mask_sizes(self, query_length: int) -> tuple[int, int]:
        return self.width, 0

    def get_seq_length(self) -> int:
        return self.width - 1

    def get_max_length(self) -> int:
        return -1
