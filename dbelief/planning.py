"""Planning on the fully observable fetch MDP over ``(x, y, d, h)`` (SPEC §1).

Used as the shortest-path behaviour policy on the true state and as the value function of the
QMDP planner. Everything is derived from a :class:`~dbelief.envs.grid.FetchMap`.
"""

from __future__ import annotations

import torch

from dbelief.envs.grid import _DX, _DY, GRAB, MOVE, TURN_LEFT, TURN_RIGHT, FetchMap

__all__ = ["successor_table", "shortest_path_lengths", "shortest_path_actions"]


def successor_table(fetch_map: FetchMap) -> dict[str, torch.Tensor]:
    """Deterministic successors (``move_success = 1``) of every ``(x, y, d, h, a)``.

    Returns ``x, y, d, h`` (the next state, shape ``(H, W, 4, 2, 4)``, int64 / bool for ``h``),
    ``reward`` (float64) and ``terminal`` (bool: a collision that ends the episode, or the goal).
    Walls get self-loops.
    """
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
