"""Property-based tests of every revision operator and method (model §5-6).

Beliefs mix exact zeros, one-hots and entries down to 1e-30; ``r`` is drawn from [-5, 5] with 0
and values near it, β from (0, 1) (denormals and values that round to 0 or 1 in float32
included), thresholds from [0, 1]; each property runs on at least 500 examples. Operators with
fixed values run their fast paths; :func:`test_fast_paths_equal_the_general_path` checks those
against the general (learnable) path on the same draws.
"""

import functools

import pytest
import torch
from hydra.utils import get_class
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from dbelief.core.update import BeliefUpdate
from dbelief.rl.builders import make_belief_transform
from dbelief.core.revision import (
    JeffreyNormalization,
    JeffreyRevision,
    NoRevision,
    Normalization,
    _jeffrey_fixed,
    jeffrey,
    power_mean,
)

from conftest import make_cfg

EXAMPLES = settings(max_examples=500, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
METHODS = ["normal", "bias_init", "bias_combine", "jeffrey", "proposed"]
DTYPES = st.sampled_from([torch.float32, torch.float64])
R = st.one_of(st.just(0.0), st.floats(-5, 5), st.sampled_from([-5.0, 5.0, 1e-4, -1e-4, 1.0]))
BETA = st.one_of(st.floats(0, 1, exclude_min=True, exclude_max=True),
                 st.sampled_from([1e-30, 1e-7, 0.5, 1 - 1e-7, 1 - 1e-12]))
THRESHOLD = st.one_of(st.floats(0, 1), st.sampled_from([0.0, 0.1, 1.0]))
TINY = [1e-30, 1e-20, 1e-10, 1e-5]


@st.composite
def distribution(draw, size, floor=None):
    """A distribution over ``size`` values: a one-hot, or weights that are exact zeros, tiny
    values down to 1e-30 or anything in [1e-30, 1], normalized. With ``floor``, every entry is
    0 or at least ``floor`` (after normalization)."""
    if draw(st.booleans()):
        w = [0.0] * size
        w[draw(st.integers(0, size - 1))] = 1.0
        return w
    if floor is None:
        entry = st.one_of(st.just(0.0), st.sampled_from(TINY), st.floats(1e-30, 1.0))
    else:
        entry = st.one_of(st.just(0.0), st.floats(floor * size, 1.0))
    w = draw(st.lists(entry, min_size=size, max_size=size))
    if sum(w) == 0:
        w[draw(st.integers(0, size - 1))] = 1.0
    total = sum(w)
    return [v / total for v in w]


@st.composite
def belief_and_bias(draw, floor_belief=None, floor_bias=None):
    M = draw(st.integers(1, 13))
    dtype = draw(DTYPES)
    b = torch.tensor(draw(distribution(M, floor_belief)), dtype=torch.float64).to(dtype)
    bias = torch.tensor(draw(distribution(M, floor_bias)), dtype=torch.float64).to(dtype)
    return b, bias


def assert_distribution(out: torch.Tensor, where=""):
    assert torch.isfinite(out).all(), f"{where}: not finite: {out}"
    assert (out >= 0).all(), f"{where}: negative: {out}"
    total = float(out.double().sum(-1).max()), float(out.double().sum(-1).min())
    assert abs(total[0] - 1) <= 1e-5 and abs(total[1] - 1) <= 1e-5, f"{where}: sums {total}: {out}"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The operators run on tensors of a few dozen entries, where a second intra-op thread
    only waits for the first (a 100x slowdown on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def assert_close(actual, expected, rtol, atol, where=""):
    """``torch.testing.assert_close`` without its overhead, which would dominate here."""
    actual, expected = actual.double(), expected.double()
    ok = bool(((actual - expected).abs() <= atol + rtol * expected.abs()).all())
    assert ok, f"{where}: {actual} is not close to {expected}"


# ---------------------------------------------------------------------------- operators
OPERATORS = {
    "NoRevision": lambda beta, r, t: NoRevision(),
    "Normalization": lambda beta, r, t: Normalization(beta, r),
    "JeffreyRevision": JeffreyRevision,
    "JeffreyNormalization": JeffreyNormalization,
}


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(), beta=BETA, r=R, threshold=THRESHOLD)
def test_every_operator_returns_a_distribution(pair, beta, r, threshold):
    """Each operator of dbelief.core.revision on the same drawn example (500 examples each)."""
    b, bias = pair
    for name, make in OPERATORS.items():
        out = make(beta, r, threshold)(b, bias)
        assert out.shape == b.shape and out.dtype == b.dtype, name
        assert_distribution(out, name)


# r = 1 and r = 0 have their own fast paths; draw them often.
FAST_R = st.one_of(st.sampled_from([1.0, 0.0]), R)
# Learnable copies of the operators take the general path (log-space mean, softmax, where).
FAST = {
    "Normalization": lambda beta, r, t, learnable: Normalization(beta, r, learnable=learnable),
    "JeffreyRevision": lambda beta, r, t, learnable: JeffreyRevision(beta, r, t, learnable=learnable),
    "JeffreyNormalization": lambda beta, r, t, learnable: JeffreyNormalization(beta, r, t, learnable=learnable),
}
FAST_TOL = {torch.float32: 1e-5, torch.float64: 1e-6}


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(), beta=BETA, r=FAST_R, threshold=THRESHOLD)
def test_fast_paths_equal_the_general_path(pair, beta, r, threshold):
    """Every fixed operator (its fast path at r = 1 and for hard Jeffrey; at any other r the
    general path's arithmetic with fixed numbers) equals the learnable general path with the
    same values, within 1e-5 in float32 and 1e-6 in float64, on beliefs
    and biases with exact zeros and one-hots (model §5's zero rules)."""
    b, bias = pair
    for name, make in FAST.items():
        fast, general = make(beta, r, threshold, False), make(beta, r, threshold, True)
        assert fast.fixed is not None and general.fixed is None, name
        with torch.no_grad():
            out, ref = fast(b, bias), general(b, bias)
        assert out.dtype == b.dtype, name
        assert_close(out, ref, rtol=0, atol=FAST_TOL[b.dtype], where=f"{name} r={r} beta={beta}")


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(), beta=BETA, r=FAST_R, threshold=THRESHOLD)
def test_compiled_jeffrey_form_equals_the_eager_one(pair, beta, r, threshold):
    """The form of the fixed Jeffrey step that ``torch.compile`` traces (the general
    :func:`~dbelief.core.revision.jeffrey`), run eagerly here, equals the eager fast path on the
    same draws (zero rules, one-hots and ``b(i) = 1`` included) within the fast paths'
    tolerances."""
    b, bias = pair
    op = JeffreyRevision(beta, r, threshold)
    with torch.no_grad():
        out = jeffrey(b, bias, op.beta, op.r, op.threshold.to(b))
        ref = op(b, bias)
    assert out.shape == b.shape and out.dtype == b.dtype
    assert_close(out, ref, rtol=0, atol=FAST_TOL[b.dtype], where=f"r={r} beta={beta} t={threshold}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("r", [1.0, 0.0, 2.5, -1.5])
def test_compiled_jeffrey_form_on_batches(dtype, r):
    """The traced form (:func:`~dbelief.core.revision.jeffrey`) on a batch
    ``(rows, attributes, M)`` with an unbatched and a batched bias: rows with ties in the max,
    ``b(i) = 1`` rows (with and without bias mass off ``i``), all-zero beliefs under a one-hot
    bias (the uniform spread), zero-padded values and rows that do not fire; values and
    gradients in the belief and the bias equal the eager form's."""
    g = torch.Generator().manual_seed(3)
    M, A, n = 7, 3, 40
    bias = torch.rand(A, M, generator=g, dtype=dtype)
    bias[2, 4:] = 0  # a padded attribute
    bias[1] = 0
    bias[1, 5] = 1.0  # one-hot: b(i) = 1 elsewhere leaves no bias mass off i
    bias = bias / bias.sum(-1, keepdim=True)
    b = torch.rand(n, A, M, generator=g, dtype=dtype) * (bias > 0)
    b[::4, 0] = 0
    b[::4, 0, 2] = 1.0  # b(i) = 1
    b[1::4, 1] = 0
    b[1::4, 1, 0] = 1.0  # b(i) = 1 with a one-hot bias elsewhere: the uniform spread
    b[2::4, 1] = 0  # all zero
    b[3::4, 0] = bias[0]  # no revision
    b[5, 2, :4] = 0.25  # ties in |b* - b|
    total = b.sum(-1, keepdim=True)
    b = b / torch.where(total > 0, total, torch.ones_like(total))
    beta = torch.tensor(0.3, dtype=dtype)
    for z in (bias, bias.expand(n, A, M).clone()):
        b1, z1 = b.clone().requires_grad_(), z.clone().requires_grad_()
        b2, z2 = b.clone().requires_grad_(), z.clone().requires_grad_()
        ref = _jeffrey_fixed(b1, z1, beta, 0.3, r, 0.1)
        out = jeffrey(b2, z2, beta, r, 0.1)
        w = torch.rand(ref.shape, generator=g, dtype=dtype)
        (ref * w).sum().backward()
        (out * w).sum().backward()
        tol = FAST_TOL[dtype]
        assert_close(out, ref, rtol=0, atol=tol, where=f"values r={r}")
        assert_close(b2.grad, b1.grad, rtol=0, atol=10 * tol, where=f"d/db r={r}")
        assert_close(z2.grad, z1.grad, rtol=0, atol=10 * tol, where=f"d/db* r={r}")


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(), beta=BETA, r=R, threshold=THRESHOLD)
def test_jeffrey_keeps_the_ratios_of_the_other_entries(pair, beta, r, threshold):
    """Jeffrey's J-condition on the partition {i, not i} (Algorithm 1): where the revision
    fires, ``b̂(· | not i) = b(· | not i)``, and ``b̂(i)`` is the power mean of ``b(i)`` and
    ``b*(i)``; where it does not fire, ``b̂ = b``."""
    b, bias = pair
    op = JeffreyRevision(beta, r, threshold)
    out = op(b, bias)
    diff = (bias - b).abs()
    i = int(torch.nonzero(diff == diff.max())[0])  # first index on ties
    if not bool(diff[i] > op.threshold.to(b)):
        assert torch.equal(out, b)
        return
    new_i = power_mean(b[i], bias[i], op.beta, r)
    lo, hi = sorted((float(b[i]), float(bias[i])))
    assert lo - 1e-6 <= float(out[i]) <= hi + 1e-6
    assert float(out[i]) == pytest.approx(float(new_i), rel=1e-5, abs=1e-7)
    others = torch.ones_like(b, dtype=torch.bool)
    others[i] = False
    kept, before = out[others].double(), b[others].double()
    # b(i) = 1: the mass is spread by the bias instead; b̂(i) = 1: nothing is left to compare.
    if before.sum() > 0 and kept.sum() > 0:
        assert_close(kept / kept.sum(), before / before.sum(), rtol=0, atol=1e-5)


