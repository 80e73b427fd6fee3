"""The self-loop backup: a decision-time value, by the Bellman equation, of an action that leaves
the context and the belief where they are (docs/model.md §7e).

A greedy policy on a belief repeats itself forever wherever its best-rated action changes
neither the context nor the belief: RockSample's Check of a rock already known, a move into the
grid's edge. The Bellman equation bounds what such an action is worth, ``Q*(b, a) = r(b, a) +
γ V*(b)``, which is less than ``V*(b)`` wherever ``V*(b)`` is positive and ``r ≤ 0``; a learned
Q-network need not respect that bound at beliefs its replay buffer seldom holds
(docs/results_rocksample.md, "The loop that is left"). This module puts the Bellman value in
place of the network's at such actions when the action is chosen; it has no parameters, and the
network's loss reads it only with ``learner.self_loop_target`` (:class:`~dbelief.rl.learners.dqn.DQNLearner`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dbelief.core.planning import product_of_marginals
from dbelief.rl.learners.base import exploring
from dbelief.rl.transforms import CONTEXT_KEY, belief_key

__all__ = ["SelfLoopBackup"]


class SelfLoopBackup(TensorDictModuleBase):
    """Replaces ``"action_value"`` at the actions that are self-loops of the belief by their
    Bellman value given the other actions', and acts greedily on the result (docs/model.md §7e).

    An action ``a`` is a *self-loop* at ``(b, c)`` (:meth:`self_loops`) when, under the model,
    every outcome keeps the context ``c`` and ends no episode, and the factored filter's update
    (docs/model.md §3) moves no attribute's marginal by more than ``tol`` (max-norm): neither
    its prediction ``b̂_i = b_i T_i[a, c]`` nor the posterior after any reading ``o`` of
    probability above ``tol``. Such an action leaves the agent where it was, so its value is
    ``r(b, a) + γ V(b)``, with ``r(b, a)`` its expected reward under the product of the
    marginals (:meth:`expected_reward`). With ``L`` the self-loops at ``(b, c)`` and ``m`` the
    best network value among the other actions, the belief's value is taken as
    ``V = max(m, max_{a ∈ L} r(b, a) / (1 − γ))`` (leave by the best other action, or stay on
    the best self-loop forever), and each ``a ∈ L`` is valued ``r(b, a) + γ V``: the Bellman
    equation's value given the other actions' values. Where every action is a self-loop
    nothing changes. Where ``m > 0`` a self-loop without reward is worth ``γ m < m`` and is
    never the greedy action; where the network rates every other action below 0 (an untrained
    one, say), staying for nothing is worth more by those values, and the greedy action is a
    self-loop: the rule follows the values it is given.

    RockSample: a Check of a rock known to 1e-4 is a self-loop worth ``γ`` times the best
    other action (about 1.0 below it at γ = 0.95), so a greedy policy that rated it best moves on
    instead of checking again; a Check of an uncertain rock is not one.

    The rule predicts with the factored filter (the env's belief for ``method=normal``; under a
    revision method or the exact filter it is the factored update of the marginals the env
    carries). A rare reading (probability ``≤ tol``) is not looked at: what it could move is
    worth at most ``tol`` of the value's range.

    Reads every attribute's belief ``(*B, M_i)``, ``"context"`` ``(*B,)`` and ``"action_value"``
    ``(*B, A)`` (a ``QValueActor``'s; any batch shape ``B``); writes ``"action_value"`` (backed up, same dtype),
    ``"action"`` ``(*B,)`` (its argmax) and ``"chosen_action_value"`` ``(*B, 1)``.

    Args:
        model: the :class:`~dbelief.core.model.FactoredPOMDP` the beliefs are of.
        gamma: the discount of the Q-values, in (0, 1).
        tol: how far (max-norm) a marginal may move and the action still count as a self-loop,
            in (0, 1).
        greedy_only: act only where exploration is off (evaluation; ``learner.self_loop_backup=
            greedy``); while exploring, the values and action pass through unchanged.

    Measured (docs/results_rocksample.md, "DQN, self-loop backup"): applied at evaluation to
    the saved DQN runs (3 seeds each), it lifts DQN from 18.68 to 19.96 on RockSample(7, 8),
    from 12.23 to 18.96 on (11, 11) and from 16.32 to 17.50 on (15, 15); 1,000 evaluation
    episodes of RS(7, 8) took 2.0 s with it against 1.4 s without (the runs' ``timing.json``,
    on the loaded 2-core machine).
    """

    def __init__(self, model, gamma: float, tol: float = 0.01, device=None, greedy_only: bool = False):
        super().__init__()
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 < float(gamma) < 1.0:
            raise ValueError(f"learner.self_loop_backup needs learner.gamma in (0, 1), got {gamma!r}")
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0.0 < float(tol) < 1.0:
            raise ValueError(f"learner.self_loop_tol must be in (0, 1), got {tol!r}")
        self.gamma, self.tol, self.greedy_only = float(gamma), float(tol), bool(greedy_only)
        self.attributes = tuple(model.attributes)
        self.in_keys = [*(belief_key(a) for a in self.attributes), CONTEXT_KEY, "action_value"]
        self.out_keys = ["action_value", "action", "chosen_action_value"]
        A, C = model.n_actions, model.n_contexts
        # Per (a, c): whether every possible outcome keeps the context and goes on (`stays`);
        # its expected reward R(a, c, n) = Σ_s p r and whether that is the same in every hidden
        # state (a Check's 0, a move into the edge's -100), when r(b, a) needs no belief.
        # One action at a time: all of them at once is 1.2 GB on RS(15, 15).
        self._prob, self._reward = model.prob.expand(A, C, -1, -1), model.reward.expand(A, C, -1, -1)
        nxt, end = model.next_context.expand(A, C, -1, -1), model.terminated.expand(A, C, -1, -1)
        here = torch.arange(C).view(C, 1, 1)
        stays = torch.empty(A, C, dtype=torch.bool)
        first, same = torch.empty(A, C, dtype=torch.float64), torch.empty(A, C, dtype=torch.bool)
        for a in range(A):
            possible = self._prob[a] > 0                                            # (C, N, S)
            stays[a] = ((nxt[a] == here) & ~end[a] | ~possible).flatten(1).all(-1)
            R = (self._prob[a] * self._reward[a]).sum(-1)                          # (C, N)
            first[a], same[a] = R[:, 0], (R == R[:, :1]).all(-1)
        dev = torch.device(device or "cpu")
        # Plain attributes, not buffers: the module has no state, so a loss module that copies
        # a value network's parameters and buffers into its target (DQNLoss) finds none here.
        self.stays = stays.to(dev)                                                 # (A, C)
        self.fixed_reward, self.reward_fixed = first.to(dev), same.to(dev)         # (A, C)
        self.states = model.states.to(dev)                                          # (N, k)
        # Only the (attribute, action) pairs that can move a marginal are looked at: those whose
        # transition is not the identity or whose reading depends on the value (RockSample: a
        # rock's own Check, and Sample where the rock lies; 9 of 104 pairs). Attributes of the
        # same shape form one group; per context, its active pairs padded to the most any
        # context has, P: (C, P) attribute and action indices, whether the slot is used, and
        # their tables (C, P, M, M) and (C, P, M, O). RS(7, 8), B = 256, one thread: 1.6 ms a
        # call against 12.8 ms over every pair (50 calls, one thread, this project's 2-core
        # machine), with the same result (a test compares them).
        T = model.factored_transition()
        groups: dict = {}
        for a in self.attributes:
            groups.setdefault((model.sizes[a], model.obs_sizes[a]), []).append(a)
        self._groups = []
        for names in groups.values():
            Tg = torch.stack([T[a] for a in names], 2).permute(1, 2, 0, 3, 4)    # (C, G, A, M, M)
            Zg = torch.stack([model.observation[a].expand(A, C, -1, -1) for a in names], 2).permute(1, 2, 0, 3, 4)
            eye = torch.eye(Tg.shape[-1], dtype=Tg.dtype)
            active = ~((Tg == eye).flatten(3).all(-1) & (Zg == Zg[..., :1, :]).flatten(3).all(-1))  # (C, G, A)
            P = max(1, int(active.flatten(1).sum(-1).max()))
            g_at, a_at = torch.zeros(C, P, dtype=torch.long), torch.zeros(C, P, dtype=torch.long)
            used = torch.zeros(C, P, dtype=torch.bool)
            for c in range(C):
                gs, acts = torch.nonzero(active[c], as_tuple=True)
                g_at[c, :gs.numel()], a_at[c, :gs.numel()], used[c, :gs.numel()] = gs, acts, True
            rows = torch.arange(C).unsqueeze(-1)
            self._groups.append((names, g_at.to(dev), a_at.to(dev), used.to(dev),
                                 Tg[rows, g_at, a_at].to(dev), Zg[rows, g_at, a_at].to(dev)))

    def self_loops(self, td: TensorDictBase) -> torch.Tensor:
        """``(B, A)`` bool: the actions that are self-loops at each env's belief and context."""
        c = td.get(CONTEXT_KEY).long().reshape(-1)
        loop = self.stays[:, c].t().clone()
        for names, g_at, a_at, used, T, Z in self._groups:
            b = torch.stack([td.get(belief_key(a)).to(torch.float64).reshape(c.numel(), -1)
                             for a in names], 1)                                      # (B, G, M)
            g, act, Zc = g_at[c], a_at[c], Z[c]                                     # (B, P), (B, P, M, O)
            b = b.gather(1, g.unsqueeze(-1).expand(-1, -1, b.shape[-1]))            # (B, P, M)
            pred = torch.einsum("bpm,bpmn->bpn", b, T[c])                           # (B, P, M)
            # einsum, not (pred * Z).sum(-2): torch sums a dim of 2 slowly (4 ms against 0.9)
            p_obs = torch.einsum("bpm,bpmo->bpo", pred, Zc)                         # (B, P, O)
            post = pred.unsqueeze(-1) * Zc / p_obs.unsqueeze(-2).clamp_min(torch.finfo(torch.float64).tiny)
            moved = (post - b.unsqueeze(-1)).abs().amax(-2).masked_fill(p_obs <= self.tol, 0.0)
            moves = (((pred - b).abs().amax(-1) >= self.tol) | (moved.amax(-1) >= self.tol)) & used[c]
            hits = torch.zeros_like(loop, dtype=torch.long).scatter_add_(1, act, moves.long())
            loop &= hits == 0
        return loop

    def expected_reward(self, td: TensorDictBase, which: torch.Tensor) -> torch.Tensor:
        """``r(b, a) = Σ_n b(n) R(a, c, n)`` ``(B, A)`` float64 at the ``which`` ``(B, A)``
        entries (0 elsewhere), with ``b(n) = Π_i b_i(states[n, i])`` renormalized. An ``(a, c)``
        whose ``R`` is the same in every hidden state is read from a table; only the others
        (RockSample's Sample on a rock's cell) sum over the hidden states."""
        c = td.get(CONTEXT_KEY).long().reshape(-1)
        r = torch.where(which, self.fixed_reward[:, c].t(), 0.0)
        env, act = torch.nonzero(which & ~self.reward_fixed[:, c].t(), as_tuple=True)
        if env.numel():
            b = product_of_marginals([td.get(belief_key(a)).to(torch.float64).reshape(c.numel(), -1)[env]
                                      for a in self.attributes], self.states)        # (K, N)
            at = (act.cpu(), c[env].cpu())   # the model's tables stay where the model is
            R = (self._prob[at] * self._reward[at]).sum(-1).to(b.device)            # (K, N)
            r[env, act] = (b * R).sum(-1) / b.sum(-1).clamp_min(torch.finfo(torch.float64).tiny)
        return r

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.greedy_only and exploring():
            return tensordict
        q = tensordict.get("action_value")
        shape = q.shape
        # Flat (B, A) within; not detached: with learner.self_loop_target the TD loss reads it.
        q64 = q.to(torch.float64).reshape(-1, shape[-1])
        flat = tensordict.reshape(-1) if tensordict.batch_dims != 1 else tensordict
        loop = self.self_loops(flat)
        r = self.expected_reward(flat, loop)
        leave = q64.masked_fill(loop, float("-inf")).amax(-1, keepdim=True)
        stay = (r / (1.0 - self.gamma)).masked_fill(~loop, float("-inf")).amax(-1, keepdim=True)
        v = torch.maximum(leave, stay)
        backed = torch.where(loop & torch.isfinite(leave), r + self.gamma * v, q64).to(q.dtype).reshape(shape)
        action = backed.argmax(-1)
        return tensordict.update({"action_value": backed, "action": action,
                                  "chosen_action_value": backed.gather(-1, action.unsqueeze(-1))})
