"""The exact joint filter (:class:`~dbelief.core.exact.ExactFilter`) as a TorchRL transform."""

from __future__ import annotations

import torch

from dbelief.core.exact import ExactFilter
from dbelief.core.update import BeliefUpdate
from dbelief.envs.grid import FetchMap
from dbelief.rl.transforms import BeliefTransform

__all__ = ["ExactBeliefTransform", "CELL_KEY"]

#: The tensordict key of the joint belief over free cells.
CELL_KEY = "belief_cell"


class ExactBeliefTransform(BeliefTransform):
    """The exact joint filter as a drop-in for :class:`~dbelief.rl.transforms.BeliefTransform`
    (method ``exact``): a :class:`~dbelief.core.update.BeliefUpdate` of the
    :class:`~dbelief.core.exact.ExactFilter` with no revision (the exact belief needs no domain
    knowledge). It carries the joint belief under ``belief_cell`` and writes its marginals under
    the same ``belief_x``, ``belief_y``, ``belief_l`` keys, so learners and evaluation use it
    unchanged.

    Args:
        filter: the :class:`ExactFilter`.
        init: ``"uniform"`` (over free cells: the same knowledge as the factored methods'
            bias) or ``"start"`` (the env's start distribution ``start_cells``).
        dtype: dtype of the beliefs.
        start_cells: ``(K, 2)`` cells of the start distribution, for ``init="start"``.
        compile: as for :class:`BeliefTransform`.
    """

    def __init__(self, filter: ExactFilter, init: str = "uniform", dtype=torch.float32, start_cells=None,
                 compile: bool = False):
        if init not in ("uniform", "start"):
            raise ValueError(f"init must be 'uniform' or 'start' for the exact filter, got {init!r}")
        prior = "uniform"
        if init == "start":
            if start_cells is None:
                raise ValueError("init='start' needs start_cells")
            cv = filter.cell_values[:, :2]
            hits = (cv.unsqueeze(0) == torch.as_tensor(start_cells).unsqueeze(1)).all(-1).any(0)
            prior = hits.double() / hits.sum()
        super().__init__(BeliefUpdate(filter, init=prior, dtype=dtype), compile=compile, state_key=CELL_KEY)

    @classmethod
    def from_map(cls, fetch_map: FetchMap, init: str = "uniform", dtype=torch.float32, start="hall",
                 compile: bool = False):
        """Build from the map; ``start`` (the env's option) gives the cells for ``init="start"``."""
        start_cells = None
        if init == "start":
            tables = fetch_map.tensors()
            if start == "hall":
                start_cells = tables["hall_cells"]
            elif start == "any":
                start_cells = tables["start_cells"]
            else:
                start_cells = torch.tensor([list(start)[:2]])
        return cls(ExactFilter(fetch_map), init=init, dtype=dtype, start_cells=start_cells, compile=compile)
