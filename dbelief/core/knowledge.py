"""Domain knowledge as conditional matrices, and the bias belief (paper Eqs. 5-6, model §4).

A knowledge matrix follows Eq. 5: ``P_yx[i, j] = P(y = j | x = i)``, shape ``(M_x, M_y)``, rows
summing to 1.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import torch
from torch import nn

__all__ = ["bias_belief", "check_conditional", "Knowledge", "knowledge_from_counts", "pairwise_lift",
           "row_total_variation"]

_ROW_TOL = 1e-6


def check_conditional(P, name: str = "knowledge matrix") -> torch.Tensor:
    """Validate one conditional matrix and return it as a floating tensor.

    Raises:
        ValueError: if it is not 2-D, has a negative or non-finite entry, or a row that does
            not sum to 1 (within 1e-6).
    """
    P = torch.as_tensor(P)
    if not P.is_floating_point():
        P = P.to(torch.get_default_dtype())
    if P.ndim != 2 or 0 in P.shape:
        raise ValueError(f"{name} must be a non-empty 2-D matrix, got shape {tuple(P.shape)}")
    if not torch.isfinite(P).all():
        raise ValueError(f"{name} has non-finite entries")
    if (P < 0).any():
        i, j = (P < 0).nonzero()[0].tolist()
        raise ValueError(f"{name} has a negative entry {P[i, j].item():.4g} at [{i}, {j}]")
    sums = P.sum(-1)
    bad = (sums - 1).abs() > _ROW_TOL
    if bad.any():
        i = int(bad.nonzero()[0])
        raise ValueError(f"{name} row {i} sums to {sums[i].item():.6g}, not 1")
    return P


def _fixed_point(C: torch.Tensor, tol: float = 1e-12, max_doublings: int = 64) -> torch.Tensor:
    """Limit of power iteration ``b <- b C`` from the uniform vector (model §4).

    Iterates on ``b C^(2^k)`` by repeated squaring, so slowly mixing chains cost O(log) matrix
    products; stops when ``||b - b C||_inf < tol``. The default tolerance is far below model §4's
    1e-6 because squaring converges doubly exponentially (one or two more products) and the
    implicit gradient of :class:`_Stationary` assumes an exact fixed point.
    """
    M = C.shape[-1]
    b = torch.full((M,), 1.0 / M, dtype=C.dtype, device=C.device)
    P = C
    for _ in range(max_doublings):
        if (b - b @ C).abs().max() < tol:
            return b / b.sum()
        b = b @ P
        b = b / b.sum()
        P = P @ P
    raise ValueError(
        f"the averaged chain did not reach a fixed point within tolerance {tol} "
        "(is it periodic?)"
    )


class _Stationary(torch.autograd.Function):
    """``b* = b* C``, ``Σ b* = 1`` (Eq. 6), differentiated through the fixed point.

    Forward: :func:`_fixed_point` (no graph through the iteration). Backward: perturbing a
    stochastic ``C`` gives ``db* = b* dC Z`` with the fundamental matrix
    ``Z = (I - C + 1 b*)^-1`` (Schweitzer 1968), so for an upstream gradient ``g``,
    ``dL/dC = b*ᵀ (Z g)ᵀ``: one ``M x M`` linear solve. This is exact for perturbations that keep
    the rows summing to 1 (the knowledge matrices are row softmaxes); where the chain has
    several fixed points ``Z`` is singular and the pseudo-inverse gives the minimum-norm answer.
    """

    @staticmethod
    def forward(ctx, C):
        b = _fixed_point(C)
        ctx.save_for_backward(C, b)
        return b

    @staticmethod
    def backward(ctx, g):
        C, b = ctx.saved_tensors
        M = C.shape[-1]
        A = torch.eye(M, dtype=C.dtype, device=C.device) - C + b.unsqueeze(0)
        u, info = torch.linalg.solve_ex(A, g)
        if bool(info):
            u = torch.linalg.pinv(A) @ g
        return torch.outer(b, u)


def bias_belief(p_y_given_x, p_x_given_y) -> torch.Tensor:
    """The bias belief of ``x`` (paper Eq. 6, model §4).

    For one pair the chain of ``x`` is ``C = P_yx @ P_xy`` and the bias is its fixed point
    ``b* = b* C``. With several pairs the chains are averaged first, then the fixed point of the
    average is taken (not the average of per-pair fixed points, which need not be unique).

    Args:
        p_y_given_x: ``P_yx[i, j] = P(y = j | x = i)``, shape ``(M_x, M_y)``, or a list of such
            matrices, one per pair.
        p_x_given_y: ``P_xy[j, i] = P(x = i | y = j)``, shape ``(M_y, M_x)``, or a list in the
            same order.

    Returns:
        ``b*``, shape ``(M_x,)``, summing to 1, with ``||b* - b* C||_inf < 1e-6``; differentiable
        in the matrices (see :class:`_Stationary`).

    Raises:
        ValueError: on a malformed matrix, mismatched shapes or list lengths.

    Examples:
        >>> P_yx = torch.tensor([[0.5, 0.5], [0.0, 1.0]])
        >>> P_xy = torch.tensor([[1.0, 0.0], [0.5, 0.5]])
        >>> bias_belief(P_yx, P_xy)
        tensor([0.6667, 0.3333])
    """
    single = isinstance(p_y_given_x, torch.Tensor) or not isinstance(p_y_given_x, Sequence)
    yx = [p_y_given_x] if single else list(p_y_given_x)
    single_b = isinstance(p_x_given_y, torch.Tensor) or not isinstance(p_x_given_y, Sequence)
    xy = [p_x_given_y] if single_b else list(p_x_given_y)
    if len(yx) != len(xy) or not yx:
        raise ValueError(
            f"p_y_given_x and p_x_given_y must hold the same number of pairs, got {len(yx)} "
            f"and {len(xy)}"
        )
    chains = []
    M_x = None
    for k, (A, B) in enumerate(zip(yx, xy)):
        A = check_conditional(A, f"p_y_given_x[{k}]")
        B = check_conditional(B, f"p_x_given_y[{k}]")
        if A.shape != B.shape[::-1]:
            raise ValueError(
                f"pair {k}: p_y_given_x has shape {tuple(A.shape)} and p_x_given_y "
                f"{tuple(B.shape)}; expected (M_x, M_y) and (M_y, M_x)"
            )
        if M_x is not None and A.shape[0] != M_x:
            raise ValueError(f"pair {k} has M_x = {A.shape[0]}, earlier pairs {M_x}")
        M_x = A.shape[0]
        dtype = torch.promote_types(A.dtype, B.dtype)
        chains.append(A.to(dtype) @ B.to(dtype))
    C = torch.stack([c.to(chains[0].dtype) for c in chains]).mean(0)
    # The fixed point is found in float64 so that the 1e-6 tolerance holds for float32 inputs;
    # it is differentiable in the matrices through the fixed point (not the iteration).
    # Rows are renormalized in float64 so that float32 rounding does not leave a chain that
    # leaks mass (whose "fixed point" would then not be one to 1e-12).
    C64 = C.double()
    return _Stationary.apply(C64 / C64.sum(-1, keepdim=True)).to(C.dtype)


class Knowledge(nn.Module):
    """A set of conditional matrices over the attributes, and the bias belief of each.

    Holds ``P(b | a)`` for every ordered pair of distinct attributes (Eq. 5). Fixed knowledge is
    a buffer named ``P_{b}_given_{a}``, so ``.to(device)`` and ``state_dict()`` carry it.
    Learnable knowledge is a parameter ``logit_P_{b}_given_{a}`` whose row softmax is the
    matrix (rows stay distributions); entries that are 0 in the initial matrix stay 0 (a mask
    buffer ``support_P_{b}_given_{a}``): on a map they are combinations that no cell has.

    Args:
        conditionals: maps ``(given, of)`` to the matrix ``P[i, j] = P(of = j | given = i)``.
            Both directions of every pair must be present.
        attributes: the attribute names, in order (default ``("x", "y", "l")``).
        learnable: store the matrices as trainable row-softmax logits.

    Examples:
        >>> from dbelief.domains.fetch import FetchMap
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> Knowledge.from_model(m.model()).biases()["l"]
        tensor([0.2000, 0.2000, 0.6000], dtype=torch.float64)
    """

    def __init__(
        self,
        conditionals: Mapping[tuple[str, str], torch.Tensor],
        attributes=("x", "y", "l"),
        learnable: bool = False,
    ):
        super().__init__()
        self.attributes = tuple(attributes)
        self.pairs = list(itertools.permutations(self.attributes, 2))
        self.learnable = bool(learnable)
        for given, of in self.pairs:
            if (given, of) not in conditionals:
                raise ValueError(f"knowledge lacks P({of} | {given})")
            P = check_conditional(conditionals[(given, of)], f"P({of} | {given})")
            name = self._name(given, of)
            if self.learnable:
                support = P > 0
                self.register_buffer(f"support_{name}", support)
                # log P on the support; the value off it is never used (masked to -inf).
                logits = torch.log(torch.where(support, P, torch.ones_like(P)))
                setattr(self, f"logit_{name}", nn.Parameter(logits))
            else:
                self.register_buffer(name, P)
        for a, b in itertools.combinations(self.attributes, 2):
            A, B = self.conditional(a, b), self.conditional(b, a)
            if A.shape != B.shape[::-1]:
                raise ValueError(
                    f"P({b} | {a}) has shape {tuple(A.shape)} but P({a} | {b}) has "
                    f"{tuple(B.shape)}; expected transposed shapes"
                )

    @staticmethod
    def _name(given: str, of: str) -> str:
        return f"P_{of}_given_{given}"

    @classmethod
    def from_model(cls, model, learnable: bool = False) -> Knowledge:
        """The pairwise knowledge of a :class:`~dbelief.core.model.FactoredPOMDP`
        (:meth:`~dbelief.core.model.FactoredPOMDP.pairwise_knowledge`: by default a uniform
        draw over its hidden states, model §4)."""
        return cls(model.pairwise_knowledge(), model.attributes, learnable=learnable)

    def conditional(self, given: str, of: str) -> torch.Tensor:
        """``P[i, j] = P(of = j | given = i)``."""
        name = self._name(given, of)
        if not self.learnable:
            return getattr(self, name)
        support = getattr(self, f"support_{name}")
        logits = getattr(self, f"logit_{name}")
        return torch.softmax(torch.where(support, logits, torch.full_like(logits, -math.inf)), -1)

    def conditionals(self) -> dict[tuple[str, str], torch.Tensor]:
        """Every matrix, keyed by ``(given, of)``."""
        return {(g, o): self.conditional(g, o) for g, o in self.pairs}

    def bias(self, attribute: str) -> torch.Tensor:
        """The bias belief of one attribute, averaging the chains of every pair it is in."""
        others = [b for b in self.attributes if b != attribute]
        return bias_belief(
            [self.conditional(attribute, b) for b in others],
            [self.conditional(b, attribute) for b in others],
        )

    def biases(self) -> dict[str, torch.Tensor]:
        return {a: self.bias(a) for a in self.attributes}


def knowledge_from_counts(values: torch.Tensor, sizes: Mapping[str, int], weighting: str = "visits") -> Knowledge:
    """Knowledge estimated without gradients from co-occurrence counts of visited states
    (model §4's estimator applied to data instead of the map's free cells).

    ``P(of = j | given = i) = N(given = i, of = j) / N(given = i)``; a row with no sample is
    uniform, as on the map.

    Args:
        values: ``(N, n_attr)`` integer values of the attributes, one row per visited state, in
            the order of ``sizes``.
        sizes: attribute name -> number of values.
        weighting: ``"visits"`` counts every visit (the behaviour policy's own conditionals:
            the prior that fits data from that policy); ``"distinct"`` counts each distinct
            visited combination once (the domain's structure, whatever the policy's visit
            frequencies; it equals the map's knowledge once every free cell has been visited).
    """
    if weighting not in ("visits", "distinct"):
        raise ValueError(f"weighting must be 'visits' or 'distinct', got {weighting!r}")
    attrs = tuple(sizes)
    values = torch.as_tensor(values)
    if values.ndim != 2 or values.shape[-1] != len(attrs):
        raise ValueError(f"values must have shape (N, {len(attrs)}), got {tuple(values.shape)}")
    if values.is_floating_point():
        if not torch.isfinite(values).all():
            raise ValueError("values contain NaN or infinite entries")
        values = values.long()
    for k, a in enumerate(attrs):
        if ((values[:, k] < 0) | (values[:, k] >= sizes[a])).any():
            raise ValueError(f"values of {a!r} outside 0..{sizes[a] - 1}")
    if weighting == "distinct":
        values = torch.unique(values, dim=0)
    cond = {}
    for (ka, a), (kb, b) in itertools.permutations(enumerate(attrs), 2):
        Ma, Mb = sizes[a], sizes[b]
        N = torch.bincount(values[:, ka] * Mb + values[:, kb], minlength=Ma * Mb).reshape(Ma, Mb).double()
        rows = N.sum(-1, keepdim=True)
        cond[(a, b)] = torch.where(rows > 0, N / rows.clamp_min(1), torch.full_like(N, 1 / Mb))
    return Knowledge(cond, attrs)


def pairwise_lift(knowledge: Knowledge, states: torch.Tensor) -> torch.Tensor:
    """The joint that pairwise knowledge defines on a model's hidden states, up to a constant:
    ``K(n) = Π_{i<j} P(f_j(n) | f_i(n)) / b*_j(f_j(n))`` (docs/model.md, "The lift of pairwise
    knowledge"), ``b*`` the bias beliefs (paper Eq. 6).

    Each factor is the pair's joint ``b*_i(f_i) P(f_j | f_i)`` over the product of its
    marginals, so ``K · Π_i b*_i`` is the pairwise Markov random field whose pair potentials
    are those joints' dependence: the exact joint where the pairs form a tree of dependence
    (e.g. groups of two) and independence elsewhere (a pair whose matrix has identical rows
    gives the factor 1). Entries where ``b*_j`` is 0 give 0. Cost ``O(N k^2)``.

    Args:
        knowledge: the pairwise matrices.
        states: ``(N, k)`` int64, each hidden state's values in ``knowledge.attributes`` order.

    Returns:
        ``(N,)`` float64, non-negative, its maximum 1.

    Examples:
        >>> P = torch.tensor([[0.9, 0.1], [0.1, 0.9]], dtype=torch.float64)
        >>> kn = Knowledge({("a", "b"): P, ("b", "a"): P}, ("a", "b"))
        >>> pairwise_lift(kn, torch.tensor([[0, 0], [0, 1], [1, 0], [1, 1]]))
        tensor([1.0000, 0.1111, 0.1111, 1.0000], dtype=torch.float64)
    """
    states = torch.as_tensor(states).long()
    attrs = knowledge.attributes
    if states.ndim != 2 or states.shape[1] != len(attrs):
        raise ValueError(f"states must have shape (N, {len(attrs)}), got {tuple(states.shape)}")
    bias = {a: b.detach().double() for a, b in knowledge.biases().items()}
    K = torch.ones(states.shape[0], dtype=torch.float64)
    for (i, a), (j, b) in itertools.combinations(enumerate(attrs), 2):
        P = knowledge.conditional(a, b).detach().double()
        bj = bias[b][states[:, j]]
        pij = P[states[:, i], states[:, j]]
        K = K * torch.where(bj > 0, pij / torch.where(bj > 0, bj, torch.ones_like(bj)), torch.zeros_like(bj))
    if not bool((K > 0).any()):
        raise ValueError("the knowledge rules out every hidden state")
    return K / K.max()


def row_total_variation(P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """``TV(P[i], Q[i]) = ½ Σ_j |P[i, j] - Q[i, j]|`` for every row ``i``."""
    return 0.5 * (P - Q).abs().sum(-1)
