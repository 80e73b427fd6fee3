"""The exact joint filter (:class:`~dbelief.core.exact.ExactFilter`) as a TorchRL transform."""

from __future__ import annotations

import torch

from dbelief.core.exact import ExactFilter
from dbelief.core.update import BeliefUpdate
from dbelief.rl.transforms import BeliefTransform

__all__ = ["ExactBeliefTransform", "CELL_KEY"]

#: The tensordict key of the joint belief over the model's hidden states (fetch: its free cells).
CELL_KEY = "belief_cell"


class ExactBeliefTransform(BeliefTransform):
    """The exact joint filter as a drop-in for :class:`~dbelief.rl.transforms.BeliefTransform`
    (``filter=exact``): a :class:`~dbelief.core.update.BeliefUpdate` of the
    :class:`~dbelief.core.exact.ExactFilter` with no revision (the exact belief needs no domain
    knowledge). It carries the joint belief under ``belief_cell`` and writes its marginals under
    the same ``belief_<attribute>`` keys, so learners and evaluation use it unchanged.

    Args:
        filter: the :class:`ExactFilter`.
        init: ``"uniform"`` (over the hidden states: the same knowledge as the factored
            methods' bias) or ``"start"`` (``start``, the env's start distribution).
        dtype: dtype of the beliefs.
        start: ``(N,)`` the start distribution over hidden states, for ``init="start"``.
        compile: as for :class:`BeliefTransform`.
    """

    def __init__(self, filter: ExactFilter, init: str = "uniform", dtype=torch.float32, start=None,
                 compile: bool = False):
        if init not in ("uniform", "start"):
            raise ValueError(f"init must be 'uniform' or 'start' for the exact filter, got {init!r}")
        prior = "uniform"
        if init == "start":
            if start is None:
                raise ValueError("init='start' needs the start distribution")
            start = torch.as_tensor(start, dtype=torch.float64)
            prior = start / start.sum()
        super().__init__(BeliefUpdate(filter, init=prior, dtype=dtype), compile=compile, state_key=CELL_KEY)

    @classmethod
    def from_model(cls, model, init: str = "uniform", dtype=torch.float32, compile: bool = False):
        """Build from a :class:`~dbelief.core.model.FactoredPOMDP`; ``init="start"`` takes its
        start distribution's marginal over hidden states."""
        return cls(ExactFilter(model), init=init, dtype=dtype, start=model.start_states(), compile=compile)
