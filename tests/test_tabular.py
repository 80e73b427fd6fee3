"""Tabular Q-learning on quantized beliefs (model §7)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners.base import EpsilonSchedule, greedy
from dbelief.rl.learners.tabular import TabularQLearner
from dbelief.rl.rollout import Rollout

from conftest import make_cfg

SIZES = {"x": 3, "y": 2, "l": 2}
#: fetch's context attributes, in the model's order
CONTEXTS = {"heading": 4, "holding": 2}


def TabularQ(sizes=SIZES, **kw):
    """A learner on beliefs of ``sizes`` with fetch's context attributes."""
    return TabularQLearner(sizes, contexts=CONTEXTS, **kw)


def state(bx, by, bl, heading, holding):
    B = len(heading)
    return TensorDict({
        "belief_x": torch.tensor(bx), "belief_y": torch.tensor(by), "belief_l": torch.tensor(bl),
        "heading": torch.tensor(heading), "holding": torch.tensor(holding),
    }, [B])


def test_quantized_key():
    q = TabularQ(total_episodes=10)
    td = state([[0.04, 0.05, 0.91]], [[0.449, 0.551]], [[1.0, 0.0]], [3], [True])
    # floor(10 b + 0.5): 0.04 -> 0, 0.05 -> 1 (rounds half up), 0.91 -> 9, 0.449 -> 4, 0.551 -> 6
    assert q.digits(td).tolist() == [[0, 1, 9, 4, 6, 10, 0, 3, 1]]
    # digits of 0.5 (levels=2): the digits are 0..2, the heading keeps its four values
    coarse = TabularQ(total_episodes=10, levels=2)
    keys = [coarse.digits(state([[0.04, 0.05, 0.91]], [[0.449, 0.551]], [[1.0, 0.0]], [d], [True])).tolist()[0]
            for d in range(4)]
    assert keys == [[0, 0, 2, 1, 1, 2, 0, d, 1] for d in range(4)]


def test_key_reads_the_context_attributes_by_their_names():
    # a model's own context attribute ("door", 5 values: wider than levels + 1 = 3) is read by
    # its name, and keeps its five values whatever the quantization
    q = TabularQLearner({"x": 2}, contexts={"door": 5}, levels=2, total_episodes=10)
    assert q.policy.in_keys == ["belief_x", "door"]
    td = TensorDict({"belief_x": torch.tensor([[0.3, 0.7]] * 5), "door": torch.arange(5)}, [5])
    assert q.digits(td).tolist() == [[1, 1, d] for d in range(5)]
    assert q.index.base == 5
    # no context attribute (a model with one context): the digits alone
    plain = TabularQLearner({"x": 2}, levels=2, total_episodes=10)
    assert plain.digits(td).tolist() == [[1, 1]] * 5 and plain.policy.in_keys == ["belief_x"]


def test_other_keys():
    td = state([[0.1, 0.6, 0.3]], [[0.5, 0.5]], [[0.2, 0.8]], [2], [False])
    ml = TabularQ(total_episodes=10, key="ml_cell")
    assert ml.digits(td).tolist() == [[1, 0, 2, 0]]  # argmax of b_x, of b_y (first on ties), d, h
    ts = TabularQ(total_episodes=10, key="true_state")
    with pytest.raises(ValueError, match="return_state"):
        ts.digits(td)
    td["state"] = TensorDict({"x": torch.tensor([2]), "y": torch.tensor([1]), "l": torch.tensor([0])}, [1])
    assert ts.digits(td).tolist() == [[2, 1, 2, 0]]
    with pytest.raises(ValueError, match="key must be one of"):
        TabularQ(total_episodes=10, key="cell")
    # the cell keys are the fetch grid's: a model without x and y says so
    for key in ("true_state", "ml_cell"):
        with pytest.raises(ValueError, match=r"grid cell \(x, y\).*\['x', 'z'\].*key=belief"):
            TabularQLearner({"x": 12, "z": 3}, total_episodes=10, key=key)


def test_alpha_schedule_stretched_over_the_budget():
    q = TabularQ(total_episodes=4000, alpha_decay_count=40)  # 40 decays in 4,000
    q.set_progress(99)
    assert q.alpha == pytest.approx(0.1)
    q.set_progress(100)
    assert q.alpha == pytest.approx(0.09)
    q.set_progress(4000)
    assert q.alpha == pytest.approx(0.1 * 0.9 ** 40)
    with pytest.raises(ValueError, match="alpha_decay_count"):
        TabularQ(total_episodes=10, alpha_decay_count=0)


