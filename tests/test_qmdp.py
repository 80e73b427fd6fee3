"""Value iteration on the fetch MDP and the QMDP planner on any model."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from dbelief.cli.train import train
from dbelief.core.planning import value_iteration as model_value_iteration
from dbelief.domains.fetch import FetchEnv
from dbelief.domains.fetch.planning import shortest_path_lengths, value_iteration
from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners import QMDPPlanner

from conftest import make_cfg, tiny

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples.corridor_model import corridor  # noqa: E402

SIZES = {"x": 13, "y": 13, "l": 4}
HORIZON = 200


def planner_of(fetch_map, **kw):
    return QMDPPlanner(fetch_map.model(), horizon=HORIZON, **kw)


def fetch_td(bx, by, heading, holding, bl=None):
    """A tensordict of beliefs and the fetch context ``heading * 2 + holding``."""
    B = bx.shape[0]
    heading, holding = torch.as_tensor(heading), torch.as_tensor(holding)
    bl = torch.full((B, 4), 0.25) if bl is None else bl
    return TensorDict({"belief_x": bx, "belief_y": by, "belief_l": bl,
                       "context": heading * 2 + holding.long()}, [B])


def test_values_are_shortest_paths(fetch_map):
    # Undiscounted and deterministic: V = 120 + (steps with reward -1 replaced) - path length,
    # i.e. 122 - d before the grab (the grab and goal steps are not -1) and 101 - d after it.
    v = value_iteration(fetch_map, 200).max(-1).values
    d = shortest_path_lengths(fetch_map)
    free = fetch_map.tensors()["free"][..., None, None].expand_as(d)
    expected = torch.stack([122 - d[..., 0], 101 - d[..., 1]], -1)
    assert torch.isfinite(d[free]).all()
    assert torch.equal(v[free], expected[free])


def test_move_success_and_collision_rule(fetch_map):
    # Holding, just south of the target, facing North: V = 0.5 * 100 + 0.5 * (-1 + V) -> 99.
    slippery = dataclasses.replace(fetch_map, move_success=0.5)
    q = value_iteration(slippery, 200)
    assert q[1, 0, 0, 1, 2].item() == pytest.approx(99.0)
    # A collision ends the episode by default: Move into the west wall from (6, 0) is -10 ...
    q = value_iteration(fetch_map, 200)
    assert q[6, 0, 3, 0, 2].item() == -10.0
    # ... and otherwise costs -10 and the episode goes on from the same state.
    q = value_iteration(fetch_map, 200, collision_ends_episode=False)
    v = q.max(-1).values
    assert q[6, 0, 3, 0, 2].item() == pytest.approx(-10.0 + v[6, 0, 3, 0].item())
    with pytest.raises(ValueError, match="horizon"):
        value_iteration(fetch_map, 0)


@pytest.mark.parametrize("move_success", [1.0, 0.7])
def test_fetch_q_and_actions_are_the_fetch_planners(fetch_map, move_success):
    """On the fetch model the planner's Q is the fetch MDP's value iteration, and its belief
    average of the x and y beliefs on the free cells is the one the fetch planner took before
    the model (issue 19): the same values within 1e-9, the same best actions."""
    fmap = dataclasses.replace(fetch_map, move_success=move_success)
    planner = planner_of(fmap, attributes=["x", "y"])
    free = fmap.tensors()["free"]
    old = value_iteration(fmap, HORIZON)                          # (H, W, d, h, a)
    cells = old[free]                                             # (N, d, h, a), free-cell order
    torch.testing.assert_close(planner.q, cells.reshape(-1, 8, 4).permute(2, 1, 0),
                               rtol=0, atol=1e-9)
    g = torch.Generator().manual_seed(0)
    B = 500
    bx = torch.rand(B, 13, generator=g).pow(4).softmax(-1)
    by = torch.rand(B, 13, generator=g).pow(4).softmax(-1)
    bx[:100] = torch.nn.functional.one_hot(torch.randint(13, (100,), generator=g), 13).float()
    heading, holding = torch.randint(4, (B,), generator=g), torch.rand(B, generator=g) < 0.5
    td = fetch_td(bx, by, heading, holding)
    # the fetch planner's rule: b_x ⊗ b_y on the free cells, renormalized (uniform where 0)
    b = bx.double().unsqueeze(-1) * by.double().unsqueeze(-2) * free
    total = b.sum((-1, -2), keepdim=True)
    b = torch.where(total > 0, b / total.clamp_min(1e-300), free / free.sum())
    q_old = (b.flatten(-2) @ old.reshape(169, 32)).view(B, 4, 2, 4)[torch.arange(B), heading, holding.long()]
    q_new = planner.q_values(td)
    torch.testing.assert_close(q_new, q_old, rtol=0, atol=1e-9)
    best_old = q_old >= q_old.amax(-1, keepdim=True) - 1e-9
    best_new = q_new >= q_new.amax(-1, keepdim=True) - 1e-9
    assert torch.equal(best_old, best_new)
    action = planner.policy(td.clone())["action"]
    assert best_old[torch.arange(B), action].all()


def test_model_value_iteration_is_the_fetch_one(fetch_map):
    q = model_value_iteration(fetch_map.model(), HORIZON)
    old = value_iteration(fetch_map, HORIZON)[fetch_map.tensors()["free"]]
    assert torch.equal(q, old.reshape(-1, 8, 4).permute(2, 1, 0))


def test_one_hot_belief_follows_a_shortest_path(env_kwargs, fetch_map):
    env = FetchEnv(**{**env_kwargs, "start": [6, 6, 0]}, batch_size=[1], return_state=True, seed=0)
    planner = planner_of(fetch_map, seed=0)
    td = env.reset()
    total, steps = 0.0, 0
    while True:
        s = td.get("state")
        for a, M in SIZES.items():
            td.set(f"belief_{a}", torch.nn.functional.one_hot(s.get(a), M).float())
        td = planner.policy(td)
        td = env.step(td).get("next")
        total += td.get("reward").item()
        steps += 1
        if td.get("done").item():
            break
    assert td.get("success").item()
    assert (steps, total) == (33, 89.0)


def test_state_belief_is_the_product_of_the_marginals_on_the_hidden_states(fetch_map):
    model = fetch_map.model()
    planner = planner_of(fetch_map)
    g = torch.Generator().manual_seed(3)
    bx, by, bl = (torch.rand(4, M, generator=g).softmax(-1) for M in (13, 13, 4))
    b = planner.state_belief(fetch_td(bx, by, [0] * 4, [False] * 4, bl=bl))
    x, y, l = model.states.unbind(-1)
    expected = bx.double()[:, x] * by.double()[:, y] * bl.double()[:, l]
    torch.testing.assert_close(b, expected / expected.sum(-1, keepdim=True))
    # x and y alone: row 5, (5, 5) is a wall and (5, 6) free; all mass on a wall: uniform
    xy = planner_of(fetch_map, attributes=["x", "y"])
    bx, by = torch.zeros(2, 13), torch.zeros(2, 13)
    bx[0, 5], by[0, 5], by[0, 6] = 1.0, 0.5, 0.5
    bx[1, 5], by[1, 0] = 1.0, 1.0
    b = xy.state_belief(fetch_td(bx, by, [0, 0], [False, False]))
    cell = fetch_map.cell_index()
    assert b[0, cell[5, 6]].item() == 1.0 and b[0].sum().item() == pytest.approx(1.0)
    assert torch.allclose(b[1], torch.full((149,), 1 / 149, dtype=torch.float64))
    assert xy.policy.in_keys == ["belief_x", "belief_y", "context"]


def test_joint_belief_is_read_as_it_is(fetch_map):
    planner = planner_of(fetch_map, joint_key="belief_cell")
    assert planner.policy.in_keys == ["belief_cell", "context"]
    joint = torch.zeros(2, 149)
    cell = fetch_map.cell_index()
    joint[0, cell[6, 0]], joint[0, cell[6, 1]] = 0.6, 0.4
    joint[1, cell[1, 0]] = 1.0
    td = TensorDict({"belief_cell": joint, "context": torch.tensor([3 * 2, 0 * 2 + 1])}, [2])
    q = planner.q_values(td)
    n0, n1, n2 = cell[6, 0], cell[6, 1], cell[1, 0]
    torch.testing.assert_close(q[0], 0.6 * planner.q[:, 6, n0] + 0.4 * planner.q[:, 6, n1])
    assert torch.equal(q[1], planner.q[:, 1, n2])


def test_mls_acts_on_the_most_likely_cell(fetch_map):
    qmdp = planner_of(fetch_map, attributes=["x", "y"])
    mls = planner_of(fetch_map, attributes=["x", "y"], rule="mls")
    # 60 % on (6, 0), 40 % on (6, 1), facing West: MLS reads Q at (6, 0) alone, QMDP the
    # 60/40 mixture of the two cells' Q (Move collides from (6, 0) only).
    bx, by = torch.zeros(1, 13), torch.zeros(1, 13)
    bx[0, 6], by[0, 0], by[0, 1] = 1.0, 0.6, 0.4
    td = fetch_td(bx, by, [3], [False])
    old = value_iteration(fetch_map, HORIZON)
    assert torch.equal(mls.q_values(td)[0], old[6, 0, 3, 0])
    torch.testing.assert_close(qmdp.q_values(td)[0], 0.6 * old[6, 0, 3, 0] + 0.4 * old[6, 1, 3, 0])


def test_true_state_reads_the_hidden_state_of_the_true_attributes(fetch_map):
    planner = planner_of(fetch_map, rule="true_state")
    assert planner.policy.in_keys == [("state", "x"), ("state", "y"), ("state", "l"), "context"]
    state = TensorDict({"x": torch.tensor([6, 1]), "y": torch.tensor([0, 0]), "l": torch.tensor([3, 0])}, [2])
    td = TensorDict({"state": state, "context": torch.tensor([6, 1])}, [2])
    old = value_iteration(fetch_map, HORIZON)
    assert torch.equal(planner.q_values(td), torch.stack([old[6, 0, 3, 0], old[1, 0, 0, 1]]))
    with pytest.raises(ValueError, match="return_state"):
        planner.q_values(td.exclude("state"))
    state["l"] = torch.tensor([0, 0])  # (6, 0) is in the hall, not room 1: no such hidden state
    with pytest.raises(ValueError, match="hidden states"):
        planner.q_values(td)


def test_planner_config_errors(fetch_map):
    model = fetch_map.model()
    with pytest.raises(ValueError, match="sizes"):
        QMDPPlanner(model, {"x": 12, "y": 13, "l": 4}, horizon=HORIZON)
    with pytest.raises(ValueError, match="n_actions"):
        QMDPPlanner(model, n_actions=3, horizon=HORIZON)
    with pytest.raises(ValueError, match="horizon"):
        QMDPPlanner(model)
    with pytest.raises(ValueError, match="horizon"):
        QMDPPlanner(model, horizon=0)
    with pytest.raises(ValueError, match="attributes"):
        QMDPPlanner(model, horizon=HORIZON, attributes=["x", "z"])
    with pytest.raises(ValueError, match="model"):
        QMDPPlanner({"map": ["1#2"]}, horizon=HORIZON)
    with pytest.raises(ValueError, match="rule must be one of"):
        QMDPPlanner(model, horizon=HORIZON, rule="oracle")


def test_make_learner_gives_the_env_model_horizon_and_joint_key():
    cfg = make_cfg("learner=qmdp", "env.max_steps=50")
    env = make_env(cfg, 2)
    planner = make_learner(cfg, env, 0)
    assert planner.model is env.base_env.model and planner.horizon == 50
    assert planner.joint_key is None
    cfg = make_cfg("learner=qmdp", "filter=exact", "method=normal", "learner.horizon=7")
    planner = make_learner(cfg, make_env(cfg, 2), 0)
    assert planner.joint_key == "belief_cell" and planner.horizon == 7


@pytest.mark.parametrize("overrides", [[], ["filter=exact", "method=normal"], ["learner.rule=mls"],
                                       ["learner.rule=true_state"]])
def test_qmdp_on_the_corridor_model(overrides):
    """The planner on a model no planner code was written for (examples/corridor_model.py,
    ``env=model``): built by make_env and make_learner, evaluated greedily. Moving right is
    best whatever the belief, so every episode ends at the right end."""
    cfg = make_cfg("env=model", "learner=qmdp", *overrides)
    env = make_env(cfg, 8, return_state="learner.rule=true_state" in overrides)
    planner = make_learner(cfg, env, 0)
    assert tuple(planner.q.shape) == (2, 1, 12)
    metrics = evaluate(env, planner.policy, 16)
    assert metrics["success_rate"] == 1.0
    # from cell x of the left half (0..5) straight to the right end (11): -1 a step, +10 on
    # arrival, a return of x
    assert 0 <= metrics["mean_return"] <= 5


def test_qmdp_through_the_loop_without_training(tmp_path):
    # learner=qmdp declares train_episodes: 0, so train.episodes defaults to 0.
    metrics = train(tiny("learner=qmdp", "method=normal", "train.episodes=${learner.train_episodes}", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["learner"] == "qmdp" and record["train_episodes"] == 0
    assert record["train_updates"] == 0 and record["episodes"] == 20
    assert record == metrics
    assert (tmp_path / "checkpoint.pt").is_file()


def test_true_state_rule_is_the_fully_observable_optimum(tmp_path):
    # Acting on the true cell with the MDP's Q never crashes and always delivers the object:
    # the bound every belief-based policy is measured against (the belief is deliberately wrong).
    metrics = train(tiny("learner=qmdp", "learner.rule=true_state", "method=normal",
                         "train.episodes=${learner.train_episodes}", tmp_path=tmp_path))
    assert metrics["success_rate"] == 1.0


def test_state_dict_round_trip(fetch_map):
    a, b = planner_of(fetch_map, seed=1), planner_of(fetch_map, seed=2)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.q, b.q) and torch.equal(a.rng.get_state(), b.rng.get_state())
    other = QMDPPlanner(corridor(), horizon=10)
    with pytest.raises(ValueError, match="shape"):
        other.load_state_dict(a.state_dict())


def test_belief_average_is_each_envs_own_context(fetch_map):
    """``Σ_n b(n) Q(·, c, n)`` with each env's own context, against the sum written out."""
    planner = planner_of(fetch_map, joint_key="belief_cell")
    g = torch.Generator().manual_seed(5)
    b = torch.rand(50, 149, generator=g, dtype=torch.float64).softmax(-1)
    c = torch.randint(0, planner.n_contexts, (50,), generator=g)
    expected = (b[:, None, :] * planner.q[:, c, :].permute(1, 0, 2)).sum(-1)  # (B, A)
    torch.testing.assert_close(planner.belief_average(b, c), expected, rtol=1e-12, atol=1e-12)


