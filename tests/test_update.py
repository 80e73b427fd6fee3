"""BeliefUpdate (paper Algorithm 2, lines 5-8): plain tensors, any filter, batched, differentiable,
the same recursion online (the transform's step) and offline (its forward over a time dim)."""


import pytest
import torch

from dbelief import BeliefUpdate, ExactFilter, FactoredFilter, JeffreyNormalization, Knowledge, make_env
from dbelief.core.filter import FactoredBeliefFilter
from dbelief.core.revision import NoRevision
from dbelief.domains.fetch import FetchMap
from dbelief.rl.transforms import INIT_KEY, belief_key

from conftest import make_cfg

SMALL = dict(map=["11#22", "11c22", "hhhhh", "hhhhh"], areas="1c2h", hall="h", target=[0, 0], object=[0, 4])
BELIEFS = [belief_key(a) for a in "xyl"]


def test_reset_and_step_by_hand():
    """b^0 = revise(filter.init(o^0, b_init), b*), b^1 = revise(filter.step(b^0, ...), b*)."""
    m = FetchMap(**SMALL)
    model = m.model()
    f, rev, kn = FactoredFilter.from_model(model), JeffreyNormalization(0.5, 1.0, 0.1), Knowledge.from_model(model)
    u = BeliefUpdate(f, rev, bias=kn)
    bias = f.stack(kn.biases()).float()
    obs = torch.tensor([[1, 2, 3], [0, 4, 0]])
    b0 = u.reset(obs)
    assert torch.equal(b0, rev(f.init(obs, f.uniform_prior(torch.float32)), bias))
    a, c = torch.tensor([2, 0]), torch.tensor([1 * 2 + 0, 2 * 2 + 1])  # context heading * 2 + holding
    b1 = u.step(b0, a, obs, c)
    assert torch.equal(b1, rev(f.step(b0, a, obs, c), bias))
    assert torch.equal(u(b0, a, obs, c), b1)  # forward is step
    # init="bias": the first observation updates b* (model §6)
    ub = BeliefUpdate(f, bias=kn, init="bias")
    expect = bias * f.likelihood(obs, torch.float32)
    assert torch.allclose(ub.reset(obs), expect / expect.sum(-1, keepdim=True))


