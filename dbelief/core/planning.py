"""Planning on a model's fully observable MDP (docs/model.md, "The model"): value iteration
over the pairs ``(n, c)`` of hidden state and context, as the QMDP planner uses it."""

from __future__ import annotations

import torch

__all__ = ["value_iteration", "product_of_marginals"]


def value_iteration(model, horizon: int) -> torch.Tensor:
    """Finite-horizon ``Q(a, c, n)`` of the fully observable MDP of a
    :class:`~dbelief.core.model.FactoredPOMDP`, ``(A, C, N)`` float64: the expected (discounted
    by ``model.discount``) return of ``a`` followed by optimal play, ``horizon`` steps in all.

    ``Q_k(a, c, n) = Σ_s prob (reward + γ [not terminated] V_{k-1}(successor, next_context))``
    with ``V_0 = 0`` and ``V_k(n, c) = max_a Q_k(a, c, n)``; it stops early where ``V_k`` equals
    ``V_{k-1}`` (every later backup then gives the same ``Q``).

    Examples:
        >>> from dbelief.domains.fetch import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> q = value_iteration(m.model(), horizon=50)
        >>> tuple(q.shape)  # (actions, contexts d * 2 + h, free cells)
        (4, 8, 5)
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    A, C, N = model.n_actions, model.n_contexts, model.n_states
    full = model.full
    succ, nctx = full(model.successor), full(model.next_context)
    prob, reward = full(model.prob), full(model.reward)
    alive = (~full(model.terminated)).to(torch.float64) * model.discount
    flat = succ * C + nctx                     # the successor's (n, c) as one index
    expected_reward = (prob * reward).sum(-1)
    weight = prob * alive
    v = torch.zeros(N * C, dtype=torch.float64)
    q = expected_reward.clone()
    for _ in range(horizon):
        q = expected_reward + (weight * v[flat]).sum(-1)
        new = q.max(0).values.t().reshape(-1)  # (C, N) -> (N, C) flat
        if torch.equal(new, v):
            break
        v = new
    return q


def product_of_marginals(marginals, states: torch.Tensor) -> torch.Tensor:
    """``Π_i b_i(states[n, i])`` for each hidden state ``n``, ``(B, N)`` (not renormalized):
    ``marginals`` the belief of each of the model's attributes in order, each ``(B, M_i)``;
    ``states`` the model's ``(N, k)`` hidden states. Multiplied attribute by attribute, in the
    attributes' order (the QMDP planner's belief product and the self-loop backup's expected
    reward, docs/model.md §7b, §7e)."""
    b = None
    for i, m in enumerate(marginals):
        m = m.index_select(-1, states[:, i])
        b = m if b is None else b * m
    return b
