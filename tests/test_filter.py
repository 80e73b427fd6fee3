"""The factored Bayes filter (Eq. 1 corrected, model §3)."""

import torch

from dbelief import BayesFilter, FactoredFilter


def small_filter():
    # Two values; action 0 keeps, action 1 swaps (one heading, one holding flag).
    T = torch.stack([torch.eye(2), torch.tensor([[0.0, 1.0], [1.0, 0.0]])]).reshape(2, 1, 1, 2, 2)
    T = T.expand(2, 1, 2, 2, 2)
    Z = torch.tensor([[0.8, 0.2], [0.3, 0.7]])
    return BayesFilter(T, Z)


def test_reset_uses_first_observation_without_prediction():
    f = small_filter()
    # uniform prior, o = 0: (0.8, 0.3) / 1.1
    assert torch.allclose(f.reset(torch.tensor([0])), torch.tensor([[0.8 / 1.1, 0.3 / 1.1]]))
    # bias prior (0.25, 0.75): (0.2, 0.225) / 0.425
    b = f.reset(torch.tensor([0]), torch.tensor([0.25, 0.75]))
    assert torch.allclose(b, torch.tensor([[0.2 / 0.425, 0.225 / 0.425]]))


def test_predict_then_update_hand_computed():
    f = small_filter()
    b = torch.tensor([[0.9, 0.1]])
    zero = torch.tensor([0])
    # swap -> (0.1, 0.9); observe 1 -> (0.1*0.2, 0.9*0.7) / 0.65
    out = f(b, torch.tensor([1]), torch.tensor([1]), zero, zero)
    assert torch.allclose(out, torch.tensor([[0.02 / 0.65, 0.63 / 0.65]]))


def test_ruled_out_observation_falls_back_to_likelihood():
    T = torch.eye(2).expand(1, 1, 2, 2, 2)
    Z = torch.tensor([[1.0, 0.0], [0.4, 0.6]])
    f = BayesFilter(T, Z)
    zero = torch.tensor([0])
    # belief certain of value 0, but o = 1 is impossible there: b = Z(1|.) normalized = (0, 1)
    out = f(torch.tensor([[1.0, 0.0]]), torch.tensor([1]), zero, zero, zero)
    assert torch.allclose(out, torch.tensor([[0.0, 1.0]]))


def test_batch_dims_and_dtype():
    f = small_filter()
    b = torch.full((3, 4, 2), 0.5, dtype=torch.float64)
    idx = torch.zeros(3, 4, dtype=torch.long)
    out = f(b, idx, idx, idx, idx.bool())
    assert out.shape == (3, 4, 2) and out.dtype == torch.float64


def test_stacked_step_equals_per_attribute(fetch_map):
    ff = FactoredFilter.from_map(fetch_map)
    g = torch.Generator().manual_seed(0)
    B = 50
    beliefs = {}
    for a, M in ff.sizes().items():
        b = torch.rand(B, M, generator=g, dtype=torch.float64)
        beliefs[a] = b / b.sum(-1, keepdim=True)
    obs = {a: torch.randint(M, (B,), generator=g) for a, M in ff.sizes().items()}
    act = torch.randint(4, (B,), generator=g)
    d = torch.randint(4, (B,), generator=g)
    h = torch.randint(2, (B,), generator=g).bool()
    ref = ff(beliefs, obs, act, d, h)
    stacked = ff.step(ff.stack(beliefs), act, torch.stack([obs[a] for a in ff.attributes], -1), d, h)
    for a, b in ff.unstack(stacked).items():
        assert torch.allclose(b, ref[a], atol=1e-12), a
    # padded entries stay exactly zero
    assert (stacked[:, 2, 4:] == 0).all()
