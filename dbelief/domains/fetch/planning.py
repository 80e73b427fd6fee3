"""Planning on the fully observable fetch MDP over ``(x, y, d, h)`` (model §1).

Used as the shortest-path behaviour policy on the true state and as the value function of the
QMDP planner. Everything is derived from a :class:`~dbelief.domains.fetch.grid.FetchMap`.
"""

from __future__ import annotations

import dataclasses

import torch

from dbelief.domains.fetch.grid import FetchMap
from dbelief.domains.fetch.mdp import REWARD_STEP

__all__ = ["shortest_path_lengths", "shortest_path_actions", "value_iteration"]


def _flat(fetch_map: FetchMap):
    """The map's MDP (:meth:`FetchMap.mdp`) as ``(states, actions)`` tables, plus the successor's
    flat state index ``(H * W * 4 * 2, 4)``."""
    mdp = fetch_map.mdp()
    n = mdp.next_state.numel() // 4
    return mdp, mdp.next_state.view(n, 4)


def shortest_path_lengths(fetch_map: FetchMap) -> torch.Tensor:
    """Fewest steps from each ``(x, y, d, h)`` to a success, ``(H, W, 4, 2)`` float64
    (``inf`` where no success is reachable), by backward breadth-first search."""
    mdp, nxt = _flat(fetch_map)
    H, W = fetch_map.shape
    dist = torch.full((H, W, 4, 2), float("inf"), dtype=torch.float64)
    goal = mdp.goal
    dist_flat = dist.view(-1)
    # A collision is never on a shortest path, whichever rule ends the episode.
    alive = ~(mdp.goal | mdp.collides).view(-1, 4)
    dist_flat[goal.view(-1, 4).any(-1)] = 1.0
    # Bellman-Ford sweeps: at most |S| of them, usually a few dozen.
    for _ in range(dist_flat.numel()):
        via = torch.where(alive, dist_flat[nxt] + 1, torch.full_like(dist_flat[nxt], float("inf")))
        via = torch.where(goal.view(-1, 4), torch.ones_like(via), via)
        new = torch.minimum(dist_flat, via.min(-1).values)
        if torch.equal(new, dist_flat):
            break
        dist_flat.copy_(new)
    return dist


def shortest_path_actions(fetch_map: FetchMap, dist: torch.Tensor | None = None) -> torch.Tensor:
    """The first action of a shortest path from each ``(x, y, d, h)``, ``(H, W, 4, 2)`` int64
    (lowest action index on ties)."""
    dist = shortest_path_lengths(fetch_map) if dist is None else dist
    mdp = fetch_map.mdp()
    cost = dist[mdp.next_x, mdp.next_y, mdp.next_d, mdp.next_h.long()] + 1
    cost = torch.where(mdp.goal | mdp.collides, torch.full_like(cost, float("inf")), cost)
    cost = torch.where(mdp.goal, torch.ones_like(cost), cost)
    return cost.argmin(-1)


def value_iteration(
    fetch_map: FetchMap, horizon: int, collision_ends_episode: bool | None = None
) -> torch.Tensor:
    """Finite-horizon, undiscounted ``Q(x, y, d, h, a)`` of the fully observable MDP (model §1),
    ``(H, W, 4, 2, 4)`` float64: the expected return of ``a`` followed by optimal play with
    ``horizon`` steps in all, as used by the QMDP planner.

    ``Q_k(s, a) = Σ_s' P(s' | s, a) (r(s, a, s') + [s' not terminal] · V_{k-1}(s'))`` with
    ``V_0 = 0`` and ``V_k(s) = max_a Q_k(s, a)``, over the two outcomes of
    :class:`~dbelief.domains.fetch.mdp.FetchMDP`: the table's successor with ``p_success``, else (a Move
    that fails, with ``move_success < 1``) staying put at -1. ``collision_ends_episode``
    defaults to the map's; with False a collision costs -10 and the episode goes on from the
    same state. Wall cells carry values but are never visited.
    """
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    if collision_ends_episode is not None and collision_ends_episode != fetch_map.collision_ends_episode:
        fetch_map = dataclasses.replace(fetch_map, collision_ends_episode=bool(collision_ends_episode))
    mdp, nxt = _flat(fetch_map)
    H, W = fetch_map.shape
    n = nxt.shape[0]
    reward = mdp.reward.view(n, 4)
    p = mdp.p_success.view(n, 4)
    alive = (~mdp.terminated).view(n, 4).to(torch.float64)
    here = torch.arange(n).unsqueeze(-1).expand(n, 4)
    v = torch.zeros(n, dtype=torch.float64)
    for _ in range(horizon):
        q = p * (reward + alive * v[nxt]) + (1 - p) * (REWARD_STEP + v[here])
        new = q.max(-1).values
        if torch.equal(new, v):
            break  # V_k = V_{k-1}: every later backup gives the same Q, so Q_horizon = Q_k
        v = new
    return q.view(H, W, 4, 2, 4)
