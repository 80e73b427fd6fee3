"""Belief revision operators: Normalization (Eq. 7), Jeffrey's rule (Algorithm 1) and their
composition, the paper's proposed method (Section III-D, Algorithm 2). model §5-6.

All operators take ``(belief, bias)`` tensors of shape ``(..., M)`` (any leading batch dims)
and return a revised belief of the same shape, dtype and device. The power mean is computed in
log space, so beliefs down to 1e-30 and ``r`` in [-5, 5] neither overflow nor produce NaN.

Every operator is differentiable in the belief, the bias and its parameters: zero entries are
masked rather than passed through ``log 0`` (so gradients stay finite where filter beliefs are
exactly 0), ``r`` is smooth through 0, and Algorithm 1's hard argmax and threshold have a relaxed
form (:func:`jeffrey_relaxed`, ``JeffreyRevision(temperature=τ > 0)``) that is exact at ``τ = 0``.

Fast paths, one per operator, chosen once when the operator is built or a value is loaded
(:meth:`~_PowerMeanRevision.refresh`), never per step: Eq. 7 at a fixed β and r = 1 (every
method's default) is a weighted arithmetic mean and one division (:func:`_normalize_fixed`);
hard Jeffrey (Algorithm 1) at fixed values chooses by 0/1 row factors instead of ``torch.where``
over the whole belief, which on the CPU costs several multiplies (:func:`_jeffrey_fixed`). Both
are differentiable in the belief and the bias, and property tests hold them to the general
paths. Any other value of r runs the general log-space path. Learnable operators keep the general path, and so does a step traced by
``torch.compile`` for hard Jeffrey (the fast path's host check is an eager-only shortcut).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "power_mean",
    "normalize",
    "jeffrey",
    "jeffrey_relaxed",
    "NoRevision",
    "Normalization",
    "JeffreyRevision",
    "JeffreyNormalization",
]

# Below this |r| the power mean uses its second-order expansion around the geometric mean, so
# it (and its gradient in r) is smooth through r = 0.
_R_EPS = 1e-3


def _safe_log(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log t, t > 0)`` with ``log`` taken of 1 where ``t = 0``: zero entries are handled by
    the mask, so neither the value nor the gradient ever meets ``log 0`` (whose gradient,
    multiplied by the zero of a ``torch.where``, would be NaN)."""
    pos = t > 0
    return torch.log(torch.where(pos, t, torch.ones_like(t))), pos


def _general(lu, lv, pu, pv, log1mb, logb, r):
    """``log(((1 - β) u^r + β v^r)^(1/r))`` for ``r != 0`` (a float or a tensor).

    A float ``r = 1`` (the paper's) skips the products and the quotient by 1, which leave
    every value as it is; a float ``r`` decides the zero rule in Python."""
    unit = isinstance(r, float) and r == 1.0
    a = (lu if unit else r * lu) + log1mb
    b = (lv if unit else r * lv) + logb
    both = pu & pv
    # One side 0: for r > 0 it drops out of the sum; both sides 0 or r < 0: the mean is 0.
    s = torch.where(both, torch.logaddexp(a, b), torch.where(pu, a, b))
    if not unit:
        s = s / r
    if isinstance(r, float):
        keep = (pu | pv) if r > 0 else both
    else:
        keep = both | ((pu | pv) & (r > 0))
    return torch.where(keep, s, torch.full_like(s, -math.inf))


def _taylor(lu, lv, pu, pv, beta, r, log1mb, logb):
    """Second-order expansion in ``r`` around the geometric mean ``(1 - β) log u + β log v``.

    Where exactly one operand is 0 and ``0 < r``, that term only drops out and the mean is
    exactly ``(1 - β)^(1/r) u`` (or ``β^(1/r) v``); the expansion would wrongly give 0 there.
    """
    t = (1 - beta) * lu + beta * lv + 0.5 * r * beta * (1 - beta) * (lu - lv) ** 2
    r_t = torch.as_tensor(r, dtype=lu.dtype, device=lu.device)
    positive = r_t > 0
    r_pos = torch.where(positive, r_t, torch.ones_like(r_t))
    one_term = torch.where(pu, lu + log1mb / r_pos, lv + logb / r_pos)
    t = torch.where(pu & pv, t, torch.where((pu ^ pv) & positive, one_term, torch.full_like(t, -math.inf)))
    return t


