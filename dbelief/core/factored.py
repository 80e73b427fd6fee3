"""The factored Bayes filter (paper Eq. 1, corrected as in model §3).

For each partially observable attribute ``i``::

    b_i^t(f') ∝ Z_i(o_i^t | f') · Σ_f T_i(f' | f, a^{t-1}, d^{t-1}, h^{t-1}) · b_i^{t-1}(f)

Beliefs are ``(..., M)`` tensors; actions, headings, holding flags and observations are integer
(or bool) tensors of the batch shape ``(...)``. :class:`FactoredFilter` is the
:class:`~dbelief.core.filter.FactoredBeliefFilter` that :class:`~dbelief.core.update.BeliefUpdate`
drives: its state is the zero-padded stack ``(..., n_attr, M_max)`` of every attribute's belief.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from dbelief.core._ops import take_rows
from dbelief.core.filter import FactoredBeliefFilter

__all__ = ["BayesFilter", "FactoredFilter", "bayes_update"]

#: ``torch.bmm`` on the CPU multiplies ``(1, M) @ (M, M)`` matrices by its own plain loop (a
#: multiply then an add per term, in order) while ``M * M`` is below this; above, by BLAS.
_BMM_PLAIN_LOOP = 400


def bayes_update(prior: torch.Tensor, lik: torch.Tensor) -> torch.Tensor:
    """``prior · lik``, normalized over the last dim; where that is 0 everywhere (the
    observation is ruled out by the prediction) the normalized likelihood (model §3).

    The fallback is added as ``lik · [Σ = 0]`` rather than chosen by ``torch.where``: where the
    sum is not 0 that adds exact zeros (the result is bit for bit ``post / Σ post``), and a
    ``where`` over the whole belief costs far more than a multiply on the CPU. Eager on the
    CPU, where no row is ruled out (nearly always) the fallback is skipped: it would add only
    zeros (the likelihood is finite), so ``post`` and its sum would stay as they are.
    """
    post = lik * prior
    total = post.sum(-1, keepdim=True)
    ruled_out = total == 0
    if post.device.type == "cpu" and not torch.compiler.is_compiling() and not bool(ruled_out.any()):
        return post / total
    post = torch.addcmul(post, lik, ruled_out.to(post.dtype))
    return post / post.sum(-1, keepdim=True)


def _after_load(module, incompatible_keys) -> None:
    module.refresh()


class BayesFilter(nn.Module):
    """Predict/update for one attribute (model §3).

    Args:
        transition: ``T[a, d, h, f, f'] = P(f' | f, a, d, h)``, shape ``(A, D, 2, M, M)``.
        observation: ``Z[f, o] = P(o | f)``, shape ``(M, M_o)``.

    Where the update's normalizer is 0 (the observation is ruled out by the prediction) the
    belief becomes the normalized likelihood ``Z(o | ·)``.

    Examples:
        >>> T = torch.eye(2).expand(1, 1, 2, 2, 2)
        >>> Z = torch.tensor([[0.8, 0.2], [0.2, 0.8]])
        >>> f = BayesFilter(T, Z)
        >>> b0 = f.reset(torch.tensor([0]))
        >>> b0
        tensor([[0.8000, 0.2000]])
        >>> f(b0, torch.tensor([1]), torch.tensor([0]), torch.tensor([0]), torch.tensor([0]))
        tensor([[0.5000, 0.5000]])
    """

    def __init__(self, transition: torch.Tensor, observation: torch.Tensor):
        super().__init__()
        transition = torch.as_tensor(transition)
        observation = torch.as_tensor(observation)
        if transition.ndim != 5 or transition.shape[-1] != transition.shape[-2]:
            raise ValueError(
                f"transition must have shape (A, D, 2, M, M), got {tuple(transition.shape)}"
            )
        M = transition.shape[-1]
        if observation.ndim != 2 or observation.shape[0] != M:
            raise ValueError(
                f"observation must have shape ({M}, M_o) to match transition, got "
                f"{tuple(observation.shape)}"
            )
        self.n_actions, self.n_headings, self.n_holding = transition.shape[:3]
        # Flattened over (a, d, h) so one gather picks each env's matrix.
        self.register_buffer("T", transition.reshape(-1, M, M).clone())
        # Stored as Z^T so the likelihood of observation o is the contiguous row Z_t[o].
        self.register_buffer("Z_t", observation.t().contiguous().clone())

    @property
    def size(self) -> int:
        return self.T.shape[-1]

    def likelihood(self, obs: torch.Tensor) -> torch.Tensor:
        """``Z(o | f)`` for every value ``f``: ``(..., M)``."""
        return self.Z_t[obs]

    def predict(self, belief, action, heading, holding) -> torch.Tensor:
        """``Σ_f T(f' | f, a, d, h) b(f)``."""
        idx = (action * self.n_headings + heading) * self.n_holding + holding.long()
        T = self.T.to(belief.dtype)[idx]
        return (belief.unsqueeze(-2) @ T).squeeze(-2)

    def update(self, prior: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Bayes' rule with the observation ``obs``; falls back to the likelihood where the
        prior rules the observation out."""
        lik = self.likelihood(obs).to(prior.dtype)
        return bayes_update(prior, lik)

    def log_normalizer(self, prior: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``log Σ_f Z(o | f) prior(f)``, ``(...)``: the log of :meth:`update`'s normalizer, the
        predictive log-likelihood of ``obs`` under a predicted (or initial) belief ``prior``
        ``(..., M)`` (model §3d). Where the prior rules ``obs`` out it is the log of the dtype's
        smallest normal number (as the projected filter's, model §3b)."""
        z = (self.likelihood(obs).to(prior.dtype) * prior).sum(-1)
        return torch.log(z.clamp_min(torch.finfo(z.dtype).tiny))

    def reset(self, obs: torch.Tensor, init: torch.Tensor | None = None, dtype=None) -> torch.Tensor:
        """``b^0 ∝ Z(o^0 | f) b_init(f)``: the first observation, with no prediction step.

        ``init`` defaults to uniform.
        """
        dtype = dtype or (init.dtype if init is not None else torch.get_default_dtype())
        if init is None:
            init = torch.full((self.size,), 1.0 / self.size, dtype=dtype, device=obs.device)
        prior = init.to(dtype).expand(*obs.shape, self.size)
        return self.update(prior, obs)

    def forward(self, belief, obs, action, heading, holding) -> torch.Tensor:
        return self.update(self.predict(belief, action, heading, holding), obs)


class FactoredFilter(FactoredBeliefFilter):
    """One :class:`BayesFilter` per partially observable attribute (model §3), stepped together.

    Args:
        filters: maps attribute name (``"x"``, ``"y"``, ``"l"``) to its filter.
        learnable_transitions: hold the stacked transition tensors as trainable row-softmax
            logits (``T_logits``); entries that are 0 in the given tensors stay 0 (a free cell
            can only reach its neighbours, so the map's support contains every real
            transition). Otherwise they are the fixed buffer ``T_stack``.

    :meth:`init` and :meth:`step` act on the stacked state ``(..., n_attr, M_max)``
    (:meth:`stack`) in one gather, one batched matrix product and one update for every
    attribute; :meth:`reset` and ``forward`` take and return dicts keyed by attribute. Every
    step is differentiable in the beliefs (and in ``T_logits``).

    Examples:
        >>> from dbelief.envs.grid import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = FactoredFilter.from_map(m)
        >>> b0 = f.init(torch.tensor([[0, 0, 2]]), f.uniform_prior())
        >>> b0.shape  # (batch, n_attr, M_max)
        torch.Size([1, 3, 3])
        >>> # Move South from row 0 always reaches row 1 here; b_x is padded to M_max = 3
        >>> f.step(b0, torch.tensor([2]), torch.tensor([[1, 0, 2]]), torch.tensor([2]), torch.tensor([False]))[0, 0]
        tensor([0., 1., 0.])
    """

    def __init__(self, filters: Mapping[str, BayesFilter], learnable_transitions: bool = False):
        super().__init__()
        self.filters = nn.ModuleDict(dict(filters))
        shapes = {(f.n_actions, f.n_headings, f.n_holding) for f in self.filters.values()}
        if len(shapes) != 1:
            raise ValueError(f"all attributes need the same (A, D, 2) conditioning, got {shapes}")
        self.n_actions, self.n_headings, self.n_holding = shapes.pop()
        # Zero-padded stacks of every attribute's T and Z^T, so the batched step is one gather,
        # one matmul and one update for all attributes. Padded values have zero probability and
        # zero likelihood, so they stay at zero.
        M = self.max_size
        K = next(iter(self.filters.values())).T.shape[0]
        n = len(self.filters)
        T = torch.zeros(n, K, M, M, dtype=torch.float64)
        Z = torch.zeros(n, max(f.Z_t.shape[0] for f in self.filters.values()), M, dtype=torch.float64)
        for k, f in enumerate(self.filters.values()):
            T[k, :, : f.size, : f.size] = f.T
            Z[k, : f.Z_t.shape[0], : f.size] = f.Z_t
        T = T.reshape(n * K, M, M)
        self.learnable_transitions = bool(learnable_transitions)
        if self.learnable_transitions:
            self.register_buffer("T_support", T > 0)
            self.T_logits = nn.Parameter(torch.log(torch.where(T > 0, T, torch.ones_like(T))))
        else:
            self.register_buffer("T_stack", T)
        self.register_buffer("Z_stack", Z)
        self.register_buffer("attr_offset", torch.arange(n) * K)
        self.register_buffer("obs_offset", torch.arange(n) * Z.shape[1])
        self._n_cond = K
        # Derived from T_stack, refreshed where it changes (set_transitions, load_state_dict).
        self.register_buffer("identity", torch.zeros(K, dtype=torch.bool), persistent=False)
        self.register_buffer("row_identity", torch.zeros(n * K, dtype=torch.bool), persistent=False)
        self._any_identity = False
        # T_stack laid out (M_max, n_attr * K, M_max) for _predict_moving, with the T_stack
        # (memory, version, dtype) it was made from.
        self._k_major = None
        self.refresh()
        self.register_load_state_dict_post_hook(_after_load)

    @classmethod
    def from_map(cls, fetch_map, learnable_transitions: bool = False) -> FactoredFilter:
        """The map-derived filter: ``T`` and ``Z`` from :class:`~dbelief.envs.grid.FetchMap`."""
        from dbelief.envs.grid import ATTRIBUTES

        return cls({
            a: BayesFilter(fetch_map.transition_tensor(a), fetch_map.observation_matrix(a))
            for a in ATTRIBUTES
        }, learnable_transitions=learnable_transitions)

    def refresh(self) -> None:
        """Re-derive :attr:`identity` and :attr:`row_identity` from the fixed transitions:
        ``identity[c]`` says that condition ``c``'s ``T`` is the identity on every attribute's
        values, so its prediction leaves a belief unchanged (in the map-derived filter, every
        action but Move); ``row_identity[i * K + c]`` says it of attribute ``i`` alone (a Move
        along a row leaves the row's belief as it is). Called on construction, by
        :meth:`set_transitions` and after ``load_state_dict``."""
        if self.learnable_transitions:
            return
        n, K, M = len(self.filters), self._n_cond, self.max_size
        eye = torch.zeros(n, M, M, dtype=self.T_stack.dtype, device=self.T_stack.device)
        for k, f in enumerate(self.filters.values()):
            eye[k, range(f.size), range(f.size)] = 1
        T = self.T_stack.view(n, K, M, M)
        rows = (T == eye.unsqueeze(1)).flatten(-2).all(-1)  # (n_attr, K)
        self.identity = rows.all(0).to(self.identity.device)
        self.row_identity = rows.reshape(-1).to(self.row_identity.device)
        self._any_identity = bool(rows.any())

    def transitions(self) -> torch.Tensor:
        """The stacked ``T``, ``(n_attr * K, M_max, M_max)``; zero rows on padded values."""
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

    def condition(self, action, heading, holding) -> torch.Tensor:
        """The index ``(a, d, h)`` of each env's transition matrix, ``(...)``."""
        return (action * self.n_headings + heading) * self.n_holding + holding.long()

    def likelihood(self, obs: torch.Tensor, dtype) -> torch.Tensor:
        """``Z_i(o_i | f)`` of every attribute, ``(..., n_attr, M_max)``; ``obs`` ``(..., n_attr)``."""
        return take_rows(self.Z_stack.to(dtype).flatten(0, 1), obs + self.obs_offset)

    def init(self, obs: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """``b^0 ∝ Z(o^0 | f) b_init(f)`` on stacked beliefs; ``prior`` is ``(n_attr, M_max)``
        (or batched like ``obs``)."""
        return bayes_update(prior.expand(*obs.shape, prior.shape[-1]), self.likelihood(obs, prior.dtype))

    def step(self, state, action, obs, heading, holding) -> torch.Tensor:
        """The filter step of every attribute at once on stacked beliefs (paper Eq. 1).

        Args:
            state: ``(..., n_attr, M_max)`` (see :meth:`stack`), zero on padded values.
            action, heading, holding: ``(...)``, of the step before ``obs``.
            obs: ``(..., n_attr)`` observed values.
        """
        return bayes_update(self.predict(state, action, heading, holding), self.likelihood(obs, state.dtype))

    def predict(self, state, action, heading, holding) -> torch.Tensor:
        """The prediction ``Σ_f T_i(f' | f, a, d, h) b_i(f)`` of every attribute (paper Eq. 1),
        on stacked beliefs ``(..., n_attr, M_max)``; ``action``, ``heading``, ``holding`` ``(...)``."""
        cond = self.condition(action, heading, holding)
        T_all = self.transitions().to(state.dtype)
        if self._any_identity and state.device.type == "cpu" and not torch.compiler.is_compiling():
            return self._predict_moving(state, cond, T_all)
        return (state.unsqueeze(-2) @ take_rows(T_all, cond.unsqueeze(-1) + self.attr_offset)).squeeze(-2)

    def log_normalizers(self, prior: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """``log Σ_f Z_i(o_i | f) prior_i(f)`` of every attribute, ``(..., n_attr)``: the log of
        each update's normalizer for a predicted (:meth:`predict`) or initial stacked belief
        ``prior`` ``(..., n_attr, M_max)`` and ``obs`` ``(..., n_attr)``. Their sum is the
        factored filter's predictive log-likelihood of ``obs`` (model §3d). Where a prior rules
        its observation out the entry is the log of the dtype's smallest normal number."""
        z = (self.likelihood(obs, prior.dtype) * prior).sum(-1)
        return torch.log(z.clamp_min(torch.finfo(z.dtype).tiny))

    def _predict_moving(self, state, cond, T_all) -> torch.Tensor:
        """The prediction computed only for the rows (env, attribute) whose ``T`` moves the
        belief; the others' prior is their belief (``b @ I = b`` exactly, padded values being 0).

        Eager CPU only: on the default map three actions in four skip every attribute, and a
        Move along a row or a column skips one more. The subset has a data-dependent size,
        which would cost a GPU a host synchronization and ``torch.compile`` a graph break, so
        there every env is predicted.

        The product ``b (1, M) @ T (M, M)`` of each row is written as the sum over ``k`` in
        order of the products ``b_k T_kj`` (one multiply, then one add each), which is how
        ``torch.bmm`` computes matrices this small on the CPU (its plain loop below 400
        multiply-adds per matrix), so the bits are those of the batched matrix product
        (a test compares the two). Laid out ``(k, rows, j)``, each of the ``2 M - 1`` ops runs
        over all the rows at once instead of one small matrix after another. Larger matrices
        (``M_max >= 20``) go to ``torch.bmm``, row by row."""
        M = state.shape[-1]
        flat = state.reshape(-1, M)  # (B * n_attr, M): one row per env and attribute
        t_rows = (cond.reshape(-1, 1) + self.attr_offset).reshape(-1)  # the T row of each
        idx = (~self.row_identity.index_select(0, t_rows)).nonzero().squeeze(-1)
        t_rows = t_rows.index_select(0, idx)
        if M * M >= _BMM_PLAIN_LOOP:
            moved = (flat.index_select(0, idx).unsqueeze(-2) @ T_all.index_select(0, t_rows)).squeeze(-2)
        else:
            T = self._transitions_k_major(T_all).index_select(1, t_rows)  # (M, r, M)
            b = flat.index_select(0, idx).t()  # (M, r)
            moved = T[0] * b[0].unsqueeze(-1)
            for k in range(1, M):
                moved += T[k] * b[k].unsqueeze(-1)
        return flat.index_copy(0, idx, moved).reshape(state.shape)

    def _transitions_k_major(self, T_all: torch.Tensor) -> torch.Tensor:
        """``T_all`` ``(n_attr * K, M, M)`` as ``(M, n_attr * K, M)`` (the row index ``k``
        first), made again unless ``T_all`` is the very tensor of the last call, unmodified
        since (its in-place version counter). The cache holds that tensor, so no other one
        can take its memory meanwhile."""
        cached = self._k_major
        if cached is None or cached[0] is not T_all or cached[1] != T_all._version:
            cached = self._k_major = (T_all, T_all._version, T_all.permute(1, 0, 2).contiguous())
        return cached[2]

    def reset(self, obs: Mapping[str, torch.Tensor], init: Mapping[str, torch.Tensor | None], dtype=None):
        """:meth:`BayesFilter.reset` of every attribute, on dicts keyed by attribute."""
        return {a: f.reset(obs[a], init.get(a), dtype) for a, f in self.filters.items()}

    def forward(self, beliefs, obs, action, heading, holding):
        """One step on dicts keyed by attribute (``beliefs``, ``obs``)."""
        if self.learnable_transitions:
            # The per-attribute filters hold the initial T; the learned one is in the stack.
            stacked = self.step(
                self.stack(beliefs), action, torch.stack([obs[a] for a in self.attributes], -1),
                heading, holding,
            )
            return self.unstack(stacked)
        return {
            a: f(beliefs[a], obs[a], action, heading, holding) for a, f in self.filters.items()
        }