def test_batched_over_leading_dims_and_differentiable():
    m = FetchMap(**SMALL)
    rev = JeffreyNormalization(0.4, 0.5, 0.1, temperature=0.05, learnable=True)
    u = BeliefUpdate(FactoredFilter.from_model(m.model()), rev, bias=Knowledge.from_model(m.model(), learnable=True),
                     dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    obs = torch.stack([torch.randint(M, (2, 3), generator=g) for M in m.sizes], -1)  # (2, 3, n_attr)
    a, d = torch.randint(4, (2, 3), generator=g), torch.randint(4, (2, 3), generator=g)
    c = d * 2  # not holding
    b = u.step(u.reset(obs), a, obs, c)
    assert b.shape == (2, 3, 3, max(m.sizes)) and b.dtype == torch.float64
    flat = u.step(u.reset(obs.reshape(6, 3)), a.reshape(6), obs.reshape(6, 3), c.reshape(6))
    assert torch.allclose(b.reshape(6, *b.shape[2:]), flat, atol=1e-12)
    (b[..., 0, :] * torch.arange(float(b.shape[-1]), dtype=torch.float64)).sum().backward()
    for p in (rev.beta_logit, rev.r, rev.threshold, u.knowledge.logit_P_y_given_x):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_scan_is_the_step_recursion_with_resets():
    m = FetchMap(**SMALL)
    u = BeliefUpdate(FactoredFilter.from_model(m.model()), JeffreyNormalization(0.5, 1.0, 0.1),
                     bias=Knowledge.from_model(m.model()))
    g = torch.Generator().manual_seed(1)
    B, T = 3, 6
    obs = torch.stack([torch.randint(M, (B, T), generator=g) for M in m.sizes], -1)
    a, d = torch.randint(4, (B, T), generator=g), torch.randint(4, (B, T), generator=g)
    h = torch.randint(2, (B, T), generator=g)
    c = d * 2 + h
    first = torch.zeros(B, T, dtype=torch.bool)
    first[1, 3] = True
    states = u.scan(obs, a, c, first)
    assert states.shape == (B, T, 3, max(m.sizes))
    b = u.reset(obs[:, 0])
    assert torch.equal(states[:, 0], b)
    for t in range(1, T):
        b = u.step(b, a[:, t], obs[:, t], c[:, t])
        b[1] = u.reset(obs[1:2, t])[0] if first[1, t] else b[1]
        assert torch.equal(states[:, t], b), t
    # continuing from a state is the same as one scan
    cont = u.scan(obs[:, 4:], a[:, 4:], c[:, 4:], first[:, 4:], state=states[:, 3])
    assert torch.equal(cont, states[:, 4:])


@pytest.mark.parametrize("method", ["method=proposed", "filter=exact", "filter=projected"])
def test_transform_forward_over_time_is_the_online_recursion(method):
    """A rollout's beliefs, recomputed offline by the transform's forward over the time dim
    (episode starts marked by is_init), are the ones the env wrote online (to 1e-6: offline the
    steps run on other batch shapes, which a matrix kernel may round differently)."""
    over = [method] if method.startswith("method") else [method, "method=normal"]
    env = make_env(make_cfg(*over, "env.start=[6,0,3]", "env.max_steps=5"), 4)
    td = env.rollout(12, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert done.any()
    td[INIT_KEY] = torch.cat([torch.ones(4, 1, dtype=torch.bool), done[:, :-1]], 1)
    online = {k: td[k].clone() for k in BELIEFS}
    offline = env.transform(td.exclude(*BELIEFS))
    for k in BELIEFS:
        torch.testing.assert_close(offline[k], online[k], rtol=0, atol=1e-6)


def test_any_filter_with_the_interface_plugs_in():
    """A filter is anything with the hooks of dbelief.core.filter: here one that forgets
    (uniform prediction) on a 2-value attribute."""

    class Forgetful(FactoredBeliefFilter):
        attributes = ("x",)

        def sizes(self):
            return {"x": 2}

        def init(self, obs, prior, context=None):
            lik = torch.tensor([[0.9, 0.1], [0.1, 0.9]], dtype=prior.dtype)[obs]
            post = lik * prior
            return post / post.sum(-1, keepdim=True)

        def step(self, state, action, obs, context):
            return self.init(obs, torch.full_like(state, 0.5))

    u = BeliefUpdate(Forgetful(), JeffreyNormalization(0.5, 1.0, 0.1), bias={"x": torch.tensor([0.75, 0.25])})
    b = u.reset(torch.tensor([[1]]))
    assert torch.allclose(u.filter.init(torch.tensor([[1]]), u.prior()), torch.tensor([[[0.1, 0.9]]]))
    # Jeffrey: |b* - b| = 0.65 at index 0 -> (0.425, 0.575); normalized with b*: (0.5875, 0.4125)
    assert torch.allclose(b, torch.tensor([[[0.5875, 0.4125]]]), atol=1e-6)
    z = torch.zeros(1, dtype=torch.long)
    assert torch.allclose(u.step(b, z, torch.tensor([[1]]), z), b, atol=1e-6)


def test_exact_filter_and_bad_arguments():
    m = FetchMap(**SMALL)
    ex = ExactFilter(m.model())
    u = BeliefUpdate(ex)
    b = u.reset(torch.tensor([[0, 0, 0]]))
    assert b.shape == (1, ex.size) and set(u.marginals(b)) == {"x", "y", "l"}
    with pytest.raises(ValueError, match="takes no revision"):
        BeliefUpdate(ex, JeffreyNormalization())
    f = FactoredFilter.from_model(m.model())
    with pytest.raises(ValueError, match="needs the bias"):
        BeliefUpdate(f, JeffreyNormalization())
    with pytest.raises(ValueError, match="init='bias' needs"):
        BeliefUpdate(f, NoRevision(), init="bias")
    with pytest.raises(ValueError, match="init must be"):
        BeliefUpdate(f, init="prior")
    with pytest.raises(ValueError, match="bias of 'x' has shape"):
        BeliefUpdate(f, JeffreyNormalization(), bias={"x": torch.ones(3) / 3, "y": torch.ones(5) / 5,
                                                      "l": torch.ones(4) / 4})
