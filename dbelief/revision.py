"""Belief revision operators: Normalization (Eq. 7), Jeffrey's rule (Algorithm 1) and their
composition, the paper's proposed method (Section III-D, Algorithm 2). SPEC §5-6.

All operators take ``(belief, bias)`` tensors of shape ``(..., M)`` (any leading batch dims)
and return a revised belief of the same shape, dtype and device. The power mean is computed in
log space, so beliefs down to 1e-30 and ``r`` in [-5, 5] neither overflow nor produce NaN.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "power_mean",
    "normalize",
    "jeffrey",
    "NoRevision",
    "Normalization",
    "JeffreyRevision",
    "JeffreyNormalization",
]

# Below this |r| the power mean uses its second-order expansion around the geometric mean, so
# it (and its gradient in r) is smooth through r = 0.
_R_EPS = 1e-3


def _log(t: torch.Tensor) -> torch.Tensor:
    return torch.log(t.clamp_min(0))


def _log_power_mean(log_u, log_v, beta, r):
    """``log(((1 - beta) u^r + beta v^r)^(1/r))``, with the geometric limit at r = 0.

    For r <= 0 an entry where u or v is 0 gives -inf (the mean is 0), as SPEC §5 asks, also
    where β has rounded to exactly 0 or 1 (a float32 sigmoid of an extreme logit): there the
    arithmetic meets ``0 * inf`` or ``inf - inf``, whose NaN is read as that zero.
    """
    beta = torch.as_tensor(beta, dtype=log_u.dtype, device=log_u.device)
    if not (isinstance(r, torch.Tensor) and r.requires_grad):
        # Fixed r: pick the branch once instead of computing both (fewer ops per step).
        r = float(r)
        if r == 0.0:
            return _nan_is_zero((1 - beta) * log_u + beta * log_v)
        if r > 0 and r >= _R_EPS:  # zero operands give -inf terms that logaddexp drops: no NaN
            return torch.logaddexp(r * log_u + torch.log1p(-beta), r * log_v + torch.log(beta)) / r
        if r <= -_R_EPS:
            return _nan_is_zero(
                torch.logaddexp(r * log_u + torch.log1p(-beta), r * log_v + torch.log(beta)) / r
            )
    r = torch.as_tensor(r, dtype=log_u.dtype, device=log_u.device)
    small = r.abs() < _R_EPS
    r_safe = torch.where(small, torch.full_like(r, _R_EPS), r)
    general = (
        torch.logaddexp(r_safe * log_u + torch.log1p(-beta), r_safe * log_v + torch.log(beta))
        / r_safe
    )
    finite = torch.isfinite(log_u) & torch.isfinite(log_v)
    u0 = torch.where(finite, log_u, torch.zeros_like(log_u))
    v0 = torch.where(finite, log_v, torch.zeros_like(log_v))
    geometric = (1 - beta) * u0 + beta * v0
    taylor = geometric + 0.5 * r * beta * (1 - beta) * (u0 - v0) ** 2
    # For 0 < r a zero operand only drops its term: the mean is w^(1/r) times the other one
    # (exact, where the expansion around the geometric mean would give 0).
    positive = r > 0
    r_pos = torch.where(positive, r, torch.ones_like(r))
    one_term = torch.where(torch.isneginf(log_v), log_u + torch.log1p(-beta) / r_pos,
                           log_v + torch.log(beta) / r_pos)
    dropped = torch.where(positive, one_term, torch.full_like(taylor, -math.inf))
    taylor = torch.where(finite, taylor, dropped)
    return _nan_is_zero(torch.where(small, taylor, general))


def _nan_is_zero(log_m: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isnan(log_m), torch.full_like(log_m, -math.inf), log_m)


def power_mean(u: torch.Tensor, v: torch.Tensor, beta, r) -> torch.Tensor:
    """Weighted power mean ``((1 - beta) u^r + beta v^r)^(1/r)`` elementwise (Eq. 7 before
    renormalization, Algorithm 1 line 4); ``r = 0`` is ``u^(1 - beta) v^beta``."""
    return torch.exp(_log_power_mean(_log(u), _log(v), beta, r))


def normalize(belief: torch.Tensor, bias: torch.Tensor, beta, r) -> torch.Tensor:
    """Eq. 7 (SPEC §5): the power mean of ``belief`` and ``bias``, renormalized over the last
    dim. Where every entry of the mean is 0 the bias is returned."""
    bias = bias.to(belief).expand_as(belief)
    log_m = _log_power_mean(_log(belief), _log(bias), beta, r)
    empty = torch.isneginf(log_m).all(-1, keepdim=True)
    safe = torch.where(empty, torch.zeros_like(log_m), log_m)
    return torch.where(empty, bias, torch.softmax(safe, dim=-1))


def jeffrey(belief: torch.Tensor, bias: torch.Tensor, beta, r, threshold) -> torch.Tensor:
    """Algorithm 1 (SPEC §5): revise the entry farthest from the bias, rescale the rest.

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
    rescaled = belief * scale
    prior = bias * others
    prior_mass = prior.sum(-1, keepdim=True)
    M = belief.shape[-1]
    spread = torch.where(
        prior_mass > 0, prior / prior_mass.clamp_min(torch.finfo(belief.dtype).tiny),
        others / max(M - 1, 1),
    ) * (1 - new_i)
    revised = torch.where(certain, spread, rescaled) * others + new_i * (1 - others)
    return torch.where(delta > threshold, revised, belief)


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


