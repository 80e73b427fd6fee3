"""The factored Bayes filter (paper Eq. 1, corrected as in docs/model.md §3).

For each partially observable attribute ``i``::

    b_i^t(f') ∝ Z_i(o_i^t | f', a^{t-1}, c^{t-1}) · Σ_f T_i(f' | f, a^{t-1}, c^{t-1}) · b_i^{t-1}(f)

with ``c`` the fully observed context before the action (fetch: heading and holding). Beliefs
are ``(..., M)`` tensors; actions, contexts and observations are integer tensors of the batch
shape ``(...)``. :class:`FactoredFilter` is the :class:`~dbelief.core.filter.FactoredBeliefFilter`
that :class:`~dbelief.core.update.BeliefUpdate` drives: its state is the zero-padded stack
``(..., n_attr, M_max)`` of every attribute's belief. Build it from any
:class:`~dbelief.core.model.FactoredPOMDP` with :meth:`FactoredFilter.from_model`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from dbelief.core._ops import take_rows
from dbelief.core.filter import FactoredBeliefFilter

__all__ = ["BayesFilter", "FactoredFilter", "bayes_update", "bayes_update_general"]


def bayes_update(prior: torch.Tensor, lik: torch.Tensor) -> torch.Tensor:
    """``prior · lik``, normalized over the last dim; where that is 0 everywhere (the
    observation is ruled out by the prediction) the normalized likelihood (docs/model.md §3).

    Chooses between :func:`bayes_update_general` and its fast path, eager on the CPU: where no
    row is ruled out (nearly always) the fallback would add only zeros, so ``post / Σ post`` is
    returned after one host check (docs/bench.md, "Fast paths", gives what it buys).
    """
    post = lik * prior
    total = post.sum(-1, keepdim=True)
    if prior.device.type == "cpu" and not torch.compiler.is_compiling() and not bool((total == 0).any()):
        return post / total
    return _normalize_or_fall_back(post, total, lik)


def bayes_update_general(prior: torch.Tensor, lik: torch.Tensor) -> torch.Tensor:
    """:func:`bayes_update` on any device and traced: the fallback is added as
    ``lik · [Σ = 0]`` (exact zeros where the sum is not 0), with no ``torch.where`` over the
    whole belief and no host synchronization."""
    post = lik * prior
    return _normalize_or_fall_back(post, post.sum(-1, keepdim=True), lik)


def _normalize_or_fall_back(post: torch.Tensor, total: torch.Tensor, lik: torch.Tensor) -> torch.Tensor:
    """``post`` normalized, its rows whose ``total`` is 0 replaced by the normalized ``lik``."""
    post = torch.addcmul(post, lik, (total == 0).to(post.dtype))
    return post / post.sum(-1, keepdim=True)


def _as_observation_table(observation: torch.Tensor, M: int, name: str = "observation") -> torch.Tensor:
    """``(M, O)`` or ``(A|1, C|1, M, O)`` as the 4-D table."""
    Z = torch.as_tensor(observation)
    if Z.ndim == 2:
        Z = Z.view(1, 1, *Z.shape)
    if Z.ndim != 4 or Z.shape[-2] != M:
        raise ValueError(f"{name} must have shape ({M}, O) or (A|1, C|1, {M}, O) to match the "
                         f"transition, got {tuple(torch.as_tensor(observation).shape)}")
    return Z


class BayesFilter(nn.Module):
    """Predict/update for one attribute (docs/model.md §3).

    Args:
        transition: ``T[a, c, f, f'] = P(f' | f, a, c)``, shape ``(A, C, M, M)``.
        observation: ``Z[f, o] = P(o | f)``, ``(M, O)``, or ``Z[a, c, f, o]``,
            ``(A|1, C|1, M, O)`` where it depends on the action and the context before it.

    Where the update's normalizer is 0 (the observation is ruled out by the prediction) the
    belief becomes the normalized likelihood ``Z(o | ·)``.

    Examples:
        >>> T = torch.eye(2).expand(1, 1, 2, 2)
        >>> Z = torch.tensor([[0.8, 0.2], [0.2, 0.8]])
        >>> f = BayesFilter(T, Z)
        >>> b0 = f.reset(torch.tensor([0]))
        >>> b0
        tensor([[0.8000, 0.2000]])
        >>> f(b0, torch.tensor([1]), torch.tensor([0]), torch.tensor([0]))
        tensor([[0.5000, 0.5000]])
    """

    def __init__(self, transition: torch.Tensor, observation: torch.Tensor):
        super().__init__()
        transition = torch.as_tensor(transition)
        if transition.ndim != 4 or transition.shape[-1] != transition.shape[-2]:
            raise ValueError(f"transition must have shape (A, C, M, M), got {tuple(transition.shape)}")
        self.n_actions, self.n_contexts, M = transition.shape[:3]
        Z = _as_observation_table(observation, M)
        if Z.shape[0] not in (1, self.n_actions) or Z.shape[1] not in (1, self.n_contexts):
            raise ValueError(f"observation's leading dims {tuple(Z.shape[:2])} must be 1 or match "
                             f"the transition's ({self.n_actions}, {self.n_contexts})")
        # Flattened over (a, c) so one gather picks each env's matrix.
        self.register_buffer("T", transition.reshape(-1, M, M).clone())
        # Stored as Z^T, (A|1, C|1, O, M): the likelihood of observation o is a contiguous row.
        self.register_buffer("Z_t", Z.transpose(-1, -2).contiguous().clone())

    @property
    def size(self) -> int:
        return self.T.shape[-1]

    def _obs_condition(self, action, context):
        a = action if self.Z_t.shape[0] > 1 else torch.zeros_like(action)
        c = context if self.Z_t.shape[1] > 1 else torch.zeros_like(action)
        return a, c

    def likelihood(self, obs: torch.Tensor, action=None, context=None) -> torch.Tensor:
        """``Z(o | f, a, c)`` for every value ``f``: ``(..., M)``."""
        if self.Z_t.shape[0] * self.Z_t.shape[1] == 1:
            return self.Z_t[0, 0][obs]
        a, c = self._obs_condition(action, context)
        return self.Z_t[a.long(), c.long(), obs]

    def predict(self, belief, action, context) -> torch.Tensor:
        """``Σ_f T(f' | f, a, c) b(f)``."""
        T = self.T.to(belief.dtype)[action.long() * self.n_contexts + context.long()]
        return (belief.unsqueeze(-2) @ T).squeeze(-2)

    def update(self, prior: torch.Tensor, obs: torch.Tensor, action=None, context=None) -> torch.Tensor:
        """Bayes' rule with the observation ``obs``; falls back to the likelihood where the
        prior rules the observation out."""
        return bayes_update(prior, self.likelihood(obs, action, context).to(prior.dtype))

    def log_normalizer(self, prior: torch.Tensor, obs: torch.Tensor, action=None, context=None) -> torch.Tensor:
        """``log Σ_f Z(o | f) prior(f)``, ``(...)``: the log of :meth:`update`'s normalizer, the
        predictive log-likelihood of ``obs`` under a predicted (or initial) belief ``prior``
        ``(..., M)`` (docs/model.md §3d). Where the prior rules ``obs`` out it is the log of the
        dtype's smallest normal number."""
        z = (self.likelihood(obs, action, context).to(prior.dtype) * prior).sum(-1)
        return torch.log(z.clamp_min(torch.finfo(z.dtype).tiny))

    def reset(self, obs: torch.Tensor, init: torch.Tensor | None = None, dtype=None) -> torch.Tensor:
        """``b^0 ∝ Z(o^0 | f) b_init(f)``: the first observation, with no prediction step
        (the observation model of action 0 and context 0; ``init`` defaults to uniform)."""
        dtype = dtype or (init.dtype if init is not None else torch.get_default_dtype())
        if init is None:
            init = torch.full((self.size,), 1.0 / self.size, dtype=dtype, device=obs.device)
        prior = init.to(dtype).expand(*obs.shape, self.size)
        zero = torch.zeros_like(obs)
        return self.update(prior, obs, zero, zero)

    def forward(self, belief, obs, action, context) -> torch.Tensor:
        return self.update(self.predict(belief, action, context), obs, action, context)


class FactoredFilter(FactoredBeliefFilter):
    """One :class:`BayesFilter` per partially observable attribute (docs/model.md §3), stepped
    together on the stacked state ``(..., n_attr, M_max)``.

    Args:
        filters: maps attribute name to its filter (all with the same ``(A, C)``).
        learnable_transitions: hold the stacked transition tensors as trainable row-softmax
            logits (``T_logits``); entries that are 0 in the given tensors stay 0. Otherwise
            they are the fixed buffer ``T_stack``.
        observation0: ``{name: (C|1, M, O)}``, the first observation's model (default: each
            filter's observation model at action 0).

    :meth:`init` and :meth:`step` act on the stacked state in one gather, one batched matrix
    product and one update for every attribute. Every step is differentiable in the beliefs
    (and in ``T_logits``).

    Examples:
        >>> from dbelief.domains.fetch import FetchMap, fetch_model
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = FactoredFilter.from_model(fetch_model(m))
        >>> b0 = f.init(torch.tensor([[0, 0, 2]]), f.uniform_prior())
        >>> b0.shape  # (batch, n_attr, M_max)
        torch.Size([1, 3, 3])
        >>> # Move (2) South (context d * 2 + h = 4) from row 0 always reaches row 1 here
        >>> f.step(b0, torch.tensor([2]), torch.tensor([[1, 0, 2]]), torch.tensor([4]))[0, 0]
        tensor([0., 1., 0.])
    """

    def __init__(self, filters: Mapping[str, BayesFilter], learnable_transitions: bool = False,
                 observation0: Mapping[str, torch.Tensor] | None = None):
        super().__init__()
        self.filters = nn.ModuleDict(dict(filters))
        shapes = {(f.n_actions, f.n_contexts) for f in self.filters.values()}
        if len(shapes) != 1:
            raise ValueError(f"all attributes need the same (A, C) conditioning, got {shapes}")
        self.n_actions, self.n_contexts = shapes.pop()
        # Zero-padded stacks of every attribute's T and Z^T, so the batched step is one gather,
        # one matmul and one update for all attributes. Padded values have zero probability and
        # zero likelihood, so they stay at zero.
        M = self.max_size
        K = self.n_actions * self.n_contexts
        n = len(self.filters)
        fs = list(self.filters.values())
        za = max(f.Z_t.shape[0] for f in fs)
        zc = max(f.Z_t.shape[1] for f in fs)
        O = max(f.Z_t.shape[2] for f in fs)
        T = torch.zeros(n, K, M, M, dtype=torch.float64)
        Z = torch.zeros(n, za, zc, O, M, dtype=torch.float64)
        Z0 = torch.zeros(n, 1 if observation0 is None else max(
            _as_z0(observation0[a]).shape[0] for a in self.filters), O, M, dtype=torch.float64)
        for k, (name, f) in enumerate(self.filters.items()):
            T[k, :, : f.size, : f.size] = f.T
            o = f.Z_t.shape[2]
            Z[k, :, :, :o, : f.size] = f.Z_t.expand(za, zc, o, f.size)
            if observation0 is None:
                Z0[k, :, :o, : f.size] = f.Z_t[0, :1].expand(Z0.shape[1], o, f.size)
            else:
                z0 = _as_z0(observation0[name]).transpose(-1, -2)
                Z0[k, :, : z0.shape[1], : f.size] = z0.expand(Z0.shape[1], *z0.shape[1:])
        T = T.reshape(n * K, M, M)
        self.learnable_transitions = bool(learnable_transitions)
        if self.learnable_transitions:
            self.register_buffer("T_support", T > 0)
            self.T_logits = nn.Parameter(torch.log(torch.where(T > 0, T, torch.ones_like(T))))
        else:
            self.register_buffer("T_stack", T)
        self.z_actions, self.z_contexts, self.n_obs = za, zc, O
        self.register_buffer("Z_stack", Z.reshape(-1, M))
        self.register_buffer("Z0_stack", Z0.reshape(-1, M))
        self.z0_contexts = Z0.shape[1]
        self.register_buffer("attr_offset", torch.arange(n) * K)
        self.register_buffer("obs_offset", torch.arange(n) * (za * zc * O))
        self.register_buffer("obs0_offset", torch.arange(n) * (Z0.shape[1] * O))
        self._n_cond = K
        # Which conditions leave a belief unchanged (refresh): the prediction's fast path.
        self.register_buffer("row_identity", torch.zeros(n * K, dtype=torch.bool), persistent=False)
        self._any_identity = False
        self.refresh()
        self.register_load_state_dict_post_hook(lambda module, keys: module.refresh())

    @classmethod
    def from_model(cls, model, learnable_transitions: bool = False) -> FactoredFilter:
        """The filter of a :class:`~dbelief.core.model.FactoredPOMDP`: its per-attribute
        transitions (:meth:`~dbelief.core.model.FactoredPOMDP.factored_transition`) and
        observation models."""
        T = model.factored_transition()
        return cls({a: BayesFilter(T[a], model.observation[a]) for a in model.attributes},
                   learnable_transitions=learnable_transitions, observation0=model.observation0)

    def refresh(self) -> None:
        """Re-derive :attr:`row_identity` from the fixed transitions: ``row_identity[i * K + c]``
        says that condition ``c``'s ``T`` is the identity on attribute ``i``'s values (fetch:
        every action but Move; a Move along a row leaves the row's belief as it is). Called on
        construction, by :meth:`set_transitions` and after ``load_state_dict``."""
        if self.learnable_transitions:
            return
        n, K, M = len(self.filters), self._n_cond, self.max_size
        eye = torch.zeros(n, M, M, dtype=self.T_stack.dtype, device=self.T_stack.device)
        for k, f in enumerate(self.filters.values()):
            eye[k, range(f.size), range(f.size)] = 1
        rows = (self.T_stack.view(n, K, M, M) == eye.unsqueeze(1)).flatten(-2).all(-1)
        self.row_identity = rows.reshape(-1).to(self.row_identity.device)
        self._any_identity = bool(rows.any())

    def transitions(self) -> torch.Tensor:
        """The stacked ``T``, ``(n_attr * A * C, M_max, M_max)``; zero rows on padded values."""
        if not self.learnable_transitions:
            return self.T_stack
        support = self.T_support
        row_ok = support.any(-1, keepdim=True)
        # Padded rows have no support; they get finite logits (then zeroed) so that no softmax
        # of an all -inf row produces NaN, in the value or the gradient.
        masked = torch.where(support, self.T_logits, torch.full_like(self.T_logits, -math.inf))
        masked = torch.where(row_ok, masked, torch.zeros_like(masked))
        return torch.where(row_ok, torch.softmax(masked, -1), torch.zeros_like(masked))

    def set_transitions(self, T: torch.Tensor) -> None:
        """Replace the fixed stacked transitions (e.g. fitted ones) and each attribute's ``T``.

        Raises:
            ValueError: if this filter's transitions are learnable, or ``T`` does not have the
                stacked shape, or a row of a real value is not a distribution.
        """
        if self.learnable_transitions:
            raise ValueError("set_transitions needs fixed transitions (learnable_transitions=False)")
        T = torch.as_tensor(T, dtype=self.T_stack.dtype).to(self.T_stack.device)
        if T.shape != self.T_stack.shape:
            raise ValueError(
                f"transitions have shape {tuple(T.shape)}, this filter needs {tuple(self.T_stack.shape)}"
            )
        K = self._n_cond
        for k, f in enumerate(self.filters.values()):
            block = T[k * K:(k + 1) * K, : f.size, : f.size]
            if not torch.isfinite(block).all() or (block < 0).any() or \
                    ((block.sum(-1) - 1).abs() > 1e-6).any():
                raise ValueError(f"transitions of {list(self.filters)[k]!r} are not row-stochastic")
        self.T_stack.copy_(T)
        for k, f in enumerate(self.filters.values()):
            f.T.copy_(T[k * K:(k + 1) * K, : f.size, : f.size].to(f.T))
        self.refresh()

    @property
    def attributes(self) -> tuple[str, ...]:
        return tuple(self.filters.keys())

    def sizes(self) -> dict[str, int]:
        return {a: f.size for a, f in self.filters.items()}

    def likelihood(self, obs: torch.Tensor, dtype, action=None, context=None) -> torch.Tensor:
        """``Z_i(o_i | f, a, c)`` of every attribute, ``(..., n_attr, M_max)``; ``obs``
        ``(..., n_attr)``, ``action`` and ``context`` ``(...)`` (unused where no attribute's
        observation model depends on them)."""
        cond = 0
        if self.z_actions > 1:
            cond = action.long() * self.z_contexts
        if self.z_contexts > 1:
            cond = cond + context.long()
        index = obs + self.obs_offset
        if self.z_actions * self.z_contexts > 1:
            index = index + (cond * self.n_obs).unsqueeze(-1)
        return take_rows(self.Z_stack.to(dtype), index)

    def init_likelihood(self, obs: torch.Tensor, dtype, context=None) -> torch.Tensor:
        """The first observation's ``Z^0_i(o_i | f, c)``, ``(..., n_attr, M_max)``."""
        index = obs + self.obs0_offset
        if self.z0_contexts > 1:
            index = index + (context.long() * self.n_obs).unsqueeze(-1)
        return take_rows(self.Z0_stack.to(dtype), index)

    def init(self, obs: torch.Tensor, prior: torch.Tensor, context=None) -> torch.Tensor:
        """``b^0 ∝ Z^0(o^0 | f) b_init(f)`` on stacked beliefs; ``prior`` is ``(n_attr, M_max)``
        (or batched like ``obs``)."""
        return bayes_update(prior.expand(*obs.shape, prior.shape[-1]),
                            self.init_likelihood(obs, prior.dtype, context))

    def step(self, state, action, obs, context) -> torch.Tensor:
        """The filter step of every attribute at once on stacked beliefs (paper Eq. 1).

        Args:
            state: ``(..., n_attr, M_max)`` (see :meth:`stack`), zero on padded values.
            action, context: ``(...)``, of the step before ``obs``.
            obs: ``(..., n_attr)`` observed values.
        """
        return bayes_update(self.predict(state, action, context),
                            self.likelihood(obs, state.dtype, action, context))

    def condition(self, action, context) -> torch.Tensor:
        """The index ``a * C + c`` of each env's transition matrices, ``(...)``."""
        return action.long() * self.n_contexts + context.long()

    def predict(self, state, action, context) -> torch.Tensor:
        """The prediction ``Σ_f T_i(f' | f, a, c) b_i(f)`` of every attribute (paper Eq. 1), on
        stacked beliefs ``(..., n_attr, M_max)``; ``action``, ``context`` ``(...)``.

        Chooses between :meth:`predict_all` and its fast path, eager on the CPU where some
        condition's ``T`` is the identity: only the (env, attribute) rows that move are
        predicted (fetch: three actions in four move nothing), each product ``b T`` as ``M``
        multiply-adds over all those rows at once (``T``'s rows taken as ``(M, rows, M)``
        slices), which at thousands of rows runs faster than a batched product of so many
        small matrices. docs/bench.md, "Fast paths", gives what it buys. The subset has a
        data-dependent size, which would cost a GPU a host sync and ``torch.compile`` a graph
        break, so there every row is predicted."""
        if not (self._any_identity and state.device.type == "cpu" and not torch.compiler.is_compiling()):
            return self.predict_all(state, action, context)
        cond = self.condition(action, context)
        M = state.shape[-1]
        flat = state.reshape(-1, M)
        t_rows = (cond.reshape(-1, 1) + self.attr_offset).reshape(-1)
        idx = (~self.row_identity.index_select(0, t_rows)).nonzero().squeeze(-1)
        T = self.transitions().index_select(0, t_rows.index_select(0, idx)).to(state.dtype).transpose(0, 1)  # (M, rows, M)
        b = flat.index_select(0, idx).t()  # (M, rows)
        moved = T[0] * b[0].unsqueeze(-1)
        for k in range(1, M):
            moved += T[k] * b[k].unsqueeze(-1)
        return flat.index_copy(0, idx, moved).reshape(state.shape)

    def predict_all(self, state, action, context) -> torch.Tensor:
        """:meth:`predict` on every row: one gather and one batched matrix product (any
        device, traced, learnable ``T``)."""
        cond = self.condition(action, context)
        T_all = self.transitions().to(state.dtype)
        return (state.unsqueeze(-2) @ take_rows(T_all, cond.unsqueeze(-1) + self.attr_offset)).squeeze(-2)

    def log_normalizers(self, prior: torch.Tensor, obs: torch.Tensor, action=None, context=None) -> torch.Tensor:
        """``log Σ_f Z_i(o_i | f) prior_i(f)`` of every attribute, ``(..., n_attr)``: the log of
        each update's normalizer for a predicted (:meth:`predict`) stacked belief ``prior``
        ``(..., n_attr, M_max)`` and ``obs`` ``(..., n_attr)``. Their sum is the factored
        filter's predictive log-likelihood of ``obs`` (docs/model.md §3d). Where a prior rules
        its observation out the entry is the log of the dtype's smallest normal number."""
        z = (self.likelihood(obs, prior.dtype, action, context) * prior).sum(-1)
        return torch.log(z.clamp_min(torch.finfo(z.dtype).tiny))

    def forward(self, state, obs, action, context):
        """One step on the stacked state (:meth:`step`, with the arguments in module order)."""
        return self.step(state, action, obs, context)


def _as_z0(Z0) -> torch.Tensor:
    Z0 = torch.as_tensor(Z0, dtype=torch.float64)
    return Z0.unsqueeze(0) if Z0.ndim == 2 else Z0