def test_actions_with_the_same_q_column_tie_exactly():
    """RockSample's Checks leave the state as it is, so under the MDP's full knowledge they all
    have Q = γ V: equal belief averages, whatever the rounding of the sum, and the planner
    breaks the tie at random rather than repeating one Check."""
    from dbelief.domains.rocksample.rules import rocksample

    rs = rocksample("7_8")
    model = rs.model()
    planner = QMDPPlanner(model, horizon=200)
    checks = [i for i, name in enumerate(rs.action_names) if name.startswith("check")]
    assert len(checks) == rs.k
    g = torch.Generator().manual_seed(0)
    b = torch.rand(64, model.n_states, generator=g, dtype=torch.float64).softmax(-1)
    c = torch.randint(0, model.n_contexts, (64,), generator=g)
    q = planner.belief_average(b, c)
    assert torch.equal(q[:, checks], q[:, checks[:1]].expand(-1, rs.k))
    # Every Check reads the first Check's value; a Move or Sample reads its own (in the middle
    # of the grid, where no move leaves it, each has a column of its own).
    middle = rs.cell(3, 3)
    assert planner._same_as[:, checks].eq(checks[0]).all()
    assert planner._same_as[middle, :checks[0]].tolist() == list(range(checks[0]))
    # Under the uniform prior a Check is the best action in some cells (the rocks would be
    # known a step later); 800 envs there pick every one of the k Checks.
    uniform = torch.full((model.n_contexts, model.n_states), 1.0 / model.n_states, dtype=torch.float64)
    q = planner.belief_average(uniform, torch.arange(model.n_contexts))
    where = (q[:, checks[0]] == q.amax(-1)).nonzero().reshape(-1)
    assert where.numel() > 0
    td = TensorDict({**{f"belief_{a}": torch.full((800, 2), 0.5) for a in model.attributes},
                     "context": where[:1].expand(800)}, [800])
    assert set(planner.policy(td)["action"].tolist()) == set(checks)


