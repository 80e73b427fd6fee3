"""The belief update of paper Algorithm 2, lines 5-8, as one module on plain tensors (model §3, §6).

    b^0 = revise(init(o^0, b_init), b*)
    b^t = revise(step(b^{t-1}, a^{t-1}, o^t, c^{t-1}), b*)

with ``c`` the fully observed context (fetch: heading and holding, ``c = d * 2 + h``).

``init`` / ``step`` are the filter's (:mod:`dbelief.core.filter`: factored, projected or exact),
``revise`` the method's revision (model §5-6) with the bias belief ``b*`` (Eq. 6), and ``b_init``
the method's initial belief. The TorchRL :class:`~dbelief.rl.transforms.BeliefTransform`, the
offline recursion over recorded trajectories and a user's own model all call this one module.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from dbelief.core.revision import NoRevision

__all__ = ["BeliefUpdate"]


class BeliefUpdate(nn.Module):
    """Filter, revision, bias belief and initial belief (paper Algorithm 2, lines 5-8).

    The belief *state* is the filter's: for the factored and projected filters the zero-padded
    stack ``(..., n_attr, M_max)`` of the attributes' beliefs (:meth:`marginals` gives
    ``{attribute: (..., M_attr)}``), for the exact filter the joint ``(..., N)`` over the
    model's hidden states.
    Every call is batched over any leading dims ``(...)`` and differentiable in the state, the
    filter's and the revision's parameters and a learnable knowledge.

    Args:
        filter: a :class:`~dbelief.core.filter.BeliefFilter` (or any object with its hooks).
        revision: called as ``revision(belief, bias)`` after every filter step (e.g.
            :class:`~dbelief.core.revision.JeffreyNormalization`); ``None`` for none. Only a
            factored state can be revised. A revision with ``padding_safe = True`` gets the
            whole stack at once, any other one each attribute's ``(..., M_attr)`` belief.
        bias: the bias belief of each attribute: a mapping ``{attribute: (M_attr,)}``, or a
            :class:`~dbelief.core.knowledge.Knowledge` whose ``biases()`` give it (Eq. 6).
            Fixed knowledge is reduced to a buffer once; learnable knowledge is asked in every
            call (differentiably) unless a call passes ``bias=`` (see :meth:`current_bias`).
            Needed by a revision and by ``init="bias"``.
        init: the initial belief ``b_init`` (model §6): ``"uniform"``, ``"bias"`` (``b*``), or a
            state without batch dims (e.g. the start distribution over the exact filter's states).
        dtype: dtype of the beliefs.

    Examples:
        >>> from dbelief.core.factored import FactoredFilter
        >>> from dbelief.core.knowledge import Knowledge
        >>> from dbelief.core.revision import JeffreyNormalization
        >>> from dbelief.domains.fetch import FetchMap, fetch_model
        >>> model = fetch_model(FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0],
        ...                              object=[0, 2]))
        >>> update = BeliefUpdate(FactoredFilter.from_model(model), JeffreyNormalization(0.5, 1.0, 0.1),
        ...                       bias=Knowledge.from_model(model))
        >>> b = update.reset(torch.tensor([[1, 0, 2], [0, 2, 1]]))  # two envs' first observations
        >>> b = update.step(b, torch.tensor([2, 0]), torch.tensor([[1, 1, 2], [0, 2, 1]]),
        ...                 context=torch.tensor([2, 0]))  # heading * 2 + holding
        >>> {a: tuple(p.shape) for a, p in update.marginals(b).items()}
        {'x': (2, 2), 'y': (2, 3), 'l': (2, 3)}
    """

    def __init__(self, filter: nn.Module, revision: nn.Module | None = None, bias=None,
                 init: str | torch.Tensor = "uniform", dtype: torch.dtype = torch.float32):
        super().__init__()
        self.filter = filter
        self.revision = NoRevision() if revision is None else revision
        self.dtype = dtype
        self.factored = bool(getattr(filter, "factored_state", False))
        self.revises = not isinstance(self.revision, NoRevision)
        if self.revises and not self.factored:
            raise ValueError(
                f"revision: {type(filter).__name__}'s state is not the factored belief, so it "
                f"takes no revision (got {type(revision).__name__})"
            )
        # Built-in revisions are exact on zero-padded stacked beliefs (padded values have zero
        # belief and zero bias); others are applied attribute by attribute.
        self.stacked_revision = bool(getattr(self.revision, "padding_safe", False))
        self.knowledge = bias if isinstance(bias, nn.Module) else None
        self.learnable_knowledge = bool(getattr(self.knowledge, "learnable", False))
        if bias is not None and not self.factored:
            raise ValueError(f"bias: {type(filter).__name__}'s state is not the factored belief")
        if isinstance(init, str) and init not in ("uniform", "bias"):
            raise ValueError(f"init must be 'uniform', 'bias' or a tensor, got {init!r}")
        if init == "bias" and bias is None:
            raise ValueError("init='bias' needs the bias belief (bias=...)")
        if self.revises and bias is None:
            raise ValueError(f"revision {type(revision).__name__} needs the bias belief (bias=...)")
        self.init = init if isinstance(init, str) else "given"
        if bias is not None and not self.learnable_knowledge:
            if self.knowledge is not None:
                with torch.no_grad():
                    bias = self.knowledge.biases()
            self.register_buffer("bias_stack", self._stack_bias(bias).detach())
        else:
            self.bias_stack = None
        if self.init == "uniform":
            prior = filter.uniform_prior(dtype)
        elif self.init == "given":
            prior = torch.as_tensor(init).to(dtype)
        else:
            prior = None if self.learnable_knowledge else self.bias_stack
        if prior is not None:
            self.register_buffer("prior_state", prior.detach().clone())
        else:
            self.prior_state = None

    def _stack_bias(self, biases: Mapping[str, torch.Tensor]) -> torch.Tensor:
        sizes = self.filter.sizes()
        out = {}
        for a in self.filter.attributes:
            if a not in biases:
                raise ValueError(f"bias: no bias belief for attribute {a!r}")
            b = torch.as_tensor(biases[a])
            if tuple(b.shape) != (sizes[a],):
                raise ValueError(f"bias of {a!r} has shape {tuple(b.shape)}, expected ({sizes[a]},)")
            out[a] = b.to(self.dtype)
        return self.filter.stack(out)

    # ------------------------------------------------------------------ parts
    def current_bias(self) -> torch.Tensor | None:
        """The stacked bias belief ``(n_attr, M_max)`` (Eq. 6); from a learnable knowledge's
        current parameters (differentiably) in every call, so a caller that runs many steps
        between two updates of the knowledge computes it once and passes it as ``bias=``."""
        if self.learnable_knowledge:
            return self._stack_bias(self.knowledge.biases())
        return self.bias_stack

    def biases(self) -> dict[str, torch.Tensor]:
        """The current bias belief of each attribute, ``{attribute: (M_attr,)}``."""
        return self.filter.unstack(self.current_bias())

    def prior(self, bias: torch.Tensor | None = None) -> torch.Tensor:
        """The initial belief ``b_init`` (model §6), a state without batch dims."""
        if self.prior_state is not None:
            return self.prior_state
        return self.current_bias() if bias is None else bias

    def revise(self, state: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """The method's revision of a factored state with the bias belief (model §5-6)."""
        if not self.revises:
            return state
        bias = self.current_bias() if bias is None else bias
        if self.stacked_revision:
            return self.revision(state, bias)
        biases = self.filter.unstack(bias)
        return self.filter.stack(
            {a: self.revision(b, biases[a]) for a, b in self.filter.unstack(state).items()}
        )

    def marginals(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{attribute: (..., M_attr)}``: the beliefs a policy sees."""
        return self.filter.marginals(state)

    # ------------------------------------------------------------------ the recursion
    def reset(self, obs: torch.Tensor, bias: torch.Tensor | None = None, context=None) -> torch.Tensor:
        """``b^0 = revise(b_init · Z^0(o^0 | ·) / Σ, b*)`` (model §3, §6): the first observation
        with no prediction. ``obs`` ``(..., n_attr)``, integer, in ``filter.attributes`` order;
        ``context`` ``(...)`` the first context (needed only where ``Z^0`` depends on it)."""
        if self.learnable_knowledge and bias is None and (self.revises or self.init == "bias"):
            bias = self.current_bias()
        return self.revise(self.filter.init(obs, self.prior(bias), context), bias)

    def step(self, belief, action, obs, context, bias: torch.Tensor | None = None) -> torch.Tensor:
        """One filter step (paper Eq. 1) and the revision.

        Args:
            belief: the state after the previous step, ``(..., *state)``.
            action: the action taken after it, ``(...)``.
            obs: the observation that followed, ``(..., n_attr)``.
            context: the fully observed context *before* the action, ``(...)`` (``T`` is
                conditioned on it, model §3).
            bias: the stacked bias belief, if already computed (see :meth:`current_bias`).
        """
        return self.revise(self.filter.step(belief, action, obs, context), bias)

    forward = step

    def scan(self, obs, action, context, first, state: torch.Tensor | None = None,
             now=None) -> torch.Tensor:
        """The recursion over a time dim: the state after every step, ``(..., T, *state)``.

        Step ``t`` is ``reset(obs[..., t], context=now[..., t])`` where ``first[..., t]`` (and
        at ``t = 0`` if ``state`` is ``None``), else ``step(previous, action[..., t],
        obs[..., t], context[..., t])``: ``action`` and ``context`` at ``t`` are those *before*
        ``obs`` at ``t`` (the caller aligns them); ``now`` is the context observed with
        ``obs`` (default: none given to the reset). Shapes: ``obs`` ``(..., T, n_attr)``; the
        others ``(..., T)``. A learnable knowledge's bias is computed once for the whole scan.
        """
        bias = self.current_bias() if self.learnable_knowledge else None
        T = obs.shape[-2]
        states = []
        for t in range(T):
            o = obs[..., t, :]
            c0 = None if now is None else now[..., t]
            if state is None:
                state = self.reset(o, bias, c0)
            else:
                nxt = self.step(state, action[..., t], o, context[..., t], bias)
                f = first[..., t]
                # Offline: the reset update is only computed at steps where some stream starts
                # an episode (a host sync per step, which the RL path does not pay).
                if bool(f.any()):
                    mask = f.reshape(*f.shape, *([1] * (nxt.ndim - f.ndim)))
                    nxt = torch.where(mask, self.reset(o, bias, c0), nxt)
                state = nxt
            states.append(state)
        return torch.stack(states, obs.ndim - 2)
