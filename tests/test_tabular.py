"""Tabular Q-learning on quantized beliefs (model §7)."""

import pytest
import torch
from tensordict import TensorDict

from dbelief.rl.learners.base import EpsilonSchedule, greedy
from dbelief.rl.learners.tabular import TabularQLearner

SIZES = {"x": 3, "y": 2, "l": 2}


def state(bx, by, bl, heading, holding):
    B = len(heading)
    return TensorDict({
        "belief_x": torch.tensor(bx), "belief_y": torch.tensor(by), "belief_l": torch.tensor(bl),
        "heading": torch.tensor(heading), "holding": torch.tensor(holding),
    }, [B])


def test_quantized_key():
    q = TabularQLearner(SIZES, total_episodes=10)
    td = state([[0.04, 0.05, 0.91]], [[0.449, 0.551]], [[1.0, 0.0]], [3], [True])
    # floor(10 b + 0.5): 0.04 -> 0, 0.05 -> 1 (rounds half up), 0.91 -> 9, 0.449 -> 4, 0.551 -> 6
    assert q.digits(td).tolist() == [[0, 1, 9, 4, 6, 10, 0, 3, 1]]
    # digits of 0.5 (levels=2): the digits are 0..2, the heading keeps its four values
    coarse = TabularQLearner(SIZES, total_episodes=10, levels=2)
    keys = [coarse.digits(state([[0.04, 0.05, 0.91]], [[0.449, 0.551]], [[1.0, 0.0]], [d], [True])).tolist()[0]
            for d in range(4)]
    assert keys == [[0, 0, 2, 1, 1, 2, 0, d, 1] for d in range(4)]


def test_other_keys():
    td = state([[0.1, 0.6, 0.3]], [[0.5, 0.5]], [[0.2, 0.8]], [2], [False])
    ml = TabularQLearner(SIZES, total_episodes=10, key="ml_cell")
    assert ml.digits(td).tolist() == [[1, 0, 2, 0]]  # argmax of b_x, of b_y (first on ties), d, h
    ts = TabularQLearner(SIZES, total_episodes=10, key="true_state")
    with pytest.raises(ValueError, match="return_state"):
        ts.digits(td)
    td["state"] = TensorDict({"x": torch.tensor([2]), "y": torch.tensor([1]), "l": torch.tensor([0])}, [1])
    assert ts.digits(td).tolist() == [[2, 1, 2, 0]]
    with pytest.raises(ValueError, match="key must be one of"):
        TabularQLearner(SIZES, total_episodes=10, key="cell")


def test_alpha_schedule_stretched_over_the_budget():
    q = TabularQLearner(SIZES, total_episodes=4000, alpha_decay_count=40)  # 40 decays in 4,000
    q.set_progress(99)
    assert q.alpha == pytest.approx(0.1)
    q.set_progress(100)
    assert q.alpha == pytest.approx(0.09)
    q.set_progress(4000)
    assert q.alpha == pytest.approx(0.1 * 0.9 ** 40)
    with pytest.raises(ValueError, match="alpha_decay_count"):
        TabularQLearner(SIZES, total_episodes=10, alpha_decay_count=0)


def test_q_update_hand_computed():
    q = TabularQLearner(SIZES, total_episodes=10, alpha=0.5, gamma=1.0)
    s = state([[1.0, 0.0, 0.0]] * 3, [[1.0, 0.0]] * 3, [[1.0, 0.0]] * 3, [0, 0, 1], [False] * 3)
    s2 = state([[0.0, 1.0, 0.0]] * 3, [[1.0, 0.0]] * 3, [[1.0, 0.0]] * 3, [0, 0, 1], [False] * 3)
    tr = s.clone()
    tr["action"] = torch.tensor([2, 2, 3])
    tr["next"] = s2.clone()
    tr["next", "reward"] = torch.tensor([[-1.0], [-3.0], [20.0]])
    tr["next", "terminated"] = torch.tensor([[False], [False], [True]])
    q.update(tr)
    rows = q.index.lookup(q.digits(s))
    # envs 0 and 1 share (s, Move): one step toward the mean target -2: 0 + 0.5 * -2 = -1
    assert q.q[rows[0], 2].item() == pytest.approx(-1.0)
    assert q.q[rows[2], 3].item() == pytest.approx(10.0)  # terminated: target = 20
    # bootstrap from a seen next state: give s2 a value, update again
    q.q[q.index.add(q.digits(s2))[0]] = torch.tensor([4.0, 0.0, 0.0, 0.0])
    tr2 = tr[:1].clone()
    q.update(tr2)
    # target = -1 + max Q(s2) = 3; Q = -1 + 0.5 * (3 - (-1)) = 1
    assert q.q[rows[0], 2].item() == pytest.approx(1.0)