def test_outer_product_belief_is_the_gathered_one_bit_for_bit():
    """RockSample's hidden states are every rock configuration, the first rock changing fastest,
    so the planner forms the product of the marginals as an outer product; it must be the
    product read state by state, to the bit."""
    from dbelief.domains.rocksample.rules import rocksample
    from dbelief.rl.transforms import belief_key

    model = rocksample("7_8").model()
    planner = QMDPPlanner(model, horizon=20)
    assert planner._outer
    g = torch.Generator().manual_seed(1)
    td = TensorDict({belief_key(a): torch.rand(40, 2, generator=g).softmax(-1) for a in model.attributes}, [40])
    td[belief_key("r3")][0] = torch.tensor([1.0, 0.0])
    outer = planner.state_belief(td)
    planner._outer = False
    assert torch.equal(outer, planner.state_belief(td))
    i = model.attributes.index("r3")
    assert bool((outer[0][model.states[:, i] == 1] == 0).all())


def test_a_map_is_not_read_as_an_outer_product(fetch_map):
    # The fetch task's hidden states are its free cells, not every (x, y, l); and a product over
    # some of RockSample's rocks is not over every hidden state.
    from dbelief.domains.rocksample.rules import rocksample

    assert not planner_of(fetch_map)._outer
    assert not QMDPPlanner(rocksample("7_8").model(), horizon=5, attributes=["r0", "r1"])._outer


