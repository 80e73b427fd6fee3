"""Small tensor helpers shared by the core modules."""

from __future__ import annotations

import torch


def take_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for an integer ``index`` of any shape: ``(*index.shape, *table.shape[1:])``.

    ``index_select`` on the flattened index, which on the CPU is several times faster than
    advanced indexing (and the same values: both copy rows)."""
    return table.index_select(0, index.reshape(-1)).reshape(*index.shape, *table.shape[1:])


def table_index(broadcast: tuple[int, int], action: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """The row of ``(action, context)`` in a model table ``(A|1, C|1, ...)`` flattened over its
    leading two dims (``broadcast`` = those two sizes; a 1 means "the same for every one")."""
    A1, C1 = broadcast
    a = action.long() if A1 > 1 else torch.zeros_like(action, dtype=torch.long)
    c = context.long() if C1 > 1 else torch.zeros_like(action, dtype=torch.long)
    return a * C1 + c