def _log_power_mean(u, v, beta, r):
    """``log(((1 - beta) u^r + beta v^r)^(1/r))``, with the geometric limit at r = 0.

    For r < 0 an entry where u or v is 0 gives -inf (the mean is 0), as model §5 asks. The value
    and its gradients (in ``u``, ``v``, ``beta`` and ``r``) are finite wherever the result is.
    """
    lu, pu = _safe_log(u)
    lv, pv = _safe_log(v)
    if isinstance(beta, torch.Tensor):
        beta = beta.to(lu.dtype)
    else:
        beta = torch.as_tensor(beta, dtype=lu.dtype, device=lu.device)
    log1mb, logb = torch.log1p(-beta), torch.log(beta)
    if not (isinstance(r, torch.Tensor) and r.requires_grad):
        # Fixed r: pick the branch once instead of computing both (fewer ops per step).
        r = float(r)
        if abs(r) < _R_EPS:
            return _taylor(lu, lv, pu, pv, beta, r, log1mb, logb)
        return _general(lu, lv, pu, pv, log1mb, logb, r)
    r = r.to(lu.dtype)
    small = r.abs() < _R_EPS
    r_safe = torch.where(small, torch.full_like(r, _R_EPS), r)
    return torch.where(
        small, _taylor(lu, lv, pu, pv, beta, r, log1mb, logb), _general(lu, lv, pu, pv, log1mb, logb, r_safe)
    )


def power_mean(u: torch.Tensor, v: torch.Tensor, beta, r) -> torch.Tensor:
    """Weighted power mean ``((1 - beta) u^r + beta v^r)^(1/r)`` elementwise (Eq. 7 before
    renormalization, Algorithm 1 line 4); ``r = 0`` is ``u^(1 - beta) v^beta``."""
    return torch.exp(_log_power_mean(u, v, beta, r))


def normalize(belief: torch.Tensor, bias: torch.Tensor, beta, r) -> torch.Tensor:
    """Eq. 7 (model §5): the power mean of ``belief`` and ``bias``, renormalized over the last
    dim. Where every entry of the mean is 0 the bias is returned."""
    bias = bias.to(belief).expand_as(belief)
    log_m = _log_power_mean(belief, bias, beta, r)
    empty = torch.isneginf(log_m).all(-1, keepdim=True)
    safe = torch.where(empty, torch.zeros_like(log_m), log_m)
    return torch.where(empty, bias, torch.softmax(safe, dim=-1))


def jeffrey(belief: torch.Tensor, bias: torch.Tensor, beta, r, threshold) -> torch.Tensor:
    """Algorithm 1 (model §5): revise the entry farthest from the bias, rescale the rest.

    ``i = argmax |b* - b|`` (first index on ties). If ``max |b* - b| > threshold`` the entry
    ``i`` becomes the power mean of ``b(i)`` and ``b*(i)`` and every other entry is rescaled by
    Jeffrey's rule on the partition ``{i, not i}``: ``b(j) (1 - b̂(i)) / (1 - b(i))``, with
    ``1 - b(i)`` computed as ``Σ_{j != i} b(j)``. Where ``b(i) = 1`` (no mass elsewhere) the
    remaining mass goes to ``j != i`` in proportion to ``b*`` (uniformly if that is 0 too).
    Otherwise the belief is returned unchanged.
    """
    bias = bias.to(belief).expand_as(belief)
    diff = (bias - belief).abs()
    i = diff.argmax(-1, keepdim=True)
    delta = diff.gather(-1, i)
    b_i = belief.gather(-1, i)
    new_i = power_mean(b_i, bias.gather(-1, i), beta, r)
    others = torch.ones_like(belief).scatter(-1, i, 0.0)
    # 1 - b(i) as the mass of the other entries: the same for a distribution, but without the
    # cancellation of 1 - b(i) for b(i) near 1 (float32 beliefs sum to 1 only to rounding).
    rest = (belief * others).sum(-1, keepdim=True)
    certain = rest <= 0
    scale = (1 - new_i) / torch.where(certain, torch.ones_like(rest), rest)
    # The spread is added with a 0/1 factor rather than chosen: where b(i) = 1 the other entries
    # are 0, so the sum is the spread, and the gradient in b keeps the rescaling's factor (as the
    # fast path's does).
    spread = _spread(belief, bias, i) * (1 - new_i)
    revised = (belief * scale + spread * certain.to(belief.dtype)) * others + new_i * (1 - others)
    return torch.where(delta > threshold, revised, belief)


