"""Differentiability of every operator: gradcheck in float64, r smooth through 0, the
relaxed Jeffrey step, learnable knowledge through its fixed point, learnable transitions,
batch dims, dtypes, CUDA and the TensorDictModule wrappers (torch.compile: test_transform.py)."""

import pytest
import torch
from tensordict import TensorDict
from torch.autograd import gradcheck
from torch.func import functional_call

from dbelief import FactoredFilter, JeffreyNormalization, JeffreyRevision, Knowledge, Normalization
from dbelief.domains.fetch import FetchMap
from dbelief.core.exact import ExactFilter
from dbelief.core.knowledge import bias_belief
from dbelief.rl.modules import FilterModule, RevisionModule
from dbelief.core.revision import jeffrey, jeffrey_relaxed

D = torch.float64
SMALL = dict(map=["11#22", "11c22", "hhhhh", "hhhhh"], areas="1c2h", hall="h", target=[0, 0], object=[0, 4])


def rand_belief(*shape, seed=0, dtype=D):
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(2 * torch.randn(*shape, generator=g, dtype=dtype), -1)


def check_module(mod, *inputs):
    """gradcheck of ``mod(*inputs)`` in its inputs and every parameter at once."""
    names = [n for n, _ in mod.named_parameters()]
    params = [p.detach().clone().requires_grad_() for _, p in mod.named_parameters()]
    xs = [x.detach().clone().requires_grad_() for x in inputs]

    def f(*args):
        return functional_call(mod, dict(zip(names, args[len(xs):])), tuple(args[: len(xs)]))

    assert gradcheck(f, (*xs, *params))


REVISIONS = [
    lambda: Normalization(0.3, 1.0, learnable=True),
    lambda: Normalization(0.3, 0.0, learnable=True),
    lambda: Normalization(0.6, -1.5, learnable=True),
    lambda: JeffreyRevision(0.4, 2.0, 0.05, learnable=True),
    lambda: JeffreyRevision(0.4, 0.5, 0.05, learnable=True, temperature=0.1),
    lambda: JeffreyNormalization(0.4, 0.0, 0.05, learnable=True, temperature=0.1),
    lambda: JeffreyNormalization(0.4, -0.7, 0.05, learnable=True),
]


@pytest.mark.parametrize("make", REVISIONS)
def test_gradcheck_revisions(make):
    check_module(make().double(), rand_belief(2, 5), rand_belief(5, seed=1))


def test_learnable_names_and_constraints():
    j = JeffreyNormalization(0.2, 1.5, 0.1, learnable=True, temperature=0.05)
    assert {n for n, _ in j.named_parameters()} == {"beta_logit", "r", "threshold", "log_temperature"}
    assert abs(j.temperature.item() - 0.05) < 1e-7 and abs(j.beta.item() - 0.2) < 1e-7
    hard = JeffreyRevision(0.2, 1.5, 0.1, learnable=True)  # τ = 0: threshold stays fixed
    assert {n for n, _ in hard.named_parameters()} == {"beta_logit", "r"}
    # the same state_dict keys either way, so fitted values load into a fixed operator
    assert set(j.state_dict()) == set(JeffreyNormalization(temperature=0.3).state_dict())


def test_r_smooth_through_zero():
    # |r| < 1e-3 uses the second-order expansion: value and gradient in r barely jump at the
    # switch (the expansion's error there is O(r^2) in value, O(r) in gradient), and the
    # gradient at r = 0 is finite and between its neighbours'.
    b, bs = rand_belief(5), rand_belief(5, seed=3)

    def at(r):
        n = Normalization(0.3, r, learnable=True).double()
        out = n(b, bs)
        (out * torch.arange(5, dtype=D)).sum().backward()
        return out.detach(), n.r.grad.item()

    for edge in (1e-3, -1e-3):
        (v0, g0), (v1, g1) = at(edge * (1 - 1e-6)), at(edge * (1 + 1e-6))
        assert torch.allclose(v0, v1, atol=1e-6) and abs(g0 - g1) < 1e-3 * abs(g0)
    lo, mid, hi = at(-5e-4)[1], at(0.0)[1], at(5e-4)[1]
    assert min(lo, hi) <= mid <= max(lo, hi)


