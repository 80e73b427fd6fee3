"""Normalization (Eq. 7), JeffreyRevision (Alg. 1) and the proposed composition (model §5-6)
against hand-computed values."""

import math

import pytest
import torch

from dbelief import JeffreyNormalization, JeffreyRevision, NoRevision, Normalization
from dbelief.core.revision import power_mean

t = torch.tensor


def close(a, b, tol=1e-6):
    return torch.allclose(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64), atol=tol)


class TestNormalization:
    def test_linear_r1(self):
        # ((1-β) b + β b*) with β = 0.5: (0.5*0.6 + 0.5*0.2, 0.5*0.4 + 0.5*0.8) = (0.4, 0.6)
        out = Normalization(0.5, 1.0)(t([0.6, 0.4]), t([0.2, 0.8]))
        assert close(out, [0.4, 0.6])

    def test_beta_weights(self):
        # β = 0.25: 0.75*[1, 0] + 0.25*[0.5, 0.5] = [0.875, 0.125]
        assert close(Normalization(0.25, 1.0)(t([1.0, 0.0]), t([0.5, 0.5])), [0.875, 0.125])

    def test_r2_renormalized(self):
        # sqrt(0.5*0.36 + 0.5*0.04) = sqrt(0.2); sqrt(0.5*0.16 + 0.5*0.64) = sqrt(0.4)
        a, b = math.sqrt(0.2), math.sqrt(0.4)
        out = Normalization(0.5, 2.0)(t([0.6, 0.4]), t([0.2, 0.8]))
        assert close(out, [a / (a + b), b / (a + b)])

    def test_r0_geometric(self):
        # b^(1-β) b*^β with β = 0.5: sqrt(0.6*0.2), sqrt(0.4*0.8)
        a, b = math.sqrt(0.12), math.sqrt(0.32)
        out = Normalization(0.5, 0.0)(t([0.6, 0.4]), t([0.2, 0.8]))
        assert close(out, [a / (a + b), b / (a + b)])

    def test_r_near_zero_is_continuous(self):
        b, bs = t([0.6, 0.3, 0.1], dtype=torch.float64), t([0.2, 0.5, 0.3], dtype=torch.float64)
        g = Normalization(0.3, 0.0)(b, bs)
        for r in (1e-4, -1e-4, 2e-3, -2e-3):
            assert close(Normalization(0.3, r)(b, bs), g, tol=5e-3)

    def test_negative_r_zero_entry_is_zero(self):
        # r = -1: harmonic mean; an entry where b or b* is 0 gives 0 (model §5).
        out = Normalization(0.5, -1.0)(t([0.5, 0.5, 0.0]), t([0.0, 0.5, 0.5]))
        assert close(out, [0.0, 1.0, 0.0])

    def test_negative_r_harmonic(self):
        # ((0.5/0.6 + 0.5/0.2)^-1, (0.5/0.4 + 0.5/0.8)^-1) = (0.3, 0.5333...)
        h1, h2 = 1 / (0.5 / 0.6 + 0.5 / 0.2), 1 / (0.5 / 0.4 + 0.5 / 0.8)
        out = Normalization(0.5, -1.0)(t([0.6, 0.4]), t([0.2, 0.8]))
        assert close(out, [h1 / (h1 + h2), h2 / (h1 + h2)])

    def test_sum_zero_returns_bias(self):
        # Disjoint supports with r <= 0: every entry is 0, so b* is returned.
        bias = t([0.0, 0.3, 0.7])
        assert close(Normalization(0.5, -2.0)(t([1.0, 0.0, 0.0]), bias), bias)
        assert close(Normalization(0.5, 0.0)(t([1.0, 0.0, 0.0]), bias), bias)

    def test_tiny_values_no_overflow(self):
        out = Normalization(0.5, -5.0)(t([1e-30, 1.0]), t([1.0, 1e-30]))
        assert torch.isfinite(out).all() and close(out, [0.5, 0.5])

    def test_batch_dims_dtype_device(self):
        b = torch.rand(2, 3, 5, dtype=torch.float64)
        b = b / b.sum(-1, keepdim=True)
        bias = torch.full((5,), 0.2, dtype=torch.float64)
        out = Normalization(0.5, 1.0)(b, bias)
        assert out.shape == (2, 3, 5) and out.dtype == torch.float64
        assert close(out, 0.5 * b + 0.1)

    @pytest.mark.parametrize("beta", [0.0, 1.0, -0.1, 1.5, float("nan")])
    def test_bad_beta(self, beta):
        with pytest.raises(ValueError, match="beta"):
            Normalization(beta=beta)

    @pytest.mark.parametrize("r", [float("inf"), float("nan"), -float("inf")])
    def test_bad_r(self, r):
        with pytest.raises(ValueError, match="r must be finite"):
            Normalization(r=r)


