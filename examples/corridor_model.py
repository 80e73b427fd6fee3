"""A POMDP of your own, given as a model: every filter, method, learner and command then works.

A robot on a corridor of ``n`` cells in ``zones`` equal zones knows neither its cell ``x`` nor
its zone ``z``. Each step it sees a noisy cell (the true one with probability ``p``, else one
within ``radius``) and a noisy zone (the true one with probability ``p_zone``). Actions: 0 left,
1 right (clipped at the walls); -1 a step, +10 and the end on reaching the right end. It starts
anywhere in the left half. The knowledge "zone ``z`` is cells ``z*w .. z*w+w-1``" is the model's
own: its hidden states are the ``(x, z)`` pairs that exist (docs/model.md, "The model").

    python -m dbelief.train env=model env.model=examples.corridor_model.corridor learner=qmdp
    python examples/corridor_model.py          # the model's sizes and one filter step
"""

from __future__ import annotations

import torch

from dbelief.core.model import FactoredPOMDP


def window(n: int, radius: int, p: float) -> torch.Tensor:
    """``Z[v, o]``: ``o = v`` with probability ``p``, else uniform over the other values within
    ``radius`` (clipped at the ends), ``(n, n)``."""
    Z = torch.zeros(n, n, dtype=torch.float64)
    for v in range(n):
        near = [o for o in range(max(0, v - radius), min(n, v + radius + 1)) if o != v]
        Z[v, v] = p if near else 1.0
        Z[v, near] = (1.0 - p) / max(len(near), 1)
    return Z


def corridor(n: int = 12, zones: int = 3, p: float = 0.4, radius: int = 2, p_zone: float = 0.8) -> FactoredPOMDP:
    """The corridor as a :class:`~dbelief.core.model.FactoredPOMDP` (module docstring)."""
    if n % zones:
        raise ValueError(f"n={n} must be a multiple of zones={zones}")
    x = torch.arange(n)
    states = torch.stack([x, x // (n // zones)], -1)           # hidden state n = cell x
    nxt = torch.stack([(x - 1).clamp(min=0), (x + 1).clamp(max=n - 1)])  # (A, N): left, right
    goal = nxt == n - 1
    reward = torch.where(goal, 10.0, -1.0).double()
    Z_zone = torch.full((zones, zones), (1 - p_zone) / (zones - 1), dtype=torch.float64).fill_diagonal_(p_zone)
    start = torch.zeros(n, 1, dtype=torch.float64)
    start[: n // 2] = 1.0 / (n // 2)
    return FactoredPOMDP(
        attributes={"x": n, "z": zones}, actions=["left", "right"], states=states,
        successor=nxt.view(2, 1, n, 1), prob=torch.ones(2, 1, n, 1),
        reward=reward.view(2, 1, n, 1), terminated=goal.view(2, 1, n, 1), success=goal.view(2, 1, n, 1),
        observation={"x": window(n, radius, p), "z": Z_zone}, start=start,
    )


if __name__ == "__main__":
    from dbelief import BeliefUpdate, FactoredFilter, JeffreyNormalization, Knowledge

    model = corridor()
    print(f"{model.n_states} hidden states, attributes {model.sizes}, actions {model.actions}")
    update = BeliefUpdate(FactoredFilter.from_model(model), JeffreyNormalization(0.5, 1.0, 0.1),
                          bias=Knowledge.from_model(model), dtype=torch.float64)
    b = update.reset(torch.tensor([[2, 0]]))
    b = update.step(b, torch.tensor([1]), torch.tensor([[3, 1]]), context=torch.tensor([0]))
    print({a: [round(v, 3) for v in m[0].tolist()] for a, m in update.marginals(b).items()})