def test_zero_entries_give_finite_gradients():
    # Filter beliefs have exact zeros outside the observation window.
    b = torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=D, requires_grad=True)
    bs = torch.tensor([0.25, 0.25, 0.4, 0.1], dtype=D)
    for r in (1.0, 0.0, -1.0, 1e-4):
        m = JeffreyNormalization(0.4, r, 0.05, learnable=True, temperature=0.1).double()
        (m(b, bs) * torch.arange(4, dtype=D)).sum().backward()
        assert torch.isfinite(b.grad).all()
        assert all(torch.isfinite(p.grad).all() for p in m.parameters())
        b.grad = None


class TestRelaxedJeffrey:
    def test_zero_temperature_is_algorithm_1(self):
        b, bs = rand_belief(3, 7), rand_belief(7, seed=2)
        hard = jeffrey(b, bs, 0.5, 1.0, 0.1)
        assert torch.equal(JeffreyRevision(0.5, 1.0, 0.1, temperature=0.0).double()(b, bs), hard)

    def test_small_temperature_tends_to_hard(self):
        b, bs = rand_belief(3, 7), rand_belief(7, seed=2)
        hard = jeffrey(b, bs, 0.5, 1.0, 0.1)
        errs = [(jeffrey_relaxed(b, bs, 0.5, 1.0, 0.1, t) - hard).abs().max().item() for t in (0.1, 0.01, 1e-3)]
        assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-6

    def test_certain_entry_and_sums(self):
        b, bs = torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.tensor([0.5, 0.25, 0.25], dtype=D)
        assert torch.allclose(jeffrey_relaxed(b, bs, 0.5, 1.0, 0.1, 1e-4), torch.tensor([0.25, 0.125, 0.625], dtype=D))
        out = jeffrey_relaxed(rand_belief(10, 5), rand_belief(5, seed=4), 0.3, -1.0, 0.05, 0.2)
        assert torch.allclose(out.sum(-1), torch.ones(10, dtype=D)) and (out >= 0).all()

    def test_threshold_and_temperature_get_gradients(self):
        j = JeffreyRevision(0.5, 1.0, 0.2, learnable=True, temperature=0.1).double()
        (j(rand_belief(4, 6), rand_belief(6, seed=1)) * torch.arange(6, dtype=D)).sum().backward()
        assert j.threshold.grad.abs() > 0 and j.log_temperature.grad.abs() > 0


class TestKnowledge:
    def test_learnable_matches_fixed_and_gradcheck(self, fetch_map):
        fixed, learn = Knowledge.from_model(fetch_map.model()), Knowledge.from_model(fetch_map.model(), learnable=True)
        for a in ("x", "y", "l"):
            assert torch.allclose(fixed.bias(a), learn.bias(a).detach(), atol=1e-10)
        assert {n for n, _ in learn.named_parameters()} == {f"logit_{n}" for n, _ in fixed.named_buffers()}

        g = torch.Generator().manual_seed(0)
        logits = [torch.randn(3, 4, generator=g, dtype=D, requires_grad=True),
                  torch.randn(4, 3, generator=g, dtype=D, requires_grad=True)]
        assert gradcheck(lambda A, B: bias_belief(A.softmax(-1), B.softmax(-1)), logits)

    def test_implicit_gradient_equals_long_power_iteration(self, fetch_map):
        k = Knowledge.from_model(fetch_map.model(), learnable=True).double()
        w = {a: torch.arange(M, dtype=D).sin() for a, M in zip("xyl", (13, 13, 4))}
        sum((k.bias(a) * w[a]).sum() for a in "xyl").backward()
        implicit = {n: p.grad.clone() for n, p in k.named_parameters()}
        k.zero_grad()
        total = 0
        for a in "xyl":
            others = [o for o in "xyl" if o != a]
            C = sum(k.conditional(a, o) @ k.conditional(o, a) for o in others) / 2
            b = torch.full((C.shape[0],), 1.0 / C.shape[0], dtype=D)
            for _ in range(2000):  # autograd through the iteration: the slow reference
                b = b @ C
            total = total + (b / b.sum() * w[a]).sum()
        total.backward()
        for n, p in k.named_parameters():
            assert torch.allclose(implicit[n], p.grad, atol=1e-9), n


