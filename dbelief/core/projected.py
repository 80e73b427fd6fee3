"""The projected (Boyen–Koller) filter on any model: a factored belief, predicted and updated on
the joint that the knowledge ``K`` allows (docs/model.md §3b).

Between steps the belief is the factored one, the stacked marginals ``(..., k, M_max)``. One
step, over the model's ``N`` hidden states ``n`` with attribute values ``f_i(n)``:

1. ``q(n) ∝ K(n) Π_i g_i(f_i(n))`` with factors ``g`` fitted by ``sweeps`` sweeps of iterative
   proportional fitting from ``g = b`` so that ``q``'s marginals are the stored ``b``
   (``sweeps = 0``: the plain product ``K Π_i b_i``);
2. ``q'(n') = Σ_{n, s} prob[a, c, n, s] [successor[a, c, n, s] = n'] q(n)`` (the model's own
   dynamics);
3. ``q''(n') ∝ q'(n') Π_i Z_i(o_i | f_i(n'), a, c)``;
4. the new belief is the marginals of ``q''``.

At reset, ``q ∝ K Π_i b_init,i`` is updated with the first observation (steps 3-4). The joint is
formed per step and never stored: the state and the policy's input are the same marginals as
the factored filter's. Fallbacks: where ``K`` rules out every state that the beliefs allow
(step 1's normalizer is 0), ``q ∝ K``; where the prediction rules the observation out, each
marginal becomes its normalized likelihood, as in the factored filter (docs/model.md §3).

The fetch domain keeps a faster form of this step on its grid
(:class:`dbelief.domains.fetch.projected.GridProjectedFilter`, factorized through ``K`` and
``Z``); a test holds the two equal on the fetch model.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dbelief.core._ops import table_index
from dbelief.core.filter import FactoredBeliefFilter

__all__ = ["ProjectedFilter", "safe_div"]


def safe_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """``num / den`` where ``den > 0``, else 0, with finite gradients everywhere."""
    pos = den > 0
    return torch.where(pos, num / torch.where(pos, den, torch.ones_like(den)), torch.zeros_like(num))


class ProjectedFilter(FactoredBeliefFilter):
    """The projected filter of docs/model.md §3b on a
    :class:`~dbelief.core.model.FactoredPOMDP` (module docstring).

    Args:
        model: the model (its hidden states, dynamics and observation models).
        knowledge: ``K`` on the hidden states, ``(N,)`` non-negative, not all 0; ``None``: the
            model's ``support``; ``"uniform"``: all ones.
        sweeps: iterative-proportional-fitting sweeps of step 1 (``0``: ``K Π_i b_i``, which
            counts the knowledge twice, since the marginals already carry it).
        learnable_knowledge: hold ``K`` as ``sigmoid(K_logits)``, trainable, initialized from
            ``knowledge`` scaled into ``[smoothing, 1 - smoothing]``.
        smoothing: see ``learnable_knowledge``, in ``(0, 0.5)``.

    Shapes: the state ``(..., k, M_max)``; ``action``, ``context`` ``(...)``; ``obs``
    ``(..., k)``. Differentiable in the beliefs and a learnable ``K``.

    Examples:
        >>> from dbelief.domains.fetch import FetchMap, fetch_model
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = ProjectedFilter(fetch_model(m))
        >>> b = f.init(torch.tensor([[1, 1, 2]]), f.uniform_prior(torch.float64))
        >>> f.marginals(b)["l"]  # the knowledge ties the area to the cells
        tensor([[0.3279, 0.3279, 0.3442]], dtype=torch.float64)
    """

    def __init__(self, model, knowledge=None, sweeps: int = 1, learnable_knowledge: bool = False,
                 smoothing: float = 1e-3):
        super().__init__()
        if not (isinstance(sweeps, int) and not isinstance(sweeps, bool) and sweeps >= 0):
            raise ValueError(f"sweeps must be an integer >= 0, got {sweeps!r}")
        self.sweeps = sweeps
        N, S = model.n_states, model.n_successors
        if knowledge is None:
            K = model.support
        elif isinstance(knowledge, str):
            if knowledge != "uniform":
                raise ValueError(f"knowledge must be None, 'uniform' or an (N,) tensor, got {knowledge!r}")
            K = torch.ones(N, dtype=torch.float64)
        else:
            K = torch.as_tensor(knowledge, dtype=torch.float64)
        if tuple(K.shape) != (N,) or not torch.isfinite(K).all() or (K < 0).any() or not (K > 0).any():
            raise ValueError(f"knowledge must be ({N},), finite, non-negative and not all 0")
        self._attributes = tuple(model.attributes)
        self.sizes_ = dict(model.sizes)
        self.n_contexts = model.n_contexts
        # Each table keeps its own (A|1, C|1) layout: a broadcast dim is never copied.
        self.succ_broadcast = tuple(model.successor.shape[:2])
        self.prob_broadcast = tuple(model.prob.shape[:2])
        self.register_buffer("successor", model.successor.reshape(-1, N, S).clone())
        self.register_buffer("prob", model.prob.reshape(-1, N, S).clone())
        self.register_buffer("values", model.states.clone())
        M = self.max_size
        # Per attribute, the value of each hidden state in the stacked layout: row i * M_max + f.
        self.register_buffer("flat_values", (model.states + torch.arange(len(self._attributes)) * M).t().contiguous())
        onehot = torch.zeros(len(self._attributes), N, M, dtype=torch.float64)
        for k, a in enumerate(self._attributes):
            onehot[k, :, : self.sizes_[a]] = model.value_onehot(a)
        self.register_buffer("onehot", onehot)
        for a in self._attributes:
            # Z_t[a', c', o, f] = P(o | f, a', c')
            self.register_buffer(f"Z_{a}", model.observation[a].transpose(-1, -2).contiguous())
            self.register_buffer(f"Z0_{a}", model.observation0[a].transpose(-1, -2).contiguous())
        self.learnable_knowledge = bool(learnable_knowledge)
        if self.learnable_knowledge:
            if not 0.0 < float(smoothing) < 0.5:
                raise ValueError(f"smoothing must be in (0, 0.5), got {smoothing!r}")
            k = (K / K.max()).clamp(float(smoothing), 1.0 - float(smoothing))
            self.K_logits = nn.Parameter(torch.log(k) - torch.log1p(-k))
        else:
            self.register_buffer("K", K)

    @property
    def attributes(self) -> tuple[str, ...]:
        return self._attributes

    def sizes(self) -> dict[str, int]:
        return dict(self.sizes_)

    def knowledge(self) -> torch.Tensor:
        """``K`` on the hidden states, ``(N,)`` (differentiable in ``K_logits`` if learnable)."""
        return torch.sigmoid(self.K_logits) if self.learnable_knowledge else self.K

    # ------------------------------------------------------------------ the step's parts
    def _gather(self, stacked: torch.Tensor) -> torch.Tensor:
        """``(B, k, M_max)`` per-attribute values -> ``(B, k, N)``: each at ``f_i(n)``."""
        B = stacked.shape[0]
        flat = stacked.reshape(B, -1)
        return torch.stack([flat.index_select(1, v) for v in self.flat_values], 1)

    def _joint(self, b: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """Step 1: ``q (B, N)``, normalized; ``b`` ``(B, k, M_max)``."""
        onehot = self.onehot.to(b.dtype)                               # (k, N, M_max)
        # Each factor g_i on the hidden states, g_i(f_i(n)), as its own (B, N) tensor (a
        # product with the one-hot is the gather, exactly, and far cheaper than index_select).
        at = [b[:, i] @ onehot[i].mT for i in range(b.shape[1])]
        q = K * math.prod(at)
        for _ in range(self.sweeps):
            for i in range(len(at)):
                # K Π_{j≠i} g_j is q over g_i: O(N) per attribute instead of a k-fold product. A
                # g_i that is 0 is 0 exactly where b_i is, and there the new g_i is 0 whatever
                # this quotient says.
                others = safe_div(q, at[i])
                gi = safe_div(b[:, i], others @ onehot[i])            # (B, M_max)
                gi = safe_div(gi, gi.sum(-1, keepdim=True))
                at[i] = gi @ onehot[i].mT
                q = others * at[i]
            q = K * math.prod(at)   # once a sweep from the factors: rounding cannot build up
        z = q.sum(-1, keepdim=True)
        q = torch.where(z > 0, q, K.expand_as(q))
        return q / q.sum(-1, keepdim=True)

    def _predict(self, q, action, context) -> torch.Tensor:
        p = self.prob.to(q.dtype)[table_index(self.prob_broadcast, action, context)]
        succ = self.successor[table_index(self.succ_broadcast, action, context)]
        return torch.zeros_like(q).scatter_add(-1, succ.flatten(-2), (q.unsqueeze(-1) * p).flatten(-2))

    def _likelihoods(self, obs, action, context, first: bool) -> torch.Tensor:
        """``(B, k, M_max)``: each attribute's ``Z_i(o_i | ·)``, zero-padded."""
        M = self.max_size
        out = []
        for k, a in enumerate(self._attributes):
            o = obs[:, k]
            if first:
                Z0 = getattr(self, f"Z0_{a}")
                z = Z0[0][o] if Z0.shape[0] == 1 else Z0[context.long(), o]
            else:
                Z = getattr(self, f"Z_{a}")
                if Z.shape[0] * Z.shape[1] == 1:
                    z = Z[0, 0][o]
                else:
                    ai = action.long() if Z.shape[0] > 1 else torch.zeros_like(o)
                    ci = context.long() if Z.shape[1] > 1 else torch.zeros_like(o)
                    z = Z[ai, ci, o]
            out.append(nn.functional.pad(z, (0, M - z.shape[-1])))
        return torch.stack(out, 1)

    def _update(self, q2, lik, dtype):
        """Steps 3-4 on the predicted joint ``q2 (B, N)``: the new stacked marginals and the
        predictive log-likelihood ``(B,)``."""
        lik = lik.to(dtype)
        r = q2 * self._gather(lik).prod(1)
        z = r.sum(-1, keepdim=True)
        pos = z > 0
        marg = torch.einsum("bn,knm->bkm", r, self.onehot.to(dtype))
        fallback = safe_div(lik, lik.sum(-1, keepdim=True))
        out = torch.where(pos.unsqueeze(-1), marg / torch.where(pos, z, torch.ones_like(z)).unsqueeze(-1), fallback)
        tiny = torch.finfo(dtype).tiny
        return out, torch.log(torch.where(pos, z, torch.full_like(z, tiny))).squeeze(-1)

    # ------------------------------------------------------------------ the filter interface
    def step_with_likelihood(self, state, action, obs, context):
        """One step (docs/model.md §3b 1-4): ``(state', log_lik)``, ``log_lik (...)`` the
        predictive log-likelihood ``log Σ_n Z(o | n) q'(n)`` of ``obs``."""
        batch = state.shape[:-2]
        b = state.reshape(-1, *state.shape[-2:])
        a, c, o = action.reshape(-1), context.reshape(-1), obs.reshape(-1, obs.shape[-1])
        K = self.knowledge().to(b.dtype)
        q2 = self._predict(self._joint(b, K), a, c)
        out, ll = self._update(q2, self._likelihoods(o, a, c, first=False), b.dtype)
        return out.reshape(*batch, *out.shape[1:]), ll.reshape(batch)

    def step(self, state, action, obs, context) -> torch.Tensor:
        return self.step_with_likelihood(state, action, obs, context)[0]

    def init(self, obs: torch.Tensor, prior: torch.Tensor, context=None) -> torch.Tensor:
        """``q ∝ K Π_i b_init,i`` updated with ``o^0`` (no sweeps, no prediction); ``prior``
        ``(k, M_max)``, ``obs`` ``(..., k)``."""
        batch = obs.shape[:-1]
        o = obs.reshape(-1, obs.shape[-1])
        c = None if context is None else context.reshape(-1)
        b = prior.expand(o.shape[0], *prior.shape[-2:])
        K = self.knowledge().to(b.dtype)
        q = K * self._gather(b).prod(1)
        z = q.sum(-1, keepdim=True)
        q = torch.where(z > 0, q, K.expand_as(q))
        out, _ = self._update(q, self._likelihoods(o, None, c, first=True), b.dtype)
        return out.reshape(*batch, *out.shape[1:])

    def forward(self, state, obs, action, context):
        return self.step(state, action, obs, context)
