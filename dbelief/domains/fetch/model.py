"""The fetch task as a :class:`~dbelief.core.model.FactoredPOMDP` (docs/model.md §1-4).

Hidden states: the map's free cells with their ``(x, y, l)``, in :attr:`FetchMap.free_cells`
order. Context: ``c = d * 2 + h`` (heading, holding). Two successors per ``(a, c, n)``: the MDP
table's outcome with probability ``p_success`` and, for a Move that fails (``move_success < 1``),
staying put at :data:`~dbelief.domains.fetch.mdp.REWARD_STEP`. Every part is read off
:meth:`FetchMap.mdp`, so the rules stay written once.
"""

from __future__ import annotations

import torch

from dbelief.core.model import FactoredPOMDP
from dbelief.domains.fetch.grid import ACTIONS, ATTRIBUTES, FetchMap
from dbelief.domains.fetch.mdp import REWARD_STEP

__all__ = ["fetch_model", "start_distribution"]


def start_distribution(fetch_map: FetchMap, start="hall") -> torch.Tensor:
    """``(N, 8)`` float64: the start distribution over (free cell, ``d * 2 + h``) of the env's
    ``start`` option (docs/model.md §1): ``"hall"`` or ``"any"`` (uniform cell and heading, not
    holding) or ``[x, y, d]``."""
    index = fetch_map.cell_index()
    tables = fetch_map.tensors()
    N = fetch_map.n_free
    dist = torch.zeros(N, 8, dtype=torch.float64)
    if isinstance(start, str):
        if start not in ("hall", "any"):
            raise ValueError(f"start must be 'hall', 'any' or [x, y, d], got {start!r}")
        cells = tables["hall_cells"] if start == "hall" else tables["start_cells"]
        n = index[cells[:, 0], cells[:, 1]]
        dist[n.unsqueeze(-1), torch.arange(0, 8, 2)] = 1.0 / (len(n) * 4)
    else:
        x, y, d = (int(v) for v in start)
        dist[int(index[x, y]), d * 2] = 1.0
    return dist


def fetch_model(fetch_map: FetchMap, start="hall") -> FactoredPOMDP:
    """The :class:`~dbelief.core.model.FactoredPOMDP` of a fetch map (module docstring).

    Examples:
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> model = fetch_model(m)
        >>> model.n_states, model.n_contexts, model.n_successors, model.context_names
        (5, 8, 2, ('heading', 'holding'))
    """
    mdp = fetch_map.mdp()
    H, W = fetch_map.shape
    free = fetch_map.tensors()["free"].reshape(-1)
    index = fetch_map.cell_index().reshape(-1)
    # (x, y, d, h, a) -> (a, d * 2 + h, cell), the free cells only
    rows = lambda t: t.permute(4, 2, 3, 0, 1).reshape(4, 8, H * W)[:, :, free]  # noqa: E731
    N = int(free.sum())
    here = torch.arange(N).expand(4, 8, N)
    context = torch.arange(8).view(1, 8, 1).expand(4, 8, N)
    pair = lambda ok, fail: torch.stack([ok, fail], -1)  # noqa: E731
    p = rows(mdp.p_success)
    cells = torch.tensor(fetch_map.free_cells, dtype=torch.long)
    area = fetch_map.tensors()["area"][cells[:, 0], cells[:, 1]]
    return FactoredPOMDP(
        attributes=dict(zip(ATTRIBUTES, fetch_map.sizes)),
        actions=ACTIONS,
        contexts={"heading": 4, "holding": 2},
        states=torch.stack([cells[:, 0], cells[:, 1], area], -1),
        successor=pair(index[rows(mdp.next_cell)], here),
        prob=pair(p, 1.0 - p),
        next_context=pair(rows(mdp.next_d * 2 + mdp.next_h.long()), context),
        reward=pair(rows(mdp.reward), torch.full((4, 8, N), REWARD_STEP, dtype=torch.float64)),
        terminated=pair(rows(mdp.terminated), torch.zeros(4, 8, N, dtype=torch.bool)),
        success=pair(rows(mdp.goal), torch.zeros(4, 8, N, dtype=torch.bool)),
        observation={a: fetch_map.observation_matrix(a) for a in ATTRIBUTES},
        start=start_distribution(fetch_map, start),
    )