def test_gradcheck_filter_steps():
    m = FetchMap(**SMALL)
    f = FactoredFilter.from_model(m.model(), learnable_transitions=True)
    B = 3
    g = torch.Generator().manual_seed(0)
    obs = torch.stack([torch.randint(M, (B,), generator=g) for M in m.sizes], -1)
    a, c = torch.tensor([2, 2, 0]), torch.tensor([0 * 2 + 0, 3 * 2 + 1, 1 * 2 + 0])  # heading * 2 + holding
    belief = f.stack({k: rand_belief(B, M, seed=i) for i, (k, M) in enumerate(zip("xyl", m.sizes))})
    logits = f.T_logits.detach().clone().requires_grad_()

    def step(b, T_logits):
        # forward() runs the stacked step of a learnable-transition filter
        return functional_call(f, {"T_logits": T_logits}, (b, obs, a, c))

    # fast_mode: random projections instead of one column per logit (thousands of them)
    assert gradcheck(step, (belief.requires_grad_(), logits), fast_mode=True)
    ex = ExactFilter(m.model())
    jb = rand_belief(B, ex.size, seed=5).requires_grad_()
    assert gradcheck(lambda b: ex(b, obs, a, c), (jb,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_dims_and_dtypes(dtype):
    b, bs = rand_belief(2, 3, 4, 6, dtype=dtype), rand_belief(6, seed=1, dtype=dtype)
    for make in REVISIONS:
        mod = make()
        out = mod(b, bs)
        assert out.shape == b.shape and out.dtype == dtype
        flat = torch.stack([mod(row, bs) for row in b.reshape(-1, 6)])
        assert torch.allclose(out.reshape(-1, 6), flat, atol=1e-6)
    m = FetchMap(**SMALL)
    f = FactoredFilter.from_model(m.model())
    shape = (2, 3)
    belief = f.stack({k: rand_belief(*shape, M, dtype=dtype) for k, M in zip("xyl", m.sizes)})
    obs = torch.zeros(*shape, 3, dtype=torch.long)
    z = torch.zeros(shape, dtype=torch.long)
    out = f.step(belief, z + 2, obs, z)
    assert out.shape == belief.shape and out.dtype == dtype


@pytest.mark.cuda
def test_cuda_matches_cpu():
    b, bs = rand_belief(8, 6, dtype=torch.float32), rand_belief(6, seed=1, dtype=torch.float32)
    for make in REVISIONS:
        mod = make()
        cpu = mod(b, bs)
        gpu = mod.cuda()(b.cuda(), bs.cuda())
        assert gpu.device.type == "cuda" and torch.allclose(gpu.cpu(), cpu, atol=1e-5)
    k = Knowledge.from_model(FetchMap(**SMALL).model(), learnable=True).cuda()
    assert k.bias("x").device.type == "cuda"


def test_tensordict_modules():
    rev = JeffreyNormalization(0.5, 1.0, 0.1)
    mod = RevisionModule(rev, in_keys=["belief_x", "bias_x"], out_keys=["revised_x"])
    b, bs = rand_belief(5, 4, dtype=torch.float32), rand_belief(4, seed=1, dtype=torch.float32)
    td = TensorDict({"belief_x": b, "bias_x": bs.expand(5, 4)}, [5])
    assert torch.equal(mod(td)["revised_x"], rev(b, bs))
    m = FetchMap(**SMALL)
    bf = FactoredFilter.from_model(m.model()).filters["x"]
    fm = FilterModule(bf, in_keys=["belief_x", "obs_x", "action", "context"], out_keys=["belief_x"])
    z = torch.zeros(5, dtype=torch.long)
    td = TensorDict({"belief_x": rand_belief(5, 4, dtype=torch.float32), "obs_x": z, "action": z + 2,
                     "context": z}, [5])
    expect = bf(td["belief_x"], z, z + 2, z)
    assert torch.equal(fm(td)["belief_x"], expect)
    with pytest.raises(ValueError, match="in_keys"):
        RevisionModule(rev, in_keys=["a"], out_keys=["b"])


def test_transform_with_learnable_knowledge(fetch_map):
    from dbelief.rl.builders import make_belief_transform

    from conftest import make_cfg

    u = make_belief_transform(make_cfg("method=proposed"), fetch_map, learn_revision=True,
                              learn_knowledge=True).update
    assert u.learnable_knowledge
    obs = torch.tensor([[7, 3, 3], [2, 10, 2]])
    z = torch.zeros(2, dtype=torch.long)
    state = u.reset(obs)
    out = u.step(state, z + 2, obs, z)
    (out[..., 0, :] * torch.arange(13.0)).sum().backward()
    logits = u.knowledge.logit_P_y_given_x
    assert logits.grad is not None and logits.grad.abs().sum() > 0  # through the bias (Eq. 6)
    assert u.revision.beta_logit.grad is not None
    with torch.no_grad():
        before = u.current_bias().clone()
        logits[6].add_(torch.linspace(-1, 1, 13))  # an in-place update, like an optimizer step
        assert not torch.allclose(u.current_bias(), before)  # read from the parameters, no cache