def _spread(belief, bias, i):
    """Where ``b(i) = 1``: the mass off ``i`` in proportion to ``b*`` over ``j != i``, or
    uniform where that is 0 too (model §5). ``i`` is ``(..., 1)``; rows sum to 1 off ``i``."""
    others = torch.ones_like(belief).scatter(-1, i, 0.0)
    prior = bias * others
    prior_mass = prior.sum(-1, keepdim=True)
    M = belief.shape[-1]
    return torch.where(
        prior_mass > 0, prior / prior_mass.clamp_min(torch.finfo(belief.dtype).tiny),
        others / max(M - 1, 1),
    )


def jeffrey_relaxed(belief, bias, beta, r, threshold, temperature) -> torch.Tensor:
    """A differentiable relaxation of Algorithm 1 with temperature ``τ > 0``.

    The hard index ``i = argmax |b* - b|`` becomes the weights ``w = softmax(|b* - b| / τ)``
    and the output is the ``w``-mixture of the Jeffrey revisions on every partition
    ``{i, not i}``; the threshold test becomes the gate ``g = sigmoid((δ - threshold) / τ)``
    with ``δ = Σ_j w_j |b*(j) - b(j)|``, and ``b̂ = g · revised + (1 - g) · b``. As ``τ -> 0``
    the weights tend to the one-hot of the (untied) argmax and the gate to the step, i.e. to
    :func:`jeffrey`. Each candidate revision sums to 1, so their mixture does too.

    With ``m_i`` the power mean of ``b(i)`` and ``b*(i)`` and ``s_i = (1 - m_i) / (1 - b(i))``,
    the mixture is ``b(j) (Σ_i w_i s_i - w_j s_j) + w_j m_j``: O(M), not O(M²).
    """
    bias = bias.to(belief).expand_as(belief)
    tau = torch.as_tensor(temperature).to(belief)
    diff = (bias - belief).abs()
    w = torch.softmax(diff / tau, dim=-1)
    delta = (w * diff).sum(-1, keepdim=True)
    gate = torch.sigmoid((delta - torch.as_tensor(threshold).to(belief)) / tau)
    m = power_mean(belief, bias, beta, r)
    certain = belief >= 1
    s = torch.where(certain, torch.zeros_like(m), (1 - m) / torch.where(certain, torch.ones_like(m), 1 - belief))
    ws = w * s
    revised = belief * (ws.sum(-1, keepdim=True) - ws) + w * m
    # At most one entry can be certain (b sums to 1); its candidate spreads the mass by b*.
    k = belief.argmax(-1, keepdim=True)
    c_k = certain.gather(-1, k).to(belief.dtype)
    e_k = (w * (1 - m)).gather(-1, k) * c_k
    revised = revised + e_k * _spread(belief, bias, k)
    return gate * revised + (1 - gate) * belief