def test_optimistic_initial_values():
    """q_init: an unseen (key, action) is worth q_init, to act on and to bootstrap from, and a
    first update moves it from there; rows added by growing the table start there too."""
    q = TabularQLearner(SIZES, total_episodes=10, alpha=0.5, gamma=1.0, q_init=100.0)
    s = state([[1.0, 0.0, 0.0]], [[1.0, 0.0]], [[1.0, 0.0]], [0], [False])
    s2 = state([[0.0, 1.0, 0.0]], [[1.0, 0.0]], [[1.0, 0.0]], [0], [False])
    assert q.q_values(q.rows(q.digits(s))).tolist() == [[100.0] * 4]
    tr = s.clone()
    tr["action"] = torch.tensor([2])
    tr["next"] = s2.clone()
    tr["next", "reward"] = torch.tensor([[-1.0]])
    tr["next", "terminated"] = torch.tensor([[False]])
    q.update(tr)
    row = q.index.lookup(q.digits(s))[0]
    # target = -1 + max Q(s2) = -1 + 100 (unseen); Q = 100 + 0.5 * (99 - 100) = 99.5
    assert q.q[row].tolist() == [100.0, 100.0, 99.5, 100.0]
    q._grow(5000)
    assert bool((q.q[1:] == 100.0).all()) and q.q[row, 2].item() == 99.5
    with pytest.raises(ValueError, match="q_init"):
        TabularQLearner(SIZES, total_episodes=10, q_init=float("inf"))


def test_truncated_bootstraps_terminated_does_not():
    q = TabularQLearner(SIZES, total_episodes=10, alpha=1.0, gamma=1.0)
    s = state([[1.0, 0.0, 0.0]] * 2, [[1.0, 0.0]] * 2, [[1.0, 0.0]] * 2, [0, 1], [False] * 2)
    s2 = state([[0.0, 0.0, 1.0]] * 2, [[0.0, 1.0]] * 2, [[1.0, 0.0]] * 2, [2, 2], [False] * 2)
    q.q[q.index.add(q.digits(s2))[0]] = 5.0
    tr = s.clone()
    tr["action"] = torch.tensor([0, 0])
    tr["next"] = s2.clone()
    tr["next", "reward"] = torch.tensor([[-1.0], [-1.0]])
    tr["next", "terminated"] = torch.tensor([[False], [True]])  # env 0 is (say) truncated
    q.update(tr)
    rows = q.index.lookup(q.digits(s))
    assert q.q[rows[0], 0].item() == pytest.approx(4.0)
    assert q.q[rows[1], 0].item() == pytest.approx(-1.0)


def test_schedules():
    q = TabularQLearner(SIZES, total_episodes=1000, alpha=0.1, alpha_decay=0.9, alpha_decay_every=500)
    assert q.alpha == pytest.approx(0.1) and q.eps == pytest.approx(1.0)
    q.set_progress(499)
    assert q.alpha == pytest.approx(0.1)
    q.set_progress(500)
    assert q.alpha == pytest.approx(0.09) and q.eps == pytest.approx(0.05)
    q.set_progress(1000)
    assert q.alpha == pytest.approx(0.081)
    e = EpsilonSchedule(1.0, 0.05, 0.5, 1000)
    assert e(250) == pytest.approx(0.525) and e(900) == pytest.approx(0.05)


def test_greedy_ties_random_but_max_respected():
    g = torch.Generator().manual_seed(0)
    q = torch.tensor([[0.0, 0.0, 0.0, 0.0]] * 400 + [[1.0, 3.0, 3.0, -1.0]] * 400)
    a = greedy(q, g)
    assert set(a[:400].tolist()) == {0, 1, 2, 3}
    assert set(a[400:].tolist()) == {1, 2}


def test_state_dict_round_trip():
    q = TabularQLearner(SIZES, total_episodes=10)
    s = state([[1.0, 0.0, 0.0]], [[1.0, 0.0]], [[1.0, 0.0]], [0], [False])
    q.q[q.index.add(q.digits(s))[0]] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    q2 = TabularQLearner(SIZES, total_episodes=10)
    q2.load_state_dict(q.state_dict())
    assert torch.equal(q2.q_values(q2.index.lookup(q2.digits(s))), torch.tensor([[1.0, 2.0, 3.0, 4.0]]))
    assert q2.table_size == 1 and q2.table_bytes() > 0


@pytest.mark.parametrize("kw, match", [
    ({"alpha": 0.0}, "alpha"), ({"gamma": 1.5}, "gamma"), ({"levels": 0}, "levels"),
    ({"epsilon_start": 2.0}, "epsilon_start"), ({"alpha_decay_every": 0}, "alpha_decay_every"),
])
def test_bad_learner_config(kw, match):
    with pytest.raises(ValueError, match=match):
        TabularQLearner(SIZES, total_episodes=10, **kw)