def test_q_values_of_a_batch_of_any_shape(fetch_map):
    planner = planner_of(fetch_map)
    g = torch.Generator().manual_seed(2)
    bx, by, bl = (torch.rand(2, 3, M, generator=g).softmax(-1) for M in (13, 13, 4))
    td = TensorDict({"belief_x": bx, "belief_y": by, "belief_l": bl,
                     "context": torch.randint(0, 8, (2, 3), generator=g)}, [2, 3])
    flat = TensorDict({k: v.reshape(6, *v.shape[2:]) for k, v in td.items()}, [6])
    assert torch.equal(planner.q_values(td), planner.q_values(flat))
    with pytest.raises(ValueError, match="contexts"):
        planner.belief_average(torch.ones(3, 149, dtype=torch.float64), torch.zeros(2, dtype=torch.long))


def test_information_of_each_action_hand_computed():
    """``I(o_i; f_i')`` of each action (docs/model.md §7b): a Check of an uncertain rock reads it
    right with probability p, so it gives ``ln 2 − H(p, 1 − p)`` nats; a known rock, a Move and
    Sample (whose reading is ``none`` for sure) give none."""
    from dbelief.domains.rocksample.rules import rocksample

    rs = rocksample("7_8")
    model = rs.model()
    planner = QMDPPlanner(model, horizon=30, tie_break="information")
    cell = rs.cell(3, 1)  # rock 2's cell
    known = model.attributes[0]
    td = TensorDict({**{f"belief_{a}": torch.full((1, 2), 0.5, dtype=torch.float64) for a in model.attributes},
                     "context": torch.tensor([cell])}, [1])
    td[f"belief_{known}"] = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    info = planner.information(td)[0]
    for i, name in enumerate(rs.action_names):
        if name.startswith("check_") and name != "check_0":
            p = rs.accuracy[int(name[6:]), cell].item()
            want = math.log(2) + (p * math.log(p) + (1 - p) * math.log(1 - p) if p < 1 else 0.0)
            assert info[i].item() == pytest.approx(want, abs=1e-7), name  # the sensor table is float32
        else:
            assert info[i].item() == 0.0, name  # a Move, Sample, and the Check of the known rock 0
    assert rs.action_names[int(info.argmax())] == "check_2"  # from its own cell: a perfect reading


