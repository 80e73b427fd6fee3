"""Small tensor helpers shared by the core modules."""

from __future__ import annotations

import torch


def take_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for an integer ``index`` of any shape: ``(*index.shape, *table.shape[1:])``.

    ``index_select`` on the flattened index, which on the CPU is several times faster than
    advanced indexing (and the same values: both copy rows)."""
    return table.index_select(0, index.reshape(-1)).reshape(*index.shape, *table.shape[1:])