def _renormalize(m: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``m / Σ m`` over the last dim; ``bias`` where ``Σ m = 0`` (model §5). The fallback is
    added with a 0/1 row factor, which adds exact zeros to every other row."""
    total = m.sum(-1, keepdim=True)
    empty = (total == 0).to(m.dtype)
    return torch.addcmul(m / (total + empty), bias, empty)


def _normalize_fixed(belief, bias, beta, beta_f: float) -> torch.Tensor:
    """:func:`normalize` at a fixed β and ``r = 1`` (every method's default): the fast path of
    Eq. 7, a weighted arithmetic mean and one division, with no logs and no ``softmax``."""
    bias = bias.to(belief)
    # (1 - β) b + β b*: where one side is 0 it drops out by itself (model §5, r > 0).
    m = torch.add(bias * beta_f, belief, alpha=1.0 - beta_f)
    if 0.0 < beta_f < 1.0:
        # Both weights are > 0, so the sum is 0 only where b and b* are 0 everywhere, and
        # returning b* there is returning the zeros that m / max(Σ m, tiny) gives.
        return m / m.sum(-1, keepdim=True).clamp_min(torch.finfo(m.dtype).tiny)
    return _renormalize(m, bias)


def _jeffrey_fixed(belief, bias, beta, beta_f: float, r: float, threshold: float) -> torch.Tensor:
    """:func:`jeffrey` at fixed β, r and threshold, with its choices made by 0/1 row factors:
    the fast path of hard Jeffrey (eager; the general path :func:`jeffrey` serves learnable
    values and ``torch.compile``, which traces it whole).

    With ``g = [δ > threshold]`` per row: ``b̂ = b · s`` with ``s = g (1 - b̂(i)) / Σ_{j≠i} b(j)
    + 1 - g``, then entry ``i`` set to ``g b̂(i) + (1 - g) b(i)`` (one small scatter), plus
    ``g [b(i) = 1] (1 - b̂(i))`` times :func:`_spread` where some row has ``b(i) = 1`` (rare:
    one host check instead of the spread's passes over the belief). No ``torch.where`` over
    the whole belief, which on the CPU costs several multiplies (docs/bench.md).
    """
    bias = bias.to(belief)
    delta, i = (bias - belief).abs().max(-1, keepdim=True)  # the first index on ties, as argmax
    b_i = belief.gather(-1, i)
    # Algorithm 1 line 4 on one entry per row: the general log-space mean (its branch fixed by
    # the float r) costs little there and keeps b̂(i) bit for bit that of :func:`jeffrey`.
    new_i = power_mean(b_i, bias.expand_as(belief).gather(-1, i), beta, r)
    rest = belief.scatter(-1, i, 0.0).sum(-1, keepdim=True)  # 1 - b(i) without its cancellation
    fire = (delta > threshold).to(belief.dtype)
    certain = (rest <= 0).to(belief.dtype)
    # (1 - b̂(i)) / (1 - b(i)); clamped so that a row that does not fire never meets inf * 0.
    scale = ((1 - new_i) / (rest + certain)).clamp_max(torch.finfo(belief.dtype).max)
    out = belief * (fire * scale + (1 - fire))
    out = out.scatter_(-1, i, fire * new_i + (1 - fire) * b_i)
    if belief.device.type == "cpu" and not bool(certain.any()):
        # b(i) = 1 is rare, and where no row has it the spread adds only zeros; on a GPU,
        # which would synchronize here, it is always added.
        return out
    return torch.addcmul(out, _spread(belief, bias.expand_as(belief), i), fire * certain * (1 - new_i))


def _normalization(belief, bias, op) -> torch.Tensor:
    """Eq. 7 with ``op``'s β and r: the fast path where they are fixed and ``r = 1``, else the
    general log-space :func:`normalize`. The one place that chooses."""
    if op._fixed is not None and op._fixed[1] == 1.0:
        return _normalize_fixed(belief, bias, op.beta, op._fixed[0])
    return normalize(belief, bias, op.beta, op.r)


def _check_beta(beta) -> float:
    b = float(beta)
    if not (0.0 < b < 1.0):
        raise ValueError(f"beta must be in (0, 1), got {beta!r}")
    return b


def _check_r(r) -> float:
    r = float(r)
    if not math.isfinite(r):
        raise ValueError(f"r must be finite, got {r!r}")
    return r


def _check_threshold(threshold) -> float:
    t = float(threshold)
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"threshold must be finite and >= 0, got {threshold!r}")
    return t


def _check_temperature(temperature) -> float:
    t = float(temperature)
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"temperature must be finite and >= 0, got {temperature!r}")
    return t


def _after_load(module, incompatible_keys) -> None:
    module.refresh()


class NoRevision(nn.Module):
    """The identity revision (methods ``normal`` and ``bias_init``)."""

    padding_safe = True

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return belief


class _PowerMeanRevision(nn.Module):
    """Holds β (as a logit, so a learnable β stays in (0, 1)) and r (unconstrained; the power
    mean is smooth through r = 0, see :func:`power_mean`).

    ``padding_safe``: the operators give the same result on a belief zero-padded with values
    whose belief and bias are both 0 (so several attributes can be revised in one call).

    Fixed values (``learnable=False``) are read once into Python numbers, which select the fast
    path (module docstring): at construction, after ``load_state_dict`` and ``.to(...)``. Call
    :meth:`refresh` after writing the buffers in place.
    """

    padding_safe = True

    def __init__(self, beta: float = 0.5, r: float = 1.0, learnable: bool = False):
        super().__init__()
        beta = _check_beta(beta)
        logit = torch.tensor(math.log(beta / (1 - beta)))
        r = torch.tensor(_check_r(r))
        self.learnable = bool(learnable)
        self._register("beta_logit", logit, self.learnable)
        self._register("r", r, self.learnable)
        self.refresh()
        self.register_load_state_dict_post_hook(_after_load)

    def refresh(self) -> None:
        """Re-read fixed β and r into the fast path's constants (``None``: the general path)."""
        self._fixed = None if self.learnable else (float(self.beta), float(self.r))

    @property
    def fixed(self) -> tuple[float, float] | None:
        """``(β, r)`` as the numbers the fast paths read, where they are fixed; ``None`` for a
        learnable operator (the general path)."""
        return self._fixed

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.refresh()
        return out

    def _register(self, name: str, value: torch.Tensor, learnable: bool) -> None:
        # Same names either way, so a state_dict fitted with learnable=True loads into a fixed
        # operator and back.
        if learnable:
            setattr(self, name, nn.Parameter(value))
        else:
            self.register_buffer(name, value)

    @property
    def beta(self) -> torch.Tensor:
        return torch.sigmoid(self.beta_logit)

    def extra_repr(self) -> str:
        return f"beta={self.beta.item():.4g}, r={self.r.item():.4g}, learnable={self.learnable}"


class Normalization(_PowerMeanRevision):
    """Belief normalization with the bias belief, paper Eq. 7 (model §5).

    ``b̂ = ((1 - β) b^r + β (b*)^r)^(1/r)``, renormalized; ``r = 0`` is ``b^(1-β) (b*)^β``.
    Differentiable in ``b``, ``b*``, β and r (through r = 0, by a second-order expansion for
    ``|r| < 1e-3``).

    Args:
        beta: weight of the bias, in (0, 1).
        r: the power of the mean, any finite number.
        learnable: make β (through a sigmoid) and r trainable ``nn.Parameter``s.

    Shapes: ``belief`` ``(..., M)``, ``bias`` broadcastable to it; returns ``(..., M)``.

    Examples:
        >>> norm = Normalization(beta=0.5, r=1.0)
        >>> norm(torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.5]))
        tensor([0.7500, 0.2500])
    """

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return _normalization(belief, bias, self)


class JeffreyRevision(_PowerMeanRevision):
    """Belief revision with Jeffrey's rule, paper Algorithm 1 (model §5).

    Args:
        beta, r: the power mean of Algorithm 1 line 4, as in :class:`Normalization`.
        threshold: revise only where ``max |b* - b| > threshold`` (>= 0).
        learnable: make β and r trainable; with ``temperature > 0`` also the threshold and the
            temperature (through its log, so it stays > 0). At ``temperature = 0`` the hard
            argmax and threshold have zero gradient almost everywhere, so they stay fixed.
        temperature: ``τ = 0`` (the default) is exactly Algorithm 1; ``τ > 0`` is the relaxed
            form :func:`jeffrey_relaxed` (softmax index, sigmoid gate).

    Examples:
        >>> jr = JeffreyRevision(beta=0.5, r=1.0, threshold=0.1)
        >>> jr(torch.tensor([0.5, 0.25, 0.25]), torch.tensor([0.25, 0.25, 0.5]))
        tensor([0.3750, 0.3125, 0.3125])
    """

    def __init__(
        self,
        beta: float = 0.5,
        r: float = 1.0,
        threshold: float = 0.1,
        learnable: bool = False,
        temperature: float = 0.0,
    ):
        super().__init__(beta, r, learnable)
        tau = _check_temperature(temperature)
        relaxed = self.learnable and tau > 0
        self._register("threshold", torch.tensor(_check_threshold(threshold)), relaxed)
        self._register("log_temperature", torch.tensor(math.log(tau) if tau > 0 else -math.inf), relaxed)
        self.refresh()

    @property
    def temperature(self) -> torch.Tensor:
        return torch.exp(self.log_temperature)

    def refresh(self) -> None:
        """Also re-read whether the relaxed form is used (τ > 0; a learnable τ stays > 0) and
        the fixed threshold: once per value, not every step, which would synchronize a GPU."""
        super().refresh()
        if not hasattr(self, "log_temperature"):  # called from the base class's __init__
            return
        t = self.log_temperature
        self._relaxed = isinstance(t, nn.Parameter) or bool(t > -math.inf)
        self._threshold = None if isinstance(self.threshold, nn.Parameter) else float(self.threshold)

    @property
    def fixed_threshold(self) -> float | None:
        """The threshold as a number where it is fixed, else ``None`` (learnable, relaxed)."""
        return self._threshold

    def relaxed(self) -> bool:
        """Whether the relaxed form :func:`jeffrey_relaxed` is used (τ > 0)."""
        return self._relaxed

    def _jeffrey(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        if self._relaxed:
            return jeffrey_relaxed(belief, bias, self.beta, self.r, self.threshold, self.temperature)
        if self._fixed is None:
            return jeffrey(belief, bias, self.beta, self.r, self.threshold.to(belief))
        if torch.compiler.is_compiling():
            # The general path, traced whole (the fast path's host check would break the graph),
            # with the fixed values as Python numbers so that no branch depends on a tensor.
            return jeffrey(belief, bias, self.beta, self._fixed[1], self._threshold)
        return _jeffrey_fixed(belief, bias, self.beta, *self._fixed, self._threshold)

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return self._jeffrey(belief, bias)

    def extra_repr(self) -> str:
        return (f"{super().extra_repr()}, threshold={self.threshold.item():.4g}, "
                f"temperature={self.temperature.item():.4g}")


class JeffreyNormalization(JeffreyRevision):
    """The paper's proposed revision (Section III-D, Algorithm 2 lines 6-7; model §6).

    ``Normalization(JeffreyRevision(b, b*), b*)`` with one β and one r shared by both steps; the
    normalization applies whether or not the Jeffrey step fired. Takes the arguments of
    :class:`JeffreyRevision` (``temperature`` relaxes the Jeffrey step).

    Examples:
        >>> prop = JeffreyNormalization(beta=0.5, r=1.0, threshold=0.1)
        >>> prop(torch.tensor([0.5, 0.25, 0.25]), torch.tensor([0.25, 0.25, 0.5]))
        tensor([0.3125, 0.2812, 0.4062])
    """

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return _normalization(self._jeffrey(belief, bias), bias, self)
