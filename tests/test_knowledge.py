"""Knowledge matrices and the bias belief (Eqs. 5-6, model §4)."""

import pytest
import torch

from dbelief import Knowledge, bias_belief
from dbelief.core.knowledge import check_conditional


def test_single_pair_hand_computed():
    # joint [[1, 1], [0, 1]]: C = P_yx P_xy = [[0.75, 0.25], [0.5, 0.5]] -> b* = (2/3, 1/3)
    P_yx = torch.tensor([[0.5, 0.5], [0.0, 1.0]])
    P_xy = torch.tensor([[1.0, 0.0], [0.5, 0.5]])
    assert torch.allclose(bias_belief(P_yx, P_xy), torch.tensor([2 / 3, 1 / 3]), atol=1e-6)


def test_averaged_chain_not_averaged_fixed_points():
    # Pair A alone is reducible (identity chain: every vector is a fixed point); pair B mixes.
    eye = torch.eye(2)
    mix_yx = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    mix_xy = torch.tensor([[0.9, 0.1], [0.9, 0.1]])
    b = bias_belief([eye, mix_yx], [eye, mix_xy])
    C = 0.5 * (eye @ eye) + 0.5 * (mix_yx @ mix_xy)
    assert torch.allclose(b, b @ C, atol=1e-6)
    assert torch.allclose(b, torch.tensor([0.9, 0.1]), atol=1e-5)


def test_default_map_bias_is_free_cell_marginal(fetch_map):
    kn = Knowledge.from_model(fetch_map.model())
    for a in ("x", "y", "l"):
        b = kn.bias(a)
        assert torch.allclose(b, fetch_map.marginal(a), atol=1e-6), a
        others = [o for o in ("x", "y", "l") if o != a]
        C = sum(kn.conditional(a, o) @ kn.conditional(o, a) for o in others) / 2
        assert (b - b @ C).abs().max() < 1e-6
    free_in_row = torch.tensor([11, 11, 13, 11, 11, 1, 13, 13, 13, 13, 13, 13, 13], dtype=torch.float64)
    assert torch.allclose(kn.bias("x"), free_in_row / 149, atol=1e-6)
    assert torch.allclose(kn.bias("l"), torch.tensor([25, 8, 25, 91], dtype=torch.float64) / 149, atol=1e-6)


def test_map_knowledge_rows(fetch_map):
    P_l_given_x = fetch_map.conditional("x", "l")
    # row 5 is the corridor's single cell (5, 6); rows 6.. are all hall
    assert torch.equal(P_l_given_x[5], torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    assert torch.equal(P_l_given_x[8], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    # row 0: 5 room1, 1 corridor, 5 room2 cells out of 11
    assert torch.allclose(P_l_given_x[0], torch.tensor([5, 1, 5, 0], dtype=torch.float64) / 11)


def test_unseen_conditioning_value_is_uniform():
    from dbelief.domains.fetch import FetchMap

    # area '2' only in an unusual place; area index for 'c' never occurs
    m = FetchMap(map=["1#2", "hhh"], areas="1c2h", hall="h", target=[0, 0], object=[0, 2])
    P = m.conditional("l", "x")
    assert torch.allclose(P[1], torch.full((2,), 0.5, dtype=torch.float64))


@pytest.mark.parametrize(
    "matrix, match",
    [
        ([[0.5, -0.5], [0.5, 0.5]], "negative entry"),
        ([[0.5, 0.4], [0.5, 0.5]], "row 0 sums to 0.9"),
        ([[float("nan"), 1.0]], "non-finite"),
        ([0.5, 0.5], "2-D"),
    ],
)
def test_bad_matrices(matrix, match):
    with pytest.raises(ValueError, match=match):
        check_conditional(torch.tensor(matrix))
    if torch.tensor(matrix).ndim == 2:
        with pytest.raises(ValueError, match=match):
            bias_belief(torch.tensor(matrix), torch.tensor(matrix).t().contiguous())


def test_mismatched_shapes():
    with pytest.raises(ValueError, match="expected"):
        bias_belief(torch.full((2, 3), 1 / 3), torch.full((2, 3), 1 / 3))
    with pytest.raises(ValueError, match="same number of pairs"):
        bias_belief([torch.eye(2), torch.eye(2)], [torch.eye(2)])


def test_knowledge_module_buffers(fetch_map):
    kn = Knowledge.from_model(fetch_map.model())
    names = {k for k, _ in kn.named_buffers()}
    assert "P_y_given_x" in names and "P_x_given_l" in names and len(names) == 6
    with pytest.raises(ValueError, match="lacks"):
        Knowledge({("x", "y"): torch.eye(2)}, ("x", "y"))