class NoRevision(nn.Module):
    """The identity revision (methods ``normal`` and ``bias_init``)."""

    padding_safe = True

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return belief


class _PowerMeanRevision(nn.Module):
    """Holds β (as a logit, so a learnable β stays in (0, 1)) and r (unconstrained).

    ``padding_safe``: the operators give the same result on a belief zero-padded with values
    whose belief and bias are both 0 (so several attributes can be revised in one call).
    """

    padding_safe = True

    def __init__(self, beta: float = 0.5, r: float = 1.0, learnable: bool = False):
        super().__init__()
        beta = _check_beta(beta)
        logit = torch.tensor(math.log(beta / (1 - beta)))
        r = torch.tensor(_check_r(r))
        self.learnable = bool(learnable)
        if self.learnable:
            self.beta_logit = nn.Parameter(logit)
            self.r = nn.Parameter(r)
        else:
            self.register_buffer("beta_logit", logit)
            self.register_buffer("r", r)

    @property
    def beta(self) -> torch.Tensor:
        return torch.sigmoid(self.beta_logit)

    def extra_repr(self) -> str:
        return f"beta={self.beta.item():.4g}, r={self.r.item():.4g}, learnable={self.learnable}"


class Normalization(_PowerMeanRevision):
    """Belief normalization with the bias belief, paper Eq. 7 (SPEC §5).

    ``b̂ = ((1 - β) b^r + β (b*)^r)^(1/r)``, renormalized; ``r = 0`` is ``b^(1-β) (b*)^β``.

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
        return normalize(belief, bias, self.beta, self.r)


class JeffreyRevision(_PowerMeanRevision):
    """Belief revision with Jeffrey's rule, paper Algorithm 1 (SPEC §5).

    Args:
        beta, r: the power mean of Algorithm 1 line 4, as in :class:`Normalization`.
        threshold: revise only where ``max |b* - b| > threshold`` (>= 0).
        learnable: make β and r trainable.

    Examples:
        >>> jr = JeffreyRevision(beta=0.5, r=1.0, threshold=0.1)
        >>> jr(torch.tensor([0.5, 0.25, 0.25]), torch.tensor([0.25, 0.25, 0.5]))
        tensor([0.3750, 0.3125, 0.3125])
    """

    def __init__(self, beta: float = 0.5, r: float = 1.0, threshold: float = 0.1, learnable: bool = False):
        super().__init__(beta, r, learnable)
        self.register_buffer("threshold", torch.tensor(_check_threshold(threshold)))

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return jeffrey(belief, bias, self.beta, self.r, self.threshold.to(belief))

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, threshold={self.threshold.item():.4g}"


class JeffreyNormalization(JeffreyRevision):
    """The paper's proposed revision (Section III-D, Algorithm 2 lines 6-7; SPEC §6).

    ``Normalization(JeffreyRevision(b, b*), b*)`` with one β and one r shared by both steps; the
    normalization applies whether or not the Jeffrey step fired.

    Examples:
        >>> prop = JeffreyNormalization(beta=0.5, r=1.0, threshold=0.1)
        >>> prop(torch.tensor([0.5, 0.25, 0.25]), torch.tensor([0.25, 0.25, 0.5]))
        tensor([0.3125, 0.2812, 0.4062])
    """

    def forward(self, belief: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        revised = jeffrey(belief, bias, self.beta, self.r, self.threshold.to(belief))
        return normalize(revised, bias, self.beta, self.r)