# For 0 < r, an entry where the other operand is 0 is scaled by (1 - β)^(1/r) ≈ exp(-β/r): it
# reaches its limit only for β << r, so the limits are checked for r <= 0 and r >= 1e-20.
R_LIMIT = R.filter(lambda r: r <= 0 or r >= 1e-20)


def _limit(operand, other, r):
    """``lim Normalization`` as the weight of ``other`` goes to 0 (model §5): ``operand``, but
    for r <= 0 an entry where ``other`` is 0 is 0 for every β (and an empty result is the bias)."""
    if r > 0:
        return operand
    kept = (operand * (other > 0)).double()
    return kept / kept.sum() if kept.sum() > 0 else None


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(floor_bias=1e-3), r=R_LIMIT)
def test_normalization_with_beta_to_0_returns_the_belief(pair, r):
    """The bias's non-zero entries are >= 1e-3 here: for r < 0 the β at which the limit is
    reached shrinks like ``b*(j)^(-r)``, and float cannot go below that for 1e-30 entries."""
    b, bias = pair
    out = Normalization(1e-30, r)(b, bias)
    expected = _limit(b, bias, r)
    expected = bias if expected is None else expected
    assert_close(out, expected, rtol=0, atol=1e-5)


@pytest.mark.slow
@EXAMPLES
@given(pair=belief_and_bias(floor_belief=1e-3), r=R_LIMIT)
def test_normalization_with_beta_to_1_returns_the_bias(pair, r):
    b, bias = pair
    out = Normalization(1 - 1e-12, r)(b, bias)
    expected = _limit(bias, b, r)
    expected = bias if expected is None else expected
    assert_close(out, expected, rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------- methods
@functools.cache
def _method(name):
    """The method's revision class, the names of the drawn parameters it takes, and the
    transform built from its config (resolved once: Hydra's per-call checks would dominate)."""
    cfg = make_cfg(f"method={name}")
    node = OmegaConf.to_container(cfg.method.revision, resolve=True)
    cls = get_class(node.pop("_target_"))
    drawn = tuple(k for k in ("beta", "r", "threshold") if k in node)
    return cls, drawn, make_belief_transform(cfg, _fetch_map())


@functools.cache
def _fetch_map():
    from dbelief.domains.fetch import FetchEnv

    return FetchEnv(**OmegaConf.to_container(make_cfg().env, resolve=True), batch_size=[1]).map


@st.composite
def attribute_beliefs(draw):
    dtype = draw(DTYPES)
    return {a: torch.tensor(draw(distribution(M)), dtype=torch.float64).to(dtype)
            for a, M in (("x", 13), ("y", 13), ("l", 4))}


# Stacked and per-attribute revisions differ only by rounding (vectorized and scalar kernels),
# which the power mean's ``logaddexp(...) / r`` magnifies by up to 1 / |r| = 1000 near r = 0.
SAME = {torch.float32: dict(rtol=2e-4, atol=1e-5), torch.float64: dict(rtol=1e-9, atol=1e-12)}


@pytest.mark.slow
@EXAMPLES
@given(beliefs=attribute_beliefs(), beta=BETA, r=R, threshold=THRESHOLD)
def test_every_method_revision_returns_distributions(beliefs, beta, r, threshold):
    """Each method of conf/method, with the drawn β, r and threshold, through
    ``BeliefUpdate.revise`` (stacked, zero-padded beliefs of x, y, l): every attribute's revised
    belief is a distribution, padding stays 0, and it equals the revision applied attribute by
    attribute."""
    dtype = beliefs["x"].dtype
    for method in METHODS:
        cls, drawn, base = _method(method)
        values = {"beta": beta, "r": r, "threshold": threshold}
        revision = cls(**{k: values[k] for k in drawn})
        filt = base.filter
        update = BeliefUpdate(filt, revision, bias=base.biases(), init=base.init, dtype=dtype)
        stacked = filt.stack(beliefs).unsqueeze(0)
        out = update.revise(stacked)
        assert out.shape == stacked.shape and (out[..., 2, 4:] == 0).all(), method
        biases = update.biases()
        for a, revised in filt.unstack(out[0]).items():
            assert_distribution(revised, f"{method}/{a}")
            alone = revision(beliefs[a], biases[a])
            assert_close(revised, alone, **SAME[dtype], where=f"{method}/{a}")