def test_q_update_hand_computed():
    q = TabularQ(total_episodes=10, alpha=0.5, gamma=1.0)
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
    q = TabularQ(total_episodes=10, alpha=0.5, gamma=1.0, q_init=100.0)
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
    # 1,056 new keys (every belief of x on a 0.1 grid with each context, twice over b_l):
    # the table grows past its first 1,024 rows, and the new rows start at q_init too
    keys = [([i / 10, j / 10, (10 - i - j) / 10], [k / 2, 1 - k / 2], d, h)
            for i in range(11) for j in range(11 - i) for k in range(2) for d in range(4) for h in (False, True)]
    n = len(keys)
    bx, bl, d, h = zip(*keys)
    big = state(list(bx), [[0.0, 1.0]] * n, list(bl), list(d), list(h))
    assert q.q.shape[0] == 1024
    assert torch.equal(q.q_values(q.rows(q.digits(big))), torch.full((n, 4), 100.0))
    tr = big.clone()
    tr["action"] = torch.zeros(n, dtype=torch.long)
    tr["next"] = big.clone()
    tr["next", "reward"] = torch.zeros(n, 1)
    tr["next", "terminated"] = torch.ones(n, 1, dtype=torch.bool)
    q.update(tr)
    assert q.table_size > 1024 and q.q.shape[0] >= q.table_size
    rows = q.index.lookup(q.digits(big))
    assert bool((q.q[rows, 1:] == 100.0).all()) and bool((q.q[q.table_size:] == 100.0).all())
    assert q.q[row, 2].item() == 99.5
    with pytest.raises(ValueError, match="q_init"):
        TabularQ(total_episodes=10, q_init=float("inf"))


def test_truncated_bootstraps_terminated_does_not():
    q = TabularQ(total_episodes=10, alpha=1.0, gamma=1.0)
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
    q = TabularQ(total_episodes=1000, alpha=0.1, alpha_decay=0.9, alpha_decay_every=500)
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
    q = TabularQ(total_episodes=10)
    s = state([[1.0, 0.0, 0.0]], [[1.0, 0.0]], [[1.0, 0.0]], [0], [False])
    q.q[q.index.add(q.digits(s))[0]] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    q2 = TabularQ(total_episodes=10)
    q2.load_state_dict(q.state_dict())
    assert torch.equal(q2.q_values(q2.index.lookup(q2.digits(s))), torch.tensor([[1.0, 2.0, 3.0, 4.0]]))
    assert q2.table_size == 1 and q2.table_bytes() > 0


@pytest.mark.parametrize("kw, match", [
    ({"alpha": 0.0}, "alpha"), ({"gamma": 1.5}, "gamma"), ({"levels": 0}, "levels"),
    ({"epsilon_start": 2.0}, "epsilon_start"), ({"alpha_decay_every": 0}, "alpha_decay_every"),
])
def test_bad_learner_config(kw, match):
    with pytest.raises(ValueError, match=match):
        TabularQ(total_episodes=10, **kw)


def test_sizes_and_contexts_come_from_the_model(fetch_map):
    model = fetch_map.model()
    q = TabularQLearner(model=model, total_episodes=10)
    assert q.attributes == ("x", "y", "l") and q.context_names == ("heading", "holding")
    assert q.policy.in_keys == ["belief_x", "belief_y", "belief_l", "heading", "holding"]
    assert (q.index.n_digits, q.index.base) == (13 + 13 + 4 + 2, 11)  # as before the model
    with pytest.raises(ValueError, match="sizes or model"):
        TabularQLearner(total_episodes=10)


@pytest.mark.slow
@pytest.mark.parametrize("key", ["belief", "true_state"])
def test_tabular_on_the_corridor_model(key):
    """The learner on a model no learner code was written for (examples/corridor_model.py,
    ``env=model``: attributes x and z, one context), built by make_env and make_learner,
    trained a few hundred steps and evaluated greedily. The true-state key needs x and y."""
    cfg = make_cfg("env=model", f"learner.key={key}")
    if key == "true_state":
        with pytest.raises(ValueError, match=r"grid cell \(x, y\)"):
            make_learner(cfg, make_env(cfg, 2, return_state=True), 100)
        return
    env = make_env(cfg, 16)
    learner = make_learner(cfg, env, total_episodes=100)
    assert learner.index.n_digits == 12 + 3 and learner.policy.in_keys == ["belief_x", "belief_z"]
    rollout, episodes = Rollout(env, learner.policy), 0
    for _ in range(200):
        transition = rollout.step()
        learner.update(transition)
        episodes += int(transition["next", "done"].sum())
        learner.set_progress(episodes)
    assert learner.updates == 200 and learner.table_size > 0 and episodes > 0
    assert bool((learner.q[: learner.table_size] != 0).any())
    metrics = evaluate(make_env(cfg, 4, seed=1), learner.policy, 8)
    assert metrics["episodes"] == 8 and metrics["mean_return"] <= 5  # at most the best, x <= 5
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = learner.policy(env.reset())
    assert td["table_key"].shape == (16, 15) and td["action"].shape == (16,)
