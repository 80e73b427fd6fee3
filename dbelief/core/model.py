"""A discrete factored POMDP as tensors: the one description that every filter, env and planner
reads (docs/model.md, "The model").

A state is a pair ``(n, c)``: ``n`` indexes one of the ``N`` *hidden states* that exist, each a
combination of values of the partially observable attributes ``f_1 .. f_k`` (``states[n]``), and
``c`` is the fully observed *context*, one integer per env (a mixed-radix number over the
context attributes, e.g. fetch's ``c = d * 2 + h``). Every table below is indexed first by the
action ``a`` and the context ``c`` *before* the action; its leading two dims are ``A`` or 1 and
``C`` or 1, a 1 meaning "the same for every action / context" (broadcast, never copied).

``S`` successors per ``(a, c, n)``: with probability ``prob[a, c, n, s]`` the hidden state
becomes ``successor[a, c, n, s]``, the context ``next_context[a, c, n, s]``, the step's reward is
``reward[a, c, n, s]`` and the episode ends where ``terminated[a, c, n, s]``. Each attribute is
observed on its own: ``o_i ~ Z_i[a, c, f_i(n'), :]``, ``n'`` the new hidden state (the first
observation of an episode from ``observation0``, which has no action dim).

Validated once, on construction: every error names the part (``prob``, ``observation[x]``, ...)
and what is wrong with it.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import torch

__all__ = ["FactoredPOMDP", "ModelError"]

_TOL = 1e-6


class ModelError(ValueError):
    """A malformed :class:`FactoredPOMDP`: the message names the part and the problem."""


def _names_sizes(part: str, spec) -> tuple[tuple[str, ...], tuple[int, ...]]:
    if not isinstance(spec, Mapping) or not spec:
        raise ModelError(f"{part} must be a non-empty mapping of name -> number of values, got {spec!r}")
    names, sizes = tuple(str(k) for k in spec), tuple(spec.values())
    for n, m in zip(names, sizes):
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ModelError(f"{part}[{n!r}] must be an integer >= 1, got {m!r}")
    return names, sizes


class FactoredPOMDP:
    """A discrete factored POMDP (module docstring; docs/model.md, "The model").

    Args:
        attributes: the partially observable attributes, ``{name: M_i}`` in order.
        actions: the action names, in index order (``A = len(actions)``).
        contexts: the fully observed attributes, ``{name: size}`` (``C`` is the product of the
            sizes, the first the most significant digit); ``None``: none (one context, ``C = 1``).
        states: ``(N, k)`` int64, the attribute values of each hidden state that exists.
        successor: ``(A|1, C|1, N, S)`` int64, the successor hidden states.
        prob: ``(A|1, C|1, N, S)``, their probabilities (rows over ``S`` sum to 1).
        next_context: ``(A|1, C|1, N, S)`` int64, the context after the step (default: unchanged).
        reward: ``(A|1, C|1, N, S)`` float, the reward of each outcome.
        terminated: ``(A|1, C|1, N, S)`` bool, the outcome ends the episode.
        observation: ``{name: Z_i}``, ``Z_i[a, c, f, o] = P(o_i = o | f_i = f, a, c)``,
            ``(A|1, C|1, M_i, O_i)`` (or ``(M_i, O_i)``: the same for every action and context).
        start: ``(N, C)`` the start distribution over ``(n, c)`` (sums to 1).
        observation0: ``{name: (C|1, M_i, O_i)}`` the first observation's model (default: the
            observation model where it has no action dim; required otherwise).
        success: ``(A|1, C|1, N, S)`` bool, the outcome is a success (default: none is).
        factored_transition: ``{name: (A, C, M_i, M_i)}`` for the factored filter (default:
            derived by :meth:`factored_transition`'s rule).
        knowledge: ``{(given, of): (M_given, M_of)}``, ``P(of = j | given = i)`` for every
            ordered pair (paper Eq. 5; default: :meth:`pairwise_knowledge`'s uniform draw).
        support: ``(N,)`` non-negative, the joint knowledge ``K`` on the hidden states (default
            all ones: every hidden state that exists is possible).
        discount: the discount of the return (1 for the undiscounted fetch task).
        context_features: ``(C, F)`` float, how a network sees the context (default: each
            context attribute one-hot, a two-valued one as a single 0/1 flag).

    Raises:
        ModelError: naming the part, where a shape disagrees, an index is out of range, or
            a distribution's row does not sum to 1.

    Examples:
        >>> import torch
        >>> m = FactoredPOMDP(
        ...     attributes={"x": 2}, actions=["stay", "flip"], states=torch.tensor([[0], [1]]),
        ...     successor=torch.tensor([[[[0], [1]]], [[[1], [0]]]]), prob=torch.ones(2, 1, 2, 1),
        ...     reward=torch.zeros(2, 1, 2, 1), terminated=torch.zeros(2, 1, 2, 1, dtype=torch.bool),
        ...     observation={"x": torch.tensor([[0.9, 0.1], [0.1, 0.9]])},
        ...     start=torch.tensor([[0.5], [0.5]]))
        >>> m.n_states, m.n_actions, m.n_contexts, m.sizes
        (2, 2, 1, {'x': 2})
        >>> m.factored_transition()["x"][1, 0]  # flip
        tensor([[0., 1.],
                [1., 0.]], dtype=torch.float64)
    """

    def __init__(
        self,
        *,
        attributes: Mapping[str, int],
        actions: Sequence[str],
        states: torch.Tensor,
        successor: torch.Tensor,
        prob: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor,
        observation: Mapping[str, torch.Tensor],
        start: torch.Tensor,
        contexts: Mapping[str, int] | None = None,
        next_context: torch.Tensor | None = None,
        observation0: Mapping[str, torch.Tensor] | None = None,
        success: torch.Tensor | None = None,
        factored_transition: Mapping[str, torch.Tensor] | None = None,
        knowledge: Mapping[tuple[str, str], torch.Tensor] | None = None,
        support: torch.Tensor | None = None,
        discount: float = 1.0,
        context_features: torch.Tensor | None = None,
    ):
        self.attributes, sizes = _names_sizes("attributes", attributes)
        self.sizes = dict(zip(self.attributes, sizes))
        if isinstance(actions, (str, bytes)) or not isinstance(actions, Sequence) or not actions:
            raise ModelError(f"actions must be a non-empty list of names, got {actions!r}")
        self.actions = tuple(str(a) for a in actions)
        self.context_names, csizes = _names_sizes("contexts", contexts) if contexts else ((), ())
        self.context_sizes = dict(zip(self.context_names, csizes))
        A, C = len(self.actions), int(torch.tensor(csizes, dtype=torch.long).prod())
        self.n_actions, self.n_contexts = A, C
        if not (isinstance(discount, (int, float)) and 0.0 < float(discount) <= 1.0):
            raise ModelError(f"discount must be in (0, 1], got {discount!r}")
        self.discount = float(discount)

        self.states = self._int("states", states)
        k = len(self.attributes)
        if self.states.ndim != 2 or self.states.shape[1] != k or self.states.shape[0] < 1:
            raise ModelError(f"states must have shape (N, {k}), got {tuple(self.states.shape)}")
        for i, a in enumerate(self.attributes):
            col = self.states[:, i]
            if (col < 0).any() or (col >= self.sizes[a]).any():
                raise ModelError(f"states[:, {i}] ({a}) has values outside 0..{self.sizes[a] - 1}")
        if len({tuple(r) for r in self.states.tolist()}) != self.states.shape[0]:
            raise ModelError("states has a repeated row: each hidden state must be listed once")
        N = self.n_states

        self.successor = self._table("successor", self._int("successor", successor), (N, None))
        S = self.successor.shape[-1]
        self.prob = self._table("prob", self._float("prob", prob), (N, S))
        self._check_index("successor", self.successor, N)
        self._check_dist("prob", self.prob)
        self.next_context = (self._table("next_context", self._int("next_context", next_context), (N, S))
                             if next_context is not None else
                             torch.arange(C).view(1, C, 1, 1).expand(1, C, N, S))
        self._check_index("next_context", self.next_context, C)
        self.reward = self._table("reward", self._float("reward", reward), (N, S))
        if not torch.isfinite(self.reward).all():
            raise ModelError("reward has non-finite entries")
        self.terminated = self._table("terminated", self._bool("terminated", terminated), (N, S))
        self.success = (self._table("success", self._bool("success", success), (N, S))
                        if success is not None else torch.zeros(1, 1, N, S, dtype=torch.bool))

        self.observation = {}
        self.observation0 = {}
        observation = self._per_attribute("observation", observation)
        given0 = self._per_attribute("observation0", observation0) if observation0 is not None else None
        for a in self.attributes:
            Z = self._float(f"observation[{a}]", observation[a])
            if Z.ndim == 2:
                Z = Z.unsqueeze(0).unsqueeze(0)
            Z = self._table(f"observation[{a}]", Z, (self.sizes[a], None))
            self._check_dist(f"observation[{a}]", Z)
            self.observation[a] = Z
            if given0 is not None:
                Z0 = self._float(f"observation0[{a}]", given0[a])
                if Z0.ndim == 2:
                    Z0 = Z0.unsqueeze(0)
                if Z0.ndim != 3 or Z0.shape[0] not in (1, C) or Z0.shape[1:] != Z.shape[2:]:
                    raise ModelError(f"observation0[{a}] must have shape (C|1, {self.sizes[a]}, "
                                     f"{Z.shape[-1]}), got {tuple(Z0.shape)}")
                self._check_dist(f"observation0[{a}]", Z0)
            elif Z.shape[0] == 1:
                Z0 = Z[0]
            else:
                raise ModelError(f"observation0[{a}] is needed: observation[{a}] depends on the "
                                 "action, and the first observation of an episode follows none")
            self.observation0[a] = Z0
        self.obs_sizes = {a: int(Z.shape[-1]) for a, Z in self.observation.items()}

        self.start = self._float("start", start)
        if tuple(self.start.shape) != (N, C):
            raise ModelError(f"start must have shape ({N}, {C}), got {tuple(self.start.shape)}")
        if (self.start < 0).any() or abs(float(self.start.sum()) - 1.0) > _TOL:
            raise ModelError(f"start must be non-negative and sum to 1, sums to {float(self.start.sum()):.6g}")

        self._factored = None
        if factored_transition is not None:
            ft = self._per_attribute("factored_transition", factored_transition)
            self._factored = {}
            for a in self.attributes:
                T = self._float(f"factored_transition[{a}]", ft[a])
                M = self.sizes[a]
                if tuple(T.shape) != (A, C, M, M):
                    raise ModelError(f"factored_transition[{a}] must have shape ({A}, {C}, {M}, {M}), "
                                     f"got {tuple(T.shape)}")
                self._check_dist(f"factored_transition[{a}]", T)
                self._factored[a] = T
        self._knowledge = None
        if knowledge is not None:
            self._knowledge = {}
            for given, of in itertools.permutations(self.attributes, 2):
                if (given, of) not in knowledge:
                    raise ModelError(f"knowledge lacks P({of} | {given})")
                P = self._float(f"knowledge[{given}, {of}]", knowledge[(given, of)])
                if tuple(P.shape) != (self.sizes[given], self.sizes[of]):
                    raise ModelError(f"knowledge P({of} | {given}) must have shape "
                                     f"({self.sizes[given]}, {self.sizes[of]}), got {tuple(P.shape)}")
                self._check_dist(f"knowledge P({of} | {given})", P)
                self._knowledge[(given, of)] = P
        self.support = (self._float("support", support) if support is not None
                        else torch.ones(N, dtype=torch.float64))
        if tuple(self.support.shape) != (N,) or (self.support < 0).any() or not (self.support > 0).any():
            raise ModelError(f"support must be ({N},), non-negative and not all 0")
        if context_features is None:
            context_features = self._default_context_features()
        self.context_features = self._float("context_features", context_features)
        if self.context_features.ndim != 2 or self.context_features.shape[0] != C:
            raise ModelError(f"context_features must have shape ({C}, F), got "
                             f"{tuple(self.context_features.shape)}")

    # ------------------------------------------------------------------ validation helpers
    @staticmethod
    def _int(part, t) -> torch.Tensor:
        t = torch.as_tensor(t)
        if t.is_floating_point() or t.dtype == torch.bool:
            raise ModelError(f"{part} must hold integers, got {t.dtype}")
        return t.long()

    @staticmethod
    def _float(part, t) -> torch.Tensor:
        t = torch.as_tensor(t)
        if t.dtype == torch.bool:
            raise ModelError(f"{part} must hold numbers, got bool")
        t = t.to(torch.float64)
        if not torch.isfinite(t).all():
            raise ModelError(f"{part} has non-finite entries")
        return t

    @staticmethod
    def _bool(part, t) -> torch.Tensor:
        t = torch.as_tensor(t)
        if t.dtype != torch.bool:
            raise ModelError(f"{part} must be a bool tensor, got {t.dtype}")
        return t

    def _per_attribute(self, part, d) -> Mapping:
        if not isinstance(d, Mapping):
            raise ModelError(f"{part} must be a mapping attribute -> tensor, got {type(d).__name__}")
        extra = set(d) - set(self.attributes)
        if extra:
            raise ModelError(f"{part} names unknown attribute(s) {sorted(extra)}; the attributes are "
                             f"{list(self.attributes)}")
        for a in self.attributes:
            if a not in d:
                raise ModelError(f"{part} lacks attribute {a!r}")
        return d

    def _table(self, part, t: torch.Tensor, tail) -> torch.Tensor:
        """Check an ``(A|1, C|1, *tail)`` table (``None`` in ``tail``: any size >= 1)."""
        A, C = self.n_actions, self.n_contexts
        want = "(" + ", ".join([f"{A}|1", f"{C}|1", *("*" if s is None else str(s) for s in tail)]) + ")"
        ok = (t.ndim == 2 + len(tail) and t.shape[0] in (1, A) and t.shape[1] in (1, C)
              and all(s is None and d >= 1 or d == s for s, d in zip(tail, t.shape[2:])))
        if not ok:
            raise ModelError(f"{part} must have shape {want}, got {tuple(t.shape)}")
        return t

    @staticmethod
    def _check_index(part, t, n) -> None:
        if (t < 0).any() or (t >= n).any():
            raise ModelError(f"{part} has indices outside 0..{n - 1}")

    @staticmethod
    def _check_dist(part, t) -> None:
        if (t < 0).any():
            raise ModelError(f"{part} has negative entries")
        sums = t.sum(-1)
        bad = (sums - 1).abs() > _TOL
        if bad.any():
            where = tuple(bad.nonzero()[0].tolist())
            raise ModelError(f"{part} row {list(where)} sums to {sums[where].item():.6g}, not 1")

    def _default_context_features(self) -> torch.Tensor:
        values = self.context_values()
        cols = []
        for i, (name, size) in enumerate(self.context_sizes.items()):
            v = values[:, i]
            if size == 1:
                continue
            cols.append(v.unsqueeze(-1).double() if size == 2
                        else torch.nn.functional.one_hot(v, size).double())
        return torch.cat(cols, -1) if cols else torch.zeros(self.n_contexts, 0, dtype=torch.float64)

    # ------------------------------------------------------------------ sizes and views
    @property
    def n_states(self) -> int:
        """``N``, the number of hidden states."""
        return int(self.states.shape[0])

    @property
    def n_successors(self) -> int:
        """``S``, the successors listed per ``(a, c, n)``."""
        return int(self.successor.shape[-1])

    def context_values(self) -> torch.Tensor:
        """``(C, n_context_attributes)`` int64: each context's digits (mixed radix)."""
        sizes = list(self.context_sizes.values())
        c = torch.arange(self.n_contexts)
        out = []
        for s in reversed(sizes):
            out.append(c % s)
            c = c // s
        return torch.stack(out[::-1], -1) if out else torch.zeros(self.n_contexts, 0, dtype=torch.long)

    def context_index(self, values: Sequence[torch.Tensor]) -> torch.Tensor:
        """The context number of the context attributes' values (one tensor each, in order)."""
        c = torch.zeros_like(torch.as_tensor(values[0]), dtype=torch.long)
        for v, s in zip(values, self.context_sizes.values()):
            c = c * s + torch.as_tensor(v).long()
        return c

    def full(self, t: torch.Tensor) -> torch.Tensor:
        """An ``(A|1, C|1, ...)`` table as an ``(A, C, ...)`` view (no copy)."""
        return t.expand(self.n_actions, self.n_contexts, *t.shape[2:])

    def value_onehot(self, attribute: str) -> torch.Tensor:
        """``(N, M_i)`` float64: 1 where hidden state ``n`` has value ``f`` of the attribute."""
        k = self.attributes.index(attribute)
        return torch.nn.functional.one_hot(self.states[:, k], self.sizes[attribute]).double()

    # ------------------------------------------------------------------ derived parts
    def factored_transition(self) -> dict[str, torch.Tensor]:
        """``{name: T_i}``, ``T_i[a, c, f, f'] = P(f_i' = f' | f_i = f, a, c)``, float64
        ``(A, C, M_i, M_i)``: the given ones, or derived by the rule of docs/model.md ("The
        factored filter"): the other attributes uniform over the hidden states with
        ``f_i = f``; a value that no hidden state has gets an identity row."""
        if self._factored is not None:
            return dict(self._factored)
        A, C, N, S = self.n_actions, self.n_contexts, self.n_states, self.n_successors
        succ = self.full(self.successor)
        prob = self.full(self.prob)
        out = {}
        for k, a in enumerate(self.attributes):
            M = self.sizes[a]
            f = self.states[:, k]                                   # (N,)
            g = f[succ]                                             # (A, C, N, S)
            T = torch.zeros(A, C, M, M, dtype=torch.float64)
            rows = f.view(1, 1, N, 1).expand(A, C, N, S)
            flat = (rows * M + g).reshape(A, C, -1)
            T.view(A, C, M * M).scatter_add_(-1, flat, prob.reshape(A, C, -1))
            counts = torch.bincount(f, minlength=M).double()
            seen = counts > 0
            T[:, :, seen] /= counts[seen].view(-1, 1)
            T[:, :, ~seen] = torch.eye(M, dtype=torch.float64)[~seen]
            out[a] = T
        self._factored = out
        return dict(out)

    def pairwise_knowledge(self) -> dict[tuple[str, str], torch.Tensor]:
        """``{(given, of): P}``, ``P[i, j] = P(of = j | given = i)`` (paper Eq. 5): the given
        knowledge, or by default that of a uniform draw over the hidden states (a row whose
        value no state has is uniform; docs/model.md, "Domain knowledge")."""
        if self._knowledge is not None:
            return dict(self._knowledge)
        out = {}
        for given, of in itertools.permutations(self.attributes, 2):
            counts = self.value_onehot(given).t() @ self.value_onehot(of)
            rows = counts.sum(-1, keepdim=True)
            out[(given, of)] = torch.where(rows > 0, counts / rows.clamp_min(1),
                                           torch.full_like(counts, 1.0 / counts.shape[-1]))
        self._knowledge = out
        return dict(out)

    def start_states(self) -> torch.Tensor:
        """``(N,)`` the start distribution's marginal over hidden states."""
        return self.start.sum(-1)
