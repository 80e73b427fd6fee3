"""The factored Bayes filter (paper Eq. 1, corrected as in SPEC §3).

For each partially observable attribute ``i``::

    b_i^t(f') ∝ Z_i(o_i^t | f') · Σ_f T_i(f' | f, a^{t-1}, d^{t-1}, h^{t-1}) · b_i^{t-1}(f)

Beliefs are ``(..., M)`` tensors; actions, headings, holding flags and observations are integer
(or bool) tensors of the batch shape ``(...)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

__all__ = ["BayesFilter", "FactoredFilter", "bayes_update"]


def bayes_update(prior: torch.Tensor, lik: torch.Tensor) -> torch.Tensor:
    """``prior · lik``, normalized over the last dim; where that is 0 everywhere (the
    observation is ruled out by the prediction) the normalized likelihood (SPEC §3)."""
    post = lik * prior
    z = post.sum(-1, keepdim=True)
    return torch.where(z > 0, post / torch.where(z > 0, z, torch.ones_like(z)),
                       lik / lik.sum(-1, keepdim=True))


class BayesFilter(nn.Module):
    """Predict/update for one attribute (SPEC §3).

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


class FactoredFilter(nn.Module):
    """One :class:`BayesFilter` per partially observable attribute (SPEC §3).

    Args:
        filters: maps attribute name (``"x"``, ``"y"``, ``"l"``) to its filter.
        learnable_transitions: hold the stacked transition tensors as trainable row-softmax
            logits (``T_logits``); entries that are 0 in the given tensors stay 0 (a free cell
            can only reach its neighbours, so the map's support contains every real
            transition). Otherwise they are the fixed buffer ``T_stack``.

    ``forward`` and ``reset`` take and return dicts keyed by attribute. Every step is
    differentiable in the beliefs (and in ``T_logits``).
    """

    def __init__(self, filters: Mapping[str, BayesFilter], learnable_transitions: bool = False):
        super().__init__()
        self.filters = nn.ModuleDict(dict(filters))
        shapes = {(f.n_actions, f.n_headings, f.n_holding) for f in self.filters.values()}
        if len(shapes) != 1:
            raise ValueError(f"all attributes need the same (A, D, 2) conditioning, got {shapes}")
        # Zero-padded stacks of every attribute's T and Z^T, so the batched step is one gather,
        # one matmul and one update for all attributes (see step_stacked). Padded values have
        # zero probability and zero likelihood, so they stay at zero.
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
        self._n_cond = K

    @classmethod
    def from_map(cls, fetch_map, learnable_transitions: bool = False) -> FactoredFilter:
        """The map-derived filter: ``T`` and ``Z`` from :class:`~dbelief.envs.grid.FetchMap`."""
        from dbelief.envs.grid import ATTRIBUTES

        return cls({
            a: BayesFilter(fetch_map.transition_tensor(a), fetch_map.observation_matrix(a))
            for a in ATTRIBUTES
        }, learnable_transitions=learnable_transitions)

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

    @property
    def attributes(self) -> tuple[str, ...]:
        return tuple(self.filters.keys())

    @property
    def max_size(self) -> int:
        return max(f.size for f in self.filters.values())

    def stack(self, beliefs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``{attr: (..., M_attr)}`` -> zero-padded ``(..., n_attr, M_max)``."""
        M = self.max_size
        return torch.stack(
            [torch.nn.functional.pad(beliefs[a], (0, M - f.size)) for a, f in self.filters.items()],
            dim=-2,
        )

    def unstack(self, stacked: torch.Tensor) -> dict[str, torch.Tensor]:
        """Inverse of :meth:`stack` (views into ``stacked``)."""
        return {a: stacked[..., k, : f.size] for k, (a, f) in enumerate(self.filters.items())}

    def _fixed_tables(self, dtype):
        """``(T, Z, identity)`` in ``dtype`` for fixed transitions, converted once per value of
        the buffers (they change only through ``set_transitions``, ``load_state_dict`` or
        ``.to``), where ``identity[c]`` says that condition ``c``'s ``T`` is the identity on
        every attribute's values (zero on padding): its prediction leaves a belief unchanged.
        In the map-derived filter only Move changes the position, so the other actions skip
        the gather and the matmul, exactly."""
        key = (dtype, self.T_stack.data_ptr(), self.T_stack._version,
               self.Z_stack.data_ptr(), self.Z_stack._version)
        cached = getattr(self, "_tables", None)
        if cached is None or cached[0] != key:
            n, K, M = len(self.filters), self._n_cond, self.max_size
            eye = torch.zeros(n, M, M, dtype=self.T_stack.dtype, device=self.T_stack.device)
            for k, f in enumerate(self.filters.values()):
                eye[k, range(f.size), range(f.size)] = 1
            T = self.T_stack.view(n, K, M, M)
            identity = (T == eye.unsqueeze(1)).flatten(-2).all(-1).all(0)
            cached = (key, self.T_stack.to(dtype), self.Z_stack.to(dtype), identity, bool(identity.any()))
            self._tables = cached
        return cached[1:]

    def _update_stacked(self, prior: torch.Tensor, obs: torch.Tensor, Z=None) -> torch.Tensor:
        n = len(self.filters)
        Z = self.Z_stack.to(prior.dtype) if Z is None else Z
        lik = Z[torch.arange(n, device=obs.device), obs]
        return bayes_update(prior, lik)

    def step_stacked(self, belief, obs, action, heading, holding) -> torch.Tensor:
        """The filter step of every attribute at once on stacked beliefs.

        Args:
            belief: ``(..., n_attr, M_max)`` (see :meth:`stack`), zero on padded values.
            obs: ``(..., n_attr)`` observed values.
            action, heading, holding: ``(...)``.
        """
        f0 = next(iter(self.filters.values()))
        cond = (action * f0.n_headings + heading) * f0.n_holding + holding.long()
        if self.learnable_transitions:
            T = self.transitions().to(belief.dtype)[cond.unsqueeze(-1) + self.attr_offset]
            prior = (belief.unsqueeze(-2) @ T).squeeze(-2)
            return self._update_stacked(prior, obs)
        T_all, Z, identity, any_identity = self._fixed_tables(belief.dtype)
        if not any_identity:
            prior = (belief.unsqueeze(-2) @ T_all[cond.unsqueeze(-1) + self.attr_offset]).squeeze(-2)
            return self._update_stacked(prior, obs, Z)
        # Only the envs whose condition moves the belief get the gather and matmul; the
        # others' prior is their belief (b @ I = b exactly, padded values being 0).
        flat = belief.reshape(-1, *belief.shape[-2:])
        cond = cond.reshape(-1)
        idx = (~identity[cond]).nonzero().squeeze(-1)
        T = T_all[cond[idx].unsqueeze(-1) + self.attr_offset]
        moved = (flat[idx].unsqueeze(-2) @ T).squeeze(-2)
        prior = flat.index_copy(0, idx, moved).reshape(belief.shape)
        return self._update_stacked(prior, obs, Z)

    def reset_stacked(self, obs: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
        """``b^0 ∝ Z(o^0 | f) b_init(f)`` on stacked beliefs; ``init`` is ``(n_attr, M_max)``."""
        Z = None if self.learnable_transitions else self._fixed_tables(init.dtype)[1]
        return self._update_stacked(init.expand(*obs.shape, init.shape[-1]), obs, Z)

    def sizes(self) -> dict[str, int]:
        return {a: f.size for a, f in self.filters.items()}

    def reset(self, obs: Mapping[str, torch.Tensor], init: Mapping[str, torch.Tensor | None], dtype=None):
        return {a: f.reset(obs[a], init.get(a), dtype) for a, f in self.filters.items()}

    def forward(self, beliefs, obs, action, heading, holding):
        if self.learnable_transitions:
            # The per-attribute filters hold the initial T; the learned one is in the stack.
            stacked = self.step_stacked(
                self.stack(beliefs), torch.stack([obs[a] for a in self.attributes], -1),
                action, heading, holding,
            )
            return self.unstack(stacked)
        return {
            a: f(beliefs[a], obs[a], action, heading, holding) for a, f in self.filters.items()
        }
