"""The exact Bayes filter on the joint over a model's hidden states (docs/model.md §3c).

For any :class:`~dbelief.core.model.FactoredPOMDP` with the context observed, the belief over
its ``N`` hidden states is the exact POMDP belief under the model's own dynamics; the factored
filter of paper Eq. 1 approximates it by a product of marginals, so comparing the two shows
what the factorization costs.
"""

from __future__ import annotations

import torch

from dbelief.core.factored import bayes_update
from dbelief.core._ops import table_index
from dbelief.core.filter import BeliefFilter

__all__ = ["ExactFilter"]


class ExactFilter(BeliefFilter):
    """Predict/update on the joint belief ``(..., N)`` over a model's hidden states
    (docs/model.md §3c).

    ``b'(n') ∝ Π_i Z_i(o_i | f_i(n'), a, c) · Σ_{n, s} prob[a, c, n, s] [successor[a, c, n, s] = n'] b(n)``.
    This is the filter's state in :class:`~dbelief.core.update.BeliefUpdate` (a joint, so it
    takes no revision); :meth:`marginals` gives the beliefs a policy sees.

    Args:
        model: the :class:`~dbelief.core.model.FactoredPOMDP`.

    Examples:
        >>> from dbelief.domains.fetch import FetchMap, fetch_model
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> f = ExactFilter(fetch_model(m))
        >>> b = f.init(torch.tensor([[0, 0, 0]]), f.uniform_prior())
        >>> b.shape, f.marginals(b)["x"].shape  # 5 free cells; rows 0..1
        (torch.Size([1, 5]), torch.Size([1, 2]))
    """

    def __init__(self, model):
        super().__init__()
        self._attributes = tuple(model.attributes)
        self.sizes_ = dict(model.sizes)
        self.n_actions, self.n_contexts = model.n_actions, model.n_contexts
        N, S = model.n_states, model.n_successors
        self.register_buffer("successor", model.successor.reshape(-1, N, S).clone())
        self.register_buffer("prob", model.prob.reshape(-1, N, S).clone())
        # Each table keeps its own (A|1, C|1) layout: a broadcast dim is never copied.
        self.succ_broadcast = tuple(model.successor.shape[:2])
        self.prob_broadcast = tuple(model.prob.shape[:2])
        self.register_buffer("cell_values", model.states.clone())
        for k, a in enumerate(self._attributes):
            # Z_t[a', c', o, f] = P(o | f, a', c'), per value f, not per hidden state: an
            # (A, C, O, N) table per attribute would take A·C·N·O entries (3.5 GB for each rock
            # of RS(15,15)); the step gathers its row onto the hidden states instead.
            self.register_buffer(f"Z_{a}", model.observation[a].transpose(-1, -2).contiguous())
            self.register_buffer(f"Z0_{a}", model.observation0[a].transpose(-1, -2).contiguous())
            self.register_buffer(f"onehot_{a}", model.value_onehot(a))

    @property
    def size(self) -> int:
        return self.cell_values.shape[0]

    @property
    def attributes(self) -> tuple[str, ...]:
        return self._attributes

    def sizes(self) -> dict[str, int]:
        return dict(self.sizes_)

    def uniform_prior(self, dtype=None, device=None) -> torch.Tensor:
        """Uniform over the hidden states, ``(N,)``."""
        return torch.full((self.size,), 1.0 / self.size, dtype=dtype or torch.get_default_dtype(),
                          device=device)

    @staticmethod
    def _pick(Z, action, context, obs):
        """``Z_t[a, c, o]``, ``(..., M)``: the likelihood of ``obs`` for each value."""
        A1, C1 = Z.shape[0] > 1, Z.shape[1] > 1
        if not (A1 or C1):
            return Z[0, 0][obs]
        a = action.long() if A1 else torch.zeros_like(obs)
        c = context.long() if C1 else torch.zeros_like(obs)
        return Z[a, c, obs]

    def _on_states(self, a: str, z: torch.Tensor) -> torch.Tensor:
        """Per-value likelihoods ``(..., M)`` on the hidden states ``(..., N)``: a product with
        the one-hot, which is the gather exactly."""
        return z @ getattr(self, f"onehot_{a}").to(z.dtype).t()

    def likelihood(self, obs: torch.Tensor, action=None, context=None) -> torch.Tensor:
        """``Π_i Z_i(o_i | f_i(n), a, c)`` for every hidden state, ``(..., N)``; ``obs``
        ``(..., n_attr)``."""
        lik = None
        for k, a in enumerate(self._attributes):
            z = self._on_states(a, self._pick(getattr(self, f"Z_{a}"), action, context, obs[..., k]))
            lik = z if lik is None else lik * z
        return lik

    def init_likelihood(self, obs: torch.Tensor, context=None) -> torch.Tensor:
        """The first observation's likelihood of every hidden state, ``(..., N)``."""
        lik = None
        for k, a in enumerate(self._attributes):
            Z0 = getattr(self, f"Z0_{a}")
            o = obs[..., k]
            z = self._on_states(a, Z0[0][o] if Z0.shape[0] == 1 else Z0[context.long(), o])
            lik = z if lik is None else lik * z
        return lik

    def predict(self, belief, action, context) -> torch.Tensor:
        """``Σ_{n, s} prob[a, c, n, s] b(n)`` pushed onto ``successor[a, c, n, s]``, ``(..., N)``."""
        idx = self.successor[table_index(self.succ_broadcast, action, context)]   # (..., N, S)
        p = self.prob.to(belief.dtype)[table_index(self.prob_broadcast, action, context)]
        mass = (belief.unsqueeze(-1) * p).flatten(-2)
        return torch.zeros_like(belief).scatter_add(-1, idx.flatten(-2), mass)

    def init(self, obs: torch.Tensor, prior: torch.Tensor, context=None) -> torch.Tensor:
        """``b^0 ∝ P(o^0 | n) prior(n)``; ``obs`` ``(..., n_attr)``, ``prior`` ``(N,)``."""
        return bayes_update(prior.expand(*obs.shape[:-1], self.size),
                            self.init_likelihood(obs, context).to(prior.dtype))

    def step(self, state, action, obs, context) -> torch.Tensor:
        """Predict with ``(a, c)`` of ``t - 1``, update with ``obs`` of ``t``."""
        prior = self.predict(state, action, context)
        return bayes_update(prior, self.likelihood(obs, action, context).to(prior.dtype))

    def forward(self, belief, obs, action, context) -> torch.Tensor:
        return self.step(belief, action, obs, context)

    def marginals(self, belief: torch.Tensor) -> dict[str, torch.Tensor]:
        """Each attribute's marginal of a joint belief, ``{a: (..., M_a)}``; renormalized, so
        float rounding of the sum never puts an entry above 1."""
        out = {}
        for a in self._attributes:
            m = belief @ getattr(self, f"onehot_{a}").to(belief.dtype)
            out[a] = m / m.sum(-1, keepdim=True)
        return out
