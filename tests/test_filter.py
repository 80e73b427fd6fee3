"""The factored Bayes filter (Eq. 1 corrected, model §3)."""

import torch

from dbelief import BayesFilter, FactoredFilter


def small_filter():
    # Two values; action 0 keeps, action 1 swaps (two contexts, the same T in both).
    T = torch.stack([torch.eye(2), torch.tensor([[0.0, 1.0], [1.0, 0.0]])]).reshape(2, 1, 2, 2)
    T = T.expand(2, 2, 2, 2)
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
    out = f(b, torch.tensor([1]), torch.tensor([1]), zero)
    assert torch.allclose(out, torch.tensor([[0.02 / 0.65, 0.63 / 0.65]]))


def test_ruled_out_observation_falls_back_to_likelihood():
    T = torch.eye(2).expand(1, 1, 2, 2)
    Z = torch.tensor([[1.0, 0.0], [0.4, 0.6]])
    f = BayesFilter(T, Z)
    zero = torch.tensor([0])
    # belief certain of value 0, but o = 1 is impossible there: b = Z(1|.) normalized = (0, 1)
    out = f(torch.tensor([[1.0, 0.0]]), torch.tensor([1]), zero, zero)
    assert torch.allclose(out, torch.tensor([[0.0, 1.0]]))


def test_batch_dims_and_dtype():
    f = small_filter()
    b = torch.full((3, 4, 2), 0.5, dtype=torch.float64)
    idx = torch.zeros(3, 4, dtype=torch.long)
    out = f(b, idx, idx, idx)
    assert out.shape == (3, 4, 2) and out.dtype == torch.float64


def test_action_dependent_observation_model():
    """An observation model ``(A, C, M, O)`` is read at the step's action and context: here the
    sensor works only after action 1 (a "check"), and says nothing after action 0."""
    T = torch.eye(2).expand(2, 1, 2, 2)
    Z = torch.stack([torch.full((2, 2), 0.5), torch.tensor([[0.9, 0.1], [0.1, 0.9]])]).unsqueeze(1)
    f = BayesFilter(T, Z)
    b = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    out = f(b, torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor([0, 0]))
    assert torch.allclose(out, torch.tensor([[0.5, 0.5], [0.9, 0.1]]))


def test_stacked_step_equals_per_attribute(fetch_map):
    ff = FactoredFilter.from_model(fetch_map.model())
    g = torch.Generator().manual_seed(0)
    B = 50
    beliefs = {}
    for a, M in ff.sizes().items():
        b = torch.rand(B, M, generator=g, dtype=torch.float64)
        beliefs[a] = b / b.sum(-1, keepdim=True)
    obs = {a: torch.randint(M, (B,), generator=g) for a, M in ff.sizes().items()}
    act = torch.randint(4, (B,), generator=g)
    c = torch.randint(8, (B,), generator=g)
    stacked = ff.step(ff.stack(beliefs), act, torch.stack([obs[a] for a in ff.attributes], -1), c)
    for a, b in ff.unstack(stacked).items():
        ref = ff.filters[a](beliefs[a], obs[a], act, c)
        assert torch.allclose(b, ref, atol=1e-12), a
    # padded entries stay exactly zero
    assert (stacked[:, 2, 4:] == 0).all()


def _random_step_inputs(ff, B, g, dtype):
    state = torch.rand(B, *ff.uniform_prior(dtype).shape, generator=g, dtype=dtype) ** 3
    for k, M in enumerate(ff.sizes().values()):
        state[:, k, M:] = 0
    state = state / state.sum(-1, keepdim=True)
    act = torch.randint(4, (B,), generator=g)
    c = torch.randint(8, (B,), generator=g)
    return state, act, c


def test_prediction_fast_path_equals_the_general_path(fetch_map):
    """The eager CPU prediction multiplies only the (env, attribute) rows whose T moves; it
    equals the batched product over every row (to rounding), on the map's T and on a random
    row-stochastic T that keeps some identity rows, in float32 and float64."""
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        ff = FactoredFilter.from_model(fetch_map.model()).to(dtype)
        n = len(ff.attributes)
        K = ff.row_identity.numel() // n
        T = ff.T_stack.clone()
        for k, M in enumerate(ff.sizes().values()):
            block = torch.rand(K, M, M, generator=g, dtype=dtype) * (torch.rand(K, M, M, generator=g) < 0.7)
            block[..., 0] += 0.01
            keep = ff.row_identity[k * K:(k + 1) * K]
            T[k * K:(k + 1) * K, :M, :M] = torch.where(keep[:, None, None], T[k * K:(k + 1) * K, :M, :M],
                                                       block / block.sum(-1, keepdim=True))
        for trial in range(2):
            if trial:
                ff.set_transitions(T)
            state, act, c = _random_step_inputs(ff, 700, g, dtype)
            T_all = ff.transitions()
            ref = (state.unsqueeze(-2) @ T_all[ff.condition(act, c).unsqueeze(-1) + ff.attr_offset]).squeeze(-2)
            assert ff.row_identity.any()
            assert torch.allclose(ff.predict_all(state, act, c), ref, rtol=1e-6, atol=0)
            got = ff.predict(state, act, c)
            assert torch.allclose(got, ref, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=1e-7)


def test_bayes_update_fast_path_equals_the_general_path():
    """Without a ruled-out row the update is ``post / Σ post`` (what adding the zero fallback
    gives); a ruled-out row still gets the normalized likelihood."""
    from dbelief.core.factored import bayes_update, bayes_update_general

    g = torch.Generator().manual_seed(0)
    prior = torch.rand(500, 3, 13, generator=g) * (torch.rand(500, 3, 13, generator=g) < 0.5)
    lik = torch.rand(500, 3, 13, generator=g)
    prior[:, :, 0] += 0.1
    post = lik * prior
    assert torch.allclose(bayes_update(prior, lik), post / post.sum(-1, keepdim=True), rtol=1e-6)
    assert torch.allclose(bayes_update(prior, lik), bayes_update_general(prior, lik), rtol=1e-6)
    prior[7, 1] = 0
    assert torch.allclose(bayes_update(prior, lik), bayes_update_general(prior, lik), rtol=1e-6)
    out = bayes_update(prior, lik)
    assert torch.allclose(out[7, 1], lik[7, 1] / lik[7, 1].sum())
    assert torch.allclose(out[8:], (post / post.sum(-1, keepdim=True))[8:], rtol=1e-6)