class TestJeffrey:
    def test_fires_and_rescales(self):
        # diff = (0.25, 0, 0.25): first index 0; b̂0 = 0.5*0.5 + 0.5*0.25 = 0.375;
        # others scaled by (1 - 0.375)/(1 - 0.5) = 1.25 -> 0.3125 each.
        out = JeffreyRevision(0.5, 1.0, 0.1)(t([0.5, 0.25, 0.25]), t([0.25, 0.25, 0.5]))
        assert close(out, [0.375, 0.3125, 0.3125])

    def test_j_condition_ratios_kept(self):
        b = t([0.1, 0.6, 0.3])
        out = JeffreyRevision(0.5, 1.0, 0.1)(b, t([0.3, 0.2, 0.5]))
        # revised index 1 (|0.2-0.6| = 0.4): b̂1 = 0.4; others x (0.6/0.4) = 1.5
        assert close(out, [0.15, 0.4, 0.45])
        assert close(out[2] / out[0], b[2] / b[0])

    def test_paper_example_corrected(self):
        # model §8: P(A) = 0.5, P(B) = 0.2, P(C) = 0.3; evidence P*(A) = 0.4 -> 0.24, 0.36.
        # With r = 1 and β = 0.5, b̂(A) = 0.4 needs b*(A) = 0.3.
        out = JeffreyRevision(0.5, 1.0, 0.1)(t([0.5, 0.2, 0.3]), t([0.3, 0.3, 0.4]))
        assert close(out, [0.4, 0.24, 0.36])

    def test_threshold_is_strict(self):
        b, bias = t([0.75, 0.25]), t([0.5, 0.5])  # max diff exactly 0.25
        assert close(JeffreyRevision(0.5, 1.0, 0.25)(b, bias), b)
        assert close(JeffreyRevision(0.5, 1.0, 0.24)(b, bias), [0.625, 0.375])

    def test_below_threshold_unchanged(self):
        b = t([0.45, 0.55])
        assert torch.equal(JeffreyRevision(0.5, 1.0, 0.1)(b, t([0.5, 0.5])), b)

    def test_first_index_on_ties(self):
        # diffs (0.25, 0.25, 0.5 ... ) -> tie between 0 and 1 at 0.25 once index 2 is level
        b, bias = t([0.5, 0.0, 0.5]), t([0.25, 0.25, 0.5])
        # |diff| = (0.25, 0.25, 0): first index 0 -> b̂0 = 0.375, others x 1.25
        assert close(JeffreyRevision(0.5, 1.0, 0.1)(b, bias), [0.375, 0.0, 0.625])

    def test_certain_entry_spreads_by_bias(self):
        # b = one-hot at 2, b* = (0.5, 0.25, 0.25): diffs (0.5, 0.25, 0.75) -> i = 2;
        # b̂2 = 0.625; remaining 0.375 in proportion to b* over {0, 1}: 0.25, 0.125
        out = JeffreyRevision(0.5, 1.0, 0.1)(t([0.0, 0.0, 1.0]), t([0.5, 0.25, 0.25]))
        assert close(out, [0.25, 0.125, 0.625])

    def test_power_mean_entry(self):
        # r = 2: b̂0 = sqrt(0.5*0.81 + 0.5*0.01) = sqrt(0.41); others x (1-b̂0)/0.1
        out = JeffreyRevision(0.5, 2.0, 0.1)(t([0.9, 0.1]), t([0.1, 0.9]))
        n = math.sqrt(0.41)
        assert close(out, [n, 1 - n])

    def test_batched_mixed_firing(self):
        b = t([[0.5, 0.25, 0.25], [0.3, 0.3, 0.4]])
        out = JeffreyRevision(0.5, 1.0, 0.1)(b, t([0.25, 0.25, 0.5]))
        assert close(out[0], [0.375, 0.3125, 0.3125]) and close(out[1], b[1])

    @pytest.mark.parametrize("threshold", [-0.1, float("nan"), float("inf")])
    def test_bad_threshold(self, threshold):
        with pytest.raises(ValueError, match="threshold"):
            JeffreyRevision(threshold=threshold)