def test_information_tie_break_checks_the_rock_that_tells_most():
    """Where QMDP's Checks tie, ``tie_break="information"`` takes the most informative one in
    every env (the rock under the robot), where ``random`` spreads over all of them."""
    from dbelief.domains.rocksample import RockSample

    rs = RockSample(n=3, rocks=[[0, 0], [2, 1]], start=[1, 0])
    model = rs.model()
    td = TensorDict({**{f"belief_{a}": torch.full((200, 2), 0.5) for a in model.attributes},
                     "context": torch.full((200,), rs.cell(0, 0))}, [200])  # on rock 0
    names = lambda p: {rs.action_names[a] for a in p.policy(td.clone())["action"].tolist()}  # noqa: E731
    assert names(QMDPPlanner(model, horizon=10)) == {"check_0", "check_1"}
    informed = QMDPPlanner(model, horizon=10, tie_break="information")
    assert names(informed) == {"check_0"}
    # with the exact filter's joint it still reads every marginal for the information
    joint = QMDPPlanner(model, horizon=10, tie_break="information", joint_key="belief_cell")
    assert {f"belief_{a}" for a in model.attributes} <= set(joint.in_keys)
    with pytest.raises(ValueError, match="tie_break must be one of"):
        QMDPPlanner(model, horizon=10, tie_break="entropy")


def test_the_values_are_built_on_first_use_and_a_greedy_dqn_never_asks_for_them(fetch_map):
    """A DQN learner's demonstrator runs value iteration only when a demonstration is played:
    its greedy policy (evaluation) leaves it unbuilt; an exploring step that demonstrates
    builds it, equal to value iteration on the model."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from dbelief.rl.learners import DQNLearner

    model = fetch_map.model()
    learner = DQNLearner(model=model, hidden=[8], demo_episodes=2, horizon=50)
    g = torch.Generator().manual_seed(0)
    td = TensorDict({"belief_x": torch.rand(3, 13, generator=g).softmax(-1),
                     "belief_y": torch.rand(3, 13, generator=g).softmax(-1),
                     "belief_l": torch.rand(3, 4, generator=g).softmax(-1),
                     "context": torch.tensor([0, 3, 5])}, [3])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        learner.policy(td.clone())
    assert learner.planner._q is None
    with set_exploration_type(ExplorationType.RANDOM):
        learner.policy(td.clone())
    assert learner.planner._q is not None
    torch.testing.assert_close(learner.planner.q, model_value_iteration(model, 50), rtol=0, atol=0)
