"""The exact joint Bayes filter over the robot's cell, an oracle for the factored filter.

``x`` and ``y`` are tracked jointly over the map's free cells and ``l`` is a function of the
cell, so with ``d`` and ``h`` observed this is the exact POMDP belief of the fetch task (model
§1-3) under the env's own dynamics; the factored filter of paper Eq. 1 approximates it by a
product of marginals. Comparing the two shows what the factorization costs.
"""

from __future__ import annotations

import torch

from dbelief.core.factored import bayes_update
from dbelief.core.filter import BeliefFilter
from dbelief.envs.grid import ATTRIBUTES, FetchMap

__all__ = ["ExactFilter"]


class ExactFilter(BeliefFilter):
    """Predict/update on the joint belief over the ``N`` free cells (model §3 without the
    factorization).

    The dynamics are the env's, read off :meth:`FetchMap.mdp`: a Move that is not blocked goes
    to the front cell with probability ``move_success`` (otherwise the robot stays), every
    other action leaves the cell unchanged; the observation likelihood is the product of the three Eq. 8 windows,
    ``Z_x(o_x | x) Z_y(o_y | y) Z_l(o_l | l(cell))``. Beliefs are ``(..., N)`` in the order of
    :attr:`FetchMap.free_cells`: this is the filter's state in
    :class:`~dbelief.core.update.BeliefUpdate` (a joint, so it takes no revision).

    Args:
        fetch_map: the :class:`~dbelief.envs.grid.FetchMap`.

    Examples:
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = ExactFilter(m)
        >>> b = f.reset(torch.tensor([[0, 0, 0]]))
        >>> f.marginals(b)["x"].shape
        torch.Size([1, 2])
    """

    def __init__(self, fetch_map: FetchMap):
        super().__init__()
        cells = fetch_map.free_cells
        index = fetch_map.cell_index().view(-1)
        N = len(cells)
        free = index >= 0
        # Row k = (a * 4 + d) * 2 + h of the MDP's cell dynamics over the free cells:
        # successor[k, c] is the cell that the action leads to when it succeeds (the cell
        # itself for turns, grabs and blocked moves), p_move[k, c] the chance that it does.
        rows = lambda t: t.permute(2, 0, 1, 3).reshape(4 * 4 * 2, -1)[:, free].contiguous()  # noqa: E731
        dest, p = fetch_map.mdp().cell_dynamics()
        self.register_buffer("successor", index[rows(dest)])
        self.register_buffer("p_move", rows(p))
        xyl = torch.tensor([(x, y, fetch_map.area_of(x, y)) for x, y in cells], dtype=torch.long)
        self.register_buffer("cell_values", xyl)
        self.sizes_ = dict(zip(ATTRIBUTES, fetch_map.sizes))
        for k, a in enumerate(ATTRIBUTES):
            Z = fetch_map.observation_matrix(a)
            # Z_t[o, c] = P(o | value of a at cell c)
            self.register_buffer(f"Z_{a}", Z.t()[:, xyl[:, k]].contiguous())
            onehot = torch.zeros(N, self.sizes_[a], dtype=torch.float64)
            onehot[torch.arange(N), xyl[:, k]] = 1.0
            self.register_buffer(f"onehot_{a}", onehot)

    @property
    def size(self) -> int:
        return self.successor.shape[-1]

    @property
    def attributes(self) -> tuple[str, ...]:
        return ATTRIBUTES

    def sizes(self) -> dict[str, int]:
        return dict(self.sizes_)

    def uniform_prior(self, dtype=None, device=None) -> torch.Tensor:
        """Uniform over the free cells, ``(N,)``."""
        return torch.full((self.size,), 1.0 / self.size, dtype=dtype or torch.get_default_dtype(),
                          device=device)

    def likelihood(self, obs: torch.Tensor) -> torch.Tensor:
        """``P(o_x, o_y, o_l | cell)`` for every cell, ``(..., N)``; ``obs`` is ``(..., 3)``."""
        return self.Z_x[obs[..., 0]] * self.Z_y[obs[..., 1]] * self.Z_l[obs[..., 2]]

    def predict(self, belief, action, heading, holding) -> torch.Tensor:
        k = (action * 4 + heading) * 2 + holding.long()
        idx = self.successor[k]
        p = self.p_move.to(belief.dtype)[k]
        moved = torch.zeros_like(belief).scatter_add(-1, idx.expand_as(belief), belief * p)
        return moved + (1 - p) * belief

    def update(self, prior: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Bayes' rule; the normalized likelihood where the prior rules ``obs`` out (model §3)."""
        return bayes_update(prior, self.likelihood(obs).to(prior.dtype))

    def init(self, obs: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """``b^0 ∝ P(o^0 | cell) prior(cell)``; ``obs`` ``(..., 3)``, ``prior`` ``(N,)``."""
        return self.update(prior.expand(*obs.shape[:-1], self.size), obs)

    def step(self, state, action, obs, heading, holding) -> torch.Tensor:
        """Predict with ``(a, d, h)`` of ``t - 1``, update with ``obs`` of ``t``."""
        return self.update(self.predict(state, action, heading, holding), obs)

    def reset(self, obs: torch.Tensor, init: torch.Tensor | None = None, dtype=None) -> torch.Tensor:
        """:meth:`init`; ``init`` defaults to uniform over free cells."""
        dtype = dtype or (init.dtype if init is not None else torch.get_default_dtype())
        prior = self.uniform_prior(dtype, obs.device) if init is None else init.to(dtype)
        return self.init(obs, prior)

    def forward(self, belief, obs, action, heading, holding) -> torch.Tensor:
        return self.step(belief, action, obs, heading, holding)

    def marginals(self, belief: torch.Tensor) -> dict[str, torch.Tensor]:
        """``belief_x``, ``belief_y``, ``belief_l`` of a joint belief (sums over cells).

        Renormalized, so float rounding of the sum never puts an entry above 1."""
        out = {}
        for a in ATTRIBUTES:
            m = belief @ getattr(self, f"onehot_{a}").to(belief.dtype)
            out[a] = m / m.sum(-1, keepdim=True)
        return out
