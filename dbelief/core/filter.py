"""The interface every belief filter offers :class:`~dbelief.core.update.BeliefUpdate` (model §3).

A filter owns a belief *state*: the factored filter's and the projected filter's (model §3b) is
the factored belief itself, the exact filter's the joint over the model's hidden states.
``BeliefUpdate`` drives any filter through five hooks, all on plain tensors with any leading
batch dims ``(...)``:

- ``attributes``: the partially observable attributes, in the order of the last dim of ``obs``;
- ``sizes()``: ``{attribute: number of values}``;
- ``init(obs, prior, context=None) -> state``: the reset update ``b^0 ∝ Z^0(o^0 | ·) · prior``
  with no prediction; ``obs`` is ``(..., n_attr)`` (integer), ``prior`` a state without batch
  dims, ``context`` the first context ``(...)`` (read only where the first observation's model
  depends on it);
- ``step(state, action, obs, context) -> state``: predict with the action and the fully
  observed context *before* it (both ``(...)``; see :class:`~dbelief.core.model.FactoredPOMDP`),
  then update with ``obs``;
- ``marginals(state) -> {attribute: (..., M_attr)}``: the beliefs a policy sees;
- ``uniform_prior(dtype, device) -> state``: the uniform initial belief, without batch dims.

A filter whose state is the factored belief (:class:`FactoredBeliefFilter`) also has
``stack`` / ``unstack`` between ``{attribute: (..., M_attr)}`` and the zero-padded state
``(..., n_attr, M_max)``; only such a state can be revised with a bias belief (model §5-6).
Every hook must be differentiable in the state (and the filter's parameters) and free of
data-dependent Python branches, so that ``torch.compile`` can trace a step whole.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping

import torch
from torch import nn

__all__ = ["BeliefFilter", "FactoredBeliefFilter"]


class BeliefFilter(nn.Module, abc.ABC):
    """Base of the belief filters: override :meth:`init`, :meth:`step`, :meth:`marginals`,
    :meth:`uniform_prior`, :meth:`sizes` and :attr:`attributes` (see the module docstring).

    ``factored_state`` says whether the state is the factored belief that a revision acts on.
    """

    factored_state = False

    @property
    @abc.abstractmethod
    def attributes(self) -> tuple[str, ...]:
        """The partially observable attributes, in the order of ``obs[..., k]``."""

    @abc.abstractmethod
    def sizes(self) -> dict[str, int]:
        """``{attribute: number of values}``."""

    @abc.abstractmethod
    def init(self, obs: torch.Tensor, prior: torch.Tensor, context=None) -> torch.Tensor:
        """``b^0 ∝ Z^0(o^0 | ·) · prior`` (model §3, at reset); ``obs`` ``(..., n_attr)``."""

    @abc.abstractmethod
    def step(self, state, action, obs, context) -> torch.Tensor:
        """One predict/update step (paper Eq. 1); ``action`` and ``context`` are those of
        ``t - 1`` and ``obs`` that of ``t``."""

    @abc.abstractmethod
    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{attribute: (..., M_attr)}``."""

    @abc.abstractmethod
    def uniform_prior(self, dtype=None, device=None) -> torch.Tensor:
        """The uniform initial belief, a state without batch dims."""


class FactoredBeliefFilter(BeliefFilter):
    """A filter whose state is the factored belief: the zero-padded stack
    ``(..., n_attr, M_max)`` of the attributes' beliefs (:meth:`stack`), zero on the values an
    attribute does not have. Subclasses implement :meth:`init`, :meth:`step`, :meth:`sizes` and
    :attr:`attributes`; the layout, :meth:`marginals` and :meth:`uniform_prior` are given."""

    factored_state = True

    @property
    def max_size(self) -> int:
        return max(self.sizes().values())

    def stack(self, beliefs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``{attr: (..., M_attr)}`` -> zero-padded ``(..., n_attr, M_max)``.

        Each belief is copied once into its slot and only the padding is zeroed (the stack is
        made on every transform step; padding and then stacking would copy it twice)."""
        M, sizes, attrs = self.max_size, self.sizes(), self.attributes
        first = beliefs[attrs[0]]
        out = first.new_empty(*first.shape[:-1], len(attrs), M)
        for k, a in enumerate(attrs):
            out[..., k, : sizes[a]] = beliefs[a]
            if sizes[a] < M:
                out[..., k, sizes[a]:] = 0
        return out

    def unstack(self, stacked: torch.Tensor) -> dict[str, torch.Tensor]:
        """Inverse of :meth:`stack` (views into ``stacked``)."""
        sizes = self.sizes()
        return {a: stacked[..., k, : sizes[a]] for k, a in enumerate(self.attributes)}

    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.unstack(state)

    def uniform_prior(self, dtype=None, device=None) -> torch.Tensor:
        dtype = dtype or torch.get_default_dtype()
        return self.stack({a: torch.full((M,), 1.0 / M, dtype=dtype, device=device)
                           for a, M in self.sizes().items()})
