"""The exact joint filter (:class:`~dbelief.core.exact.ExactFilter`) as a TorchRL transform."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite

from dbelief.core.exact import ExactFilter
from dbelief.envs.grid import ATTRIBUTES
from dbelief.rl.transforms import BeliefTransformBase, belief_key

__all__ = ["ExactBeliefTransform", "CELL_KEY"]

#: The tensordict key of the joint belief over free cells.
CELL_KEY = "belief_cell"


class ExactBeliefTransform(BeliefTransformBase):
    """The exact joint filter as a drop-in for :class:`~dbelief.rl.transforms.BeliefTransform`
    (method ``exact``): it carries the joint belief under ``belief_cell`` and writes its
    marginals under the same ``belief_x``, ``belief_y``, ``belief_l`` keys, so learners and
    evaluation use it unchanged. No revision: the exact belief needs no domain knowledge.

    Args:
        filter: the :class:`ExactFilter`.
        init: ``"uniform"`` (over free cells: the same knowledge as the factored methods'
            bias) or ``"start"`` (the env's start distribution ``start_cells``).
        dtype: dtype of the beliefs.
        start_cells: ``(K, 2)`` cells of the start distribution, for ``init="start"``.
    """

    def __init__(self, filter: ExactFilter, init: str = "uniform", dtype=torch.float32, start_cells=None):
        if init not in ("uniform", "start"):
            raise ValueError(f"init must be 'uniform' or 'start' for the exact filter, got {init!r}")
        super().__init__(ATTRIBUTES)
        self.filter = filter
        self.dtype = dtype
        self.init = init
        N = filter.size
        b0 = torch.full((N,), 1.0 / N, dtype=torch.float64)
        if init == "start":
            if start_cells is None:
                raise ValueError("init='start' needs start_cells")
            cv = filter.cell_values[:, :2]
            hits = (cv.unsqueeze(0) == torch.as_tensor(start_cells).unsqueeze(1)).all(-1).any(0)
            b0 = hits.double() / hits.sum()
        self.register_buffer("init_belief", b0.to(dtype))

    @classmethod
    def from_map(cls, fetch_map: FetchMap, init: str = "uniform", dtype=torch.float32, start="hall"):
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
        return cls(ExactFilter(fetch_map), init=init, dtype=dtype, start_cells=start_cells)

    def initial_state(self, obs: torch.Tensor) -> torch.Tensor:
        return self.filter.reset(obs, self.init_belief)

    def next_state(self, state, obs, action, heading, holding) -> torch.Tensor:
        return self.filter(state, obs, action, heading, holding)

    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.filter.marginals(state)

    def read_state(self, td: TensorDictBase) -> torch.Tensor:
        return td.get(CELL_KEY)

    def write_state(self, td: TensorDictBase, state: torch.Tensor) -> TensorDictBase:
        td.set(CELL_KEY, state)
        for a, b in self.marginals(state).items():
            td.set(belief_key(a), b)
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        dev = observation_spec.device
        observation_spec[CELL_KEY] = Bounded(0.0, 1.0, shape=(*B, self.filter.size), dtype=self.dtype, device=dev)
        for a, M in self.filter.sizes().items():
            observation_spec[belief_key(a)] = Bounded(0.0, 1.0, shape=(*B, M), dtype=self.dtype, device=dev)
        return observation_spec
