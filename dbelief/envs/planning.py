"""Planning on the fully observable fetch MDP over ``(x, y, d, h)`` (SPEC §1).

Used as the shortest-path behaviour policy on the true state and as the value function of the
QMDP planner. Everything is derived from a :class:`~dbelief.envs.grid.FetchMap`.
"""

from __future__ import annotations

import torch

from dbelief.envs.grid import _DX, _DY, GRAB, MOVE, TURN_LEFT, TURN_RIGHT, FetchMap

__all__ = ["successor_table", "shortest_path_lengths", "shortest_path_actions", "value_iteration"]


def successor_table(fetch_map: FetchMap) -> dict[str, torch.Tensor]:
    """Deterministic successors (``move_success = 1``) of every ``(x, y, d, h, a)``.

    Returns ``x, y, d, h`` (the next state, shape ``(H, W, 4, 2, 4)``, int64 / bool for ``h``),
    ``reward`` (float64) and ``terminal`` (bool: a collision that ends the episode, or the goal).
    Walls get self-loops. Derived once per map (the tables are shared: do not modify them).
    """
    return fetch_map._cached("successors", lambda: _build_successors(fetch_map))


def _build_successors(fetch_map: FetchMap) -> dict[str, torch.Tensor]:
    H, W = fetch_map.shape
    shape = (H, W, 4, 2, 4)
    nx = torch.zeros(shape, dtype=torch.long)
    ny = torch.zeros(shape, dtype=torch.long)
    nd = torch.zeros(shape, dtype=torch.long)
    nh = torch.zeros(shape, dtype=torch.bool)
    reward = torch.full(shape, -1.0, dtype=torch.float64)
    terminal = torch.zeros(shape, dtype=torch.bool)
    for x in range(H):
        for y in range(W):
            for d in range(4):
                for h in (0, 1):
                    for a in range(4):
                        s = (x, y, d, h, a)
                        nx[s], ny[s], nd[s], nh[s] = x, y, d, bool(h)
                        if not fetch_map.is_free(x, y):
                            continue
                        front = (x + _DX[d], y + _DY[d])
                        if a == TURN_LEFT:
                            nd[s] = (d + 3) % 4
                        elif a == TURN_RIGHT:
                            nd[s] = (d + 1) % 4
                        elif a == MOVE:
                            if fetch_map.blocked(x, y, d, bool(h)):
                                reward[s], terminal[s] = -10.0, True
                            else:
                                nx[s], ny[s] = front
                                if h and front == fetch_map.target:
                                    reward[s], terminal[s] = 100.0, True
                        elif a == GRAB and not h and front == fetch_map.object:
                            nh[s], reward[s] = True, 20.0
    return {"x": nx, "y": ny, "d": nd, "h": nh, "reward": reward, "terminal": terminal}


def shortest_path_lengths(fetch_map: FetchMap) -> torch.Tensor:
    """Fewest steps from each ``(x, y, d, h)`` to a success, ``(H, W, 4, 2)`` float64
    (``inf`` where no success is reachable), by backward breadth-first search."""
    succ = successor_table(fetch_map)
    H, W = fetch_map.shape
    dist = torch.full((H, W, 4, 2), float("inf"), dtype=torch.float64)
    goal = succ["terminal"] & (succ["reward"] > 0)
    dist_flat = dist.view(-1)
    nxt = ((succ["x"] * W + succ["y"]) * 4 + succ["d"]) * 2 + succ["h"].long()
    nxt = nxt.view(-1, 4)
    alive = ~succ["terminal"].view(-1, 4)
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
    succ = successor_table(fetch_map)
    goal = succ["terminal"] & (succ["reward"] > 0)
    cost = dist[succ["x"], succ["y"], succ["d"], succ["h"].long()] + 1
    cost = torch.where(succ["terminal"], torch.full_like(cost, float("inf")), cost)
    cost = torch.where(goal, torch.ones_like(cost), cost)
    return cost.argmin(-1)


def value_iteration(
    fetch_map: FetchMap, horizon: int, collision_ends_episode: bool = True
) -> torch.Tensor:
    """Finite-horizon, undiscounted ``Q(x, y, d, h, a)`` of the fully observable MDP (SPEC §1),
    ``(H, W, 4, 2, 4)`` float64: the expected return of ``a`` followed by optimal play with
    ``horizon`` steps in all, as used by the QMDP planner (issue 4).

    ``Q_k(s, a) = Σ_s' P(s' | s, a) (r(s, a, s') + [s' not terminal] · V_{k-1}(s'))`` with
    ``V_0 = 0`` and ``V_k(s) = max_a Q_k(s, a)``. ``fetch_map.move_success`` is folded in: a
    Move that would succeed stays put with probability ``1 - move_success`` (reward -1, never
    the goal). With ``collision_ends_episode=False`` a collision costs -10 and the episode goes
    on from the same state. Wall cells carry values but are never visited.
    """
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    succ = successor_table(fetch_map)
    H, W = fetch_map.shape
    n = H * W * 4 * 2
    nxt = (((succ["x"] * W + succ["y"]) * 4 + succ["d"]) * 2 + succ["h"].long()).view(n, 4)
    reward = succ["reward"].view(n, 4)
    terminal = succ["terminal"].view(n, 4)
    here = torch.arange(n).unsqueeze(-1).expand(n, 4)
    collision = terminal & (reward < 0)
    if not collision_ends_episode:
        terminal = terminal & ~collision  # the successor is already the same state
    # Two outcomes per (s, a): the table's successor with probability p, else staying put.
    # Only a Move that does not collide can fail; a failed Move costs -1 like any step.
    moved = (nxt != here) & ~collision
    moved[:, :2] = False  # turns change d, so nxt != here, but never fail
    p = torch.where(moved, fetch_map.move_success, 1.0).to(torch.float64)
    alive = (~terminal).to(torch.float64)
    v = torch.zeros(n, dtype=torch.float64)
    for _ in range(horizon):
        q = p * (reward + alive * v[nxt]) + (1 - p) * (-1.0 + v[here])
        new = q.max(-1).values
        if torch.equal(new, v):
            break  # V_k = V_{k-1}: every later backup gives the same Q, so Q_horizon = Q_k
        v = new
    return q.view(H, W, 4, 2, 4)