class TestProposed:
    def test_jeffrey_then_normalization(self):
        # Jeffrey -> (0.375, 0.3125, 0.3125); then 0.5*that + 0.5*b* = (0.3125, 0.28125, 0.40625)
        out = JeffreyNormalization(0.5, 1.0, 0.1)(t([0.5, 0.25, 0.25]), t([0.25, 0.25, 0.5]))
        assert close(out, [0.3125, 0.28125, 0.40625])

    def test_normalization_applies_when_jeffrey_does_not_fire(self):
        b, bias = t([0.45, 0.55]), t([0.5, 0.5])
        assert close(JeffreyNormalization(0.5, 1.0, 0.1)(b, bias), [0.475, 0.525])

    def test_same_beta_r_both_steps(self):
        prop = JeffreyNormalization(0.3, 2.0, 0.0)
        b, bias = t([0.7, 0.2, 0.1]), t([0.2, 0.3, 0.5])
        expect = Normalization(0.3, 2.0)(JeffreyRevision(0.3, 2.0, 0.0)(b, bias), bias)
        assert close(prop(b, bias), expect)


def test_no_revision_identity():
    b = t([0.2, 0.8])
    assert NoRevision()(b, t([0.5, 0.5])) is b


def test_power_mean_scalar():
    assert close(power_mean(t(0.9), t(0.1), 0.5, 1.0), 0.5)
    assert close(power_mean(t(0.9), t(0.1), 0.5, 0.0), 0.3)
    assert close(power_mean(t(0.9), t(0.1), 0.5, -1.0), 1 / (0.5 / 0.9 + 0.5 / 0.1))


def test_learnable_parameters_are_constrained():
    n = Normalization(0.2, 1.5, learnable=True)
    names = {k for k, _ in n.named_parameters()}
    assert names == {"beta_logit", "r"}
    assert close(n.beta, 0.2) and close(n.r, 1.5)
    with torch.no_grad():
        n.beta_logit.fill_(100.0)
    assert 0 < n.beta.item() <= 1


def test_fast_path_is_chosen_once_and_follows_loaded_values():
    """A fixed operator reads β, r (and the threshold, the temperature) into its fast path at
    construction, and again when fitted values are loaded or it is converted; learnable ones
    keep the general path."""
    b, bias = t([0.7, 0.2, 0.1]), t([0.2, 0.3, 0.5])
    n = Normalization(0.5, 1.0)
    assert n.fixed == (0.5, 1.0) and Normalization(0.5, 1.0, learnable=True).fixed is None
    n.load_state_dict(Normalization(0.25, 0.0).state_dict())
    assert n.fixed == (0.25, 0.0)
    assert close(n(b, bias), Normalization(0.25, 0.0)(b, bias))
    assert n.double().fixed == pytest.approx((0.25, 0.0)) and n(b.double(), bias.double()).dtype == torch.float64
    j = JeffreyRevision(0.5, 1.0, threshold=0.1)
    assert not j.relaxed() and j.fixed_threshold == pytest.approx(0.1)
    j.load_state_dict(JeffreyRevision(0.5, 1.0, threshold=0.6, temperature=0.05).state_dict())
    assert j.relaxed() and j.fixed_threshold == pytest.approx(0.6)
    with torch.no_grad():
        n.r.fill_(1.0)  # an in-place write is only seen after refresh()
    assert n.fixed[1] == 0.0
    n.refresh()
    assert n.fixed[1] == 1.0


def test_power_mean_float_r_shortcuts_equal_the_tensor_r_arithmetic():
    """A float ``r`` (1: no products or quotient by r; any sign: the zero rule decided in
    Python) gives the same mean as a learnable tensor ``r`` (the general arithmetic): the same
    zeros and the other values within float32's 1e-5."""
    g = torch.Generator().manual_seed(1)
    u = torch.rand(4000, generator=g) * (torch.rand(4000, generator=g) < 0.8)
    v = torch.rand(4000, generator=g) * (torch.rand(4000, generator=g) < 0.8)
    beta = torch.tensor(0.3)
    for r in (1.0, 2.5, -1.5):
        got = power_mean(u, v, beta, r)
        ref = power_mean(u, v, beta, torch.tensor(r, requires_grad=True)).detach()
        assert got.dtype == ref.dtype == torch.float32
        assert torch.equal(got == 0, ref == 0), r
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-7, msg=lambda m: f"r={r}: {m}")
        assert bool((got == 0).any()) and bool((got > 0).any())


