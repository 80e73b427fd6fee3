"""The self-loop backup (dbelief.rl.learners.self_loop, docs/model.md §7e): which actions are
self-loops of the belief, their Bellman value, and the DQN policy that acts on it."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.cli.train import train
from dbelief.core.model import FactoredPOMDP
from dbelief.domains.rocksample import RockSample
from dbelief.rl.learners import DQNLearner
from dbelief.rl.learners.self_loop import SelfLoopBackup
from dbelief.runtime.saved_run import SavedRun

from conftest import tiny

LOOK, WAIT, GO = range(3)


def two_room_model(wait_reward: float = 0.0, actions=("look", "wait", "go")) -> FactoredPOMDP:
    """One hidden bit ``x`` and two rooms (the context). ``look`` reads ``x`` right 9 times in
    10, ``wait`` reads nothing, ``go`` changes room; none changes ``x`` or ends the episode."""
    A = len(actions)
    next_context = torch.tensor([0, 1]).view(1, 2, 1, 1).expand(A, 2, 2, 1).clone()
    if "go" in actions:
        next_context[actions.index("go")] = torch.tensor([1, 0]).view(2, 1, 1)
    reward = torch.zeros(A, 1, 2, 1, dtype=torch.float64)
    reward[actions.index("wait")] = wait_reward
    Z = torch.tensor([[1.0, 0.0], [1.0, 0.0]]).expand(A, 1, 2, 2).clone()
    Z[actions.index("look")] = torch.tensor([[0.9, 0.1], [0.1, 0.9]])
    return FactoredPOMDP(
        attributes={"x": 2}, actions=list(actions), contexts={"room": 2},
        states=torch.tensor([[0], [1]]), successor=torch.tensor([[0], [1]]).expand(A, 1, 2, 1),
        prob=torch.ones(A, 1, 2, 1), reward=reward, next_context=next_context,
        terminated=torch.zeros(A, 1, 2, 1, dtype=torch.bool), observation={"x": Z},
        observation0={"x": torch.tensor([[1.0, 0.0], [1.0, 0.0]])},
        start=torch.tensor([[0.5, 0.0], [0.5, 0.0]]))


def td_of(belief, q, context=0):
    return TensorDict({"belief_x": torch.tensor([belief], dtype=torch.float64),
                       "context": torch.tensor([context]),
                       "action_value": torch.tensor([q], dtype=torch.float32)}, [1])


def test_an_action_that_changes_nothing_is_worth_gamma_times_the_best_other():
    """b = (0.5, 0.5): only ``wait`` is a self-loop; its value is 0 + 0.9 * max(5, 6) = 5.4 in
    place of the network's 9, so the greedy action becomes ``go``."""
    cap = SelfLoopBackup(two_room_model(), gamma=0.9)
    td = td_of([0.5, 0.5], [5.0, 9.0, 6.0])
    assert cap.self_loops(td).tolist() == [[False, True, False]]
    out = cap(td)
    assert torch.allclose(out["action_value"], torch.tensor([[5.0, 5.4, 6.0]]))
    assert out["action"].tolist() == [GO] and out["chosen_action_value"].item() == pytest.approx(6.0)


def test_reading_a_known_bit_is_a_self_loop_and_an_uncertain_one_is_not():
    """``look`` at b(x=1) = 1e-4: after a reading of 1, b(x=1) = 0.9 * 1e-4 / (0.1 * 0.9999 +
    0.9 * 1e-4) = 9.0e-4, a move below tol = 0.01: a self-loop. At b(x=1) = 0.005 the same
    reading moves it to 0.0045 / 0.104 = 0.043: not one."""
    cap = SelfLoopBackup(two_room_model(), gamma=0.9, tol=0.01)
    assert cap.self_loops(td_of([0.9999, 0.0001], [5.0, 9.0, 6.0])).tolist() == [[True, True, False]]
    assert cap.self_loops(td_of([0.995, 0.005], [5.0, 9.0, 6.0])).tolist() == [[False, True, False]]
    # Both self-loops are worth 0.9 * 6 = 5.4, look's 5 raised to it as wait's 9 is lowered.
    out = cap(td_of([1.0, 0.0], [5.0, 9.0, 6.0]))
    assert torch.allclose(out["action_value"], torch.tensor([[5.4, 5.4, 6.0]]))


def test_staying_forever_is_the_bound_where_it_pays_more_than_leaving():
    """``wait`` pays 1 a step: staying is worth 1 / (1 - 0.9) = 10 > 6, so wait is valued
    1 + 0.9 * 10 = 10 (the network said 9)."""
    cap = SelfLoopBackup(two_room_model(wait_reward=1.0), gamma=0.9)
    out = cap(td_of([0.5, 0.5], [5.0, 9.0, 6.0]))
    assert torch.allclose(out["action_value"], torch.tensor([[5.0, 10.0, 6.0]]))
    assert out["action"].tolist() == [WAIT]


def test_where_every_action_is_a_self_loop_nothing_changes():
    cap = SelfLoopBackup(two_room_model(actions=("look", "wait")), gamma=0.9)
    td = td_of([1.0, 0.0], [5.0, 9.0])
    assert cap.self_loops(td).tolist() == [[True, True]]
    assert torch.equal(cap(td)["action_value"], torch.tensor([[5.0, 9.0]]))


def test_rocksample_self_loops_follow_its_rules():
    """At the start cell (0, 3) of RS(7, 8), with every rock at 0.5: West (off the grid: stay,
    -100) and Sample (no rock there) are self-loops, the other moves and every Check are not;
    a rock known bad makes its Check one."""
    rs = RockSample.instance("7_8")
    model = rs.model()
    cap = SelfLoopBackup(model, gamma=0.95)
    names = list(model.actions)
    belief = {f"belief_{a}": torch.full((1, 2), 0.5, dtype=torch.float64) for a in model.attributes}
    c = rs.start[0] * rs.n + rs.start[1]
    td = TensorDict({**belief, "context": torch.tensor([c])}, [1])
    loops = {names[i] for i in torch.nonzero(cap.self_loops(td)[0]).flatten().tolist()}
    assert loops == {"west", "sample"}
    td["belief_r0"] = torch.tensor([[1 - 1e-4, 1e-4]], dtype=torch.float64)
    loops = {names[i] for i in torch.nonzero(cap.self_loops(td)[0]).flatten().tolist()}
    assert loops == {"west", "sample", "check_0"}
    # West: its reward, -100, plus 0.95 times the best other action (check_7's 12).
    q = torch.arange(len(names), dtype=torch.float32).unsqueeze(0)
    out = cap(td.set("action_value", q))
    assert out["action_value"][0, names.index("west")].item() == pytest.approx(-100 + 0.95 * 12)


def test_sampling_a_rock_known_bad_is_a_self_loop_worth_its_expected_reward():
    """On rock 0's cell, rock 0 good with probability 1e-5: Sample (+10 if good, -10 if bad,
    and the rock is bad after it) moves the belief by 1e-5, a self-loop, and its expected
    reward is 10 * 1e-5 - 10 * (1 - 1e-5) under the product of the marginals."""
    rs = RockSample.instance("7_8")
    model = rs.model()
    cap = SelfLoopBackup(model, gamma=0.95)
    x, y = rs.rocks[0]
    td = TensorDict({f"belief_{a}": torch.full((1, 2), 0.5, dtype=torch.float64) for a in model.attributes}, [1])
    td["belief_r0"] = torch.tensor([[1 - 1e-5, 1e-5]], dtype=torch.float64)
    td["context"] = torch.tensor([x * rs.n + y])
    loop = cap.self_loops(td)
    sample = model.actions.index("sample")
    assert loop[0, sample]
    r = cap.expected_reward(td, loop)
    assert r[0, sample].item() == pytest.approx(10 * 1e-5 - 10 * (1 - 1e-5), abs=1e-12)
    assert r[0, model.actions.index("check_0")].item() == 0.0


def test_the_dqn_policy_acts_on_the_capped_values():
    """A network that rates check_0 best: with the cap, once rock 0 is known, the greedy action
    is the next best; without it, check_0 again. The network itself is the same."""
    rs = RockSample.instance("7_8")
    model = rs.model()
    td = TensorDict({f"belief_{a}": torch.full((1, 2), 0.5) for a in model.attributes}, [1])
    td["belief_r0"] = torch.tensor([[1 - 1e-5, 1e-5]])
    td["context"] = torch.tensor([rs.start[0] * rs.n + rs.start[1]])
    acts = {}
    for on in (False, True):
        learner = DQNLearner(model=model, n_actions=model.n_actions, hidden=[8], gamma=0.95,
                             self_loop_backup=on)
        with torch.no_grad():
            last = learner.net.mlp[-1]
            last.weight.zero_()
            last.bias.copy_(torch.arange(model.n_actions, dtype=torch.float32) / 10)
            last.bias[model.actions.index("check_0")] = 5.0
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            acts[on] = model.actions[int(learner.policy(td.clone())["action"])]
    assert acts == {False: "check_0", True: "check_7"}


@pytest.mark.parametrize("kw, match", [
    ({"gamma": 1.0}, "learner.gamma in \\(0, 1\\)"),
    ({"gamma": 0.9, "tol": 0.0}, "self_loop_tol"),
    ({"gamma": 0.9, "tol": True}, "self_loop_tol"),
])
def test_bad_settings_are_one_line(kw, match):
    with pytest.raises(ValueError, match=match):
        SelfLoopBackup(two_room_model(), **kw)


def test_self_loop_backup_that_is_not_a_bool_is_one_line():
    with pytest.raises(ValueError, match="learner.self_loop_backup must be true, false or greedy, got 'maybe'"):
        DQNLearner(model=two_room_model(), n_actions=3, hidden=[8], gamma=0.9, self_loop_backup="maybe")


def test_greedy_backup_acts_where_the_policy_is_greedy_and_not_while_exploring():
    """``self_loop_backup=greedy``: the wait of the first test is backed up (go is chosen) with
    exploration off, and left as the network rates it (wait) while exploring."""
    cap = SelfLoopBackup(two_room_model(), gamma=0.9, greedy_only=True)
    chosen = {}
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        td = td_of([0.5, 0.5], [5.0, 9.0, 6.0])
        td["action"] = td["action_value"].argmax(-1)  # what QValueActor wrote
        with set_exploration_type(mode):
            out = cap(td)
        chosen[mode] = (int(out["action"]), out["action_value"][0, WAIT].item())
    assert chosen[ExplorationType.DETERMINISTIC] == (GO, pytest.approx(5.4))
    assert chosen[ExplorationType.RANDOM] == (WAIT, 9.0)


def test_greedy_backup_cannot_go_into_the_loss():
    with pytest.raises(ValueError, match="self_loop_target=true needs learner.self_loop_backup=true"):
        DQNLearner(model=two_room_model(), n_actions=3, hidden=[8], gamma=0.9,
                   self_loop_backup="greedy", self_loop_target=True)


@pytest.mark.slow   # a training run
def test_a_run_made_before_an_option_takes_it_with_a_plus(tmp_path):
    """``+key=value`` adds a key the run's config lacks (Hydra's convention); a plain
    override of such a key, or a ``+`` on a key it has, is one line saying which to write."""
    train(tiny("train.episodes=8", "eval.episodes=4", tmp_path=tmp_path))
    run = SavedRun(tmp_path, ["+learner.self_loop_backup=true", "eval.episodes=2"])
    assert run.cfg.learner.self_loop_backup is True and run.cfg.eval.episodes == 2
    with pytest.raises(ValueError, match=r"no key 'learner.self_loop_backup' \(\+learner.self_loop_backup=true adds one\)"):
        SavedRun(tmp_path, ["learner.self_loop_backup=true"])
    with pytest.raises(ValueError, match="has 'eval.episodes' already; write 'eval.episodes=2'"):
        SavedRun(tmp_path, ["+eval.episodes=2"])
    with pytest.raises(ValueError, match=r"key=value \(or \+key=value\), got \['\+\+eval.episodes=2'\]"):
        SavedRun(tmp_path, ["++eval.episodes=2"])


@pytest.mark.filterwarnings("ignore:Updated already initialized")   # SoftUpdate.init_ again
@pytest.mark.parametrize("target, expected_next", [(False, 5.0), (True, 1.2)])
def test_with_self_loop_target_the_td_target_reads_the_backed_up_values(target, expected_next):
    """A network whose outputs are its last bias: check_0 5.0, every other action a / 10. The
    next belief has rock 0 known, so check_0 is a self-loop there, worth 0.95 * 1.2 (check_7's
    1.2 is the best other). The TD target of a step East (reward 0) is 0.95 times the next
    belief's best value: 0.95 * 5.0 from the network; with the backup in the loss, check_0 is
    backed up to 1.14, below check_7's 1.2, and the target is 0.95 * 1.2."""
    rs = RockSample.instance("7_8")
    model = rs.model()
    learner = DQNLearner(model=model, n_actions=model.n_actions, hidden=[8], gamma=0.95,
                         loss_function="l2", self_loop_backup=True, self_loop_target=target)
    with torch.no_grad():
        last = learner.net.mlp[-1]
        last.weight.zero_()
        last.bias.copy_(torch.arange(model.n_actions, dtype=torch.float32) / 10)
        last.bias[model.actions.index("check_0")] = 5.0
    learner.target.init_()   # the target network: a copy of these weights
    belief = {f"belief_{a}": torch.full((1, 2), 0.5) for a in model.attributes}
    belief["belief_r0"] = torch.tensor([[1 - 1e-5, 1e-5]])
    x, y = rs.start
    batch = TensorDict({**belief, "context": torch.tensor([x * rs.n + y]),
                        "action": torch.tensor([model.actions.index("east")]),
                        "next": {**belief, "context": torch.tensor([(x + 1) * rs.n + y]),
                                 "reward": torch.zeros(1, 1), "done": torch.zeros(1, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(1, 1, dtype=torch.bool)}}, [1])
    loss = learner.loss(batch)["loss"].item()
    east = model.actions.index("east") / 10
    assert loss == pytest.approx((east - 0.95 * expected_next) ** 2, rel=1e-5)


def test_self_loop_target_without_the_backup_is_one_line():
    with pytest.raises(ValueError, match="self_loop_target=true needs learner.self_loop_backup=true"):
        DQNLearner(model=two_room_model(), n_actions=3, hidden=[8], gamma=0.9, self_loop_target=True)


def test_where_every_other_action_is_rated_below_zero_a_free_self_loop_is_taken():
    """The rule follows the values it is given: with every other action at -1, staying for
    nothing (0 for ever) beats leaving, so ``wait`` is worth 0 + 0.9 * 0 and is chosen."""
    out = SelfLoopBackup(two_room_model(), gamma=0.9)(td_of([0.5, 0.5], [-1.0, -1.0, -1.0]))
    assert torch.allclose(out["action_value"], torch.tensor([[-1.0, 0.0, -1.0]]))
    assert out["action"].tolist() == [WAIT]


def test_any_batch_shape_gives_the_flat_batchs_values():
    cap = SelfLoopBackup(two_room_model(), gamma=0.9)
    g = torch.Generator().manual_seed(0)
    b = torch.rand(6, 2, generator=g, dtype=torch.float64)
    b[:3] = torch.tensor([1.0, 0.0], dtype=torch.float64)   # known: look is a self-loop there too
    td = TensorDict({"belief_x": b / b.sum(-1, keepdim=True), "context": torch.tensor([0, 1, 0, 1, 0, 1]),
                     "action_value": torch.randn(6, 3, generator=g)}, [6])
    flat = cap(td.clone())
    grid = cap(td.clone().reshape(2, 3))
    assert grid["action_value"].shape == (2, 3, 3) and grid["action"].shape == (2, 3)
    assert torch.equal(grid["action_value"].reshape(6, 3), flat["action_value"])
    assert torch.equal(grid["action"].reshape(6), flat["action"])


def test_expected_reward_per_env_in_mixed_contexts():
    """Two envs of RS(7, 8) at once: Sample on rock 0's cell (rock 0 bad but for 1e-5: the sum
    over the rocks' states) and on the start cell (no rock: -100, read from the table)."""
    rs = RockSample.instance("7_8")
    model = rs.model()
    cap = SelfLoopBackup(model, gamma=0.95)
    td = TensorDict({f"belief_{a}": torch.full((2, 2), 0.5, dtype=torch.float64) for a in model.attributes}, [2])
    td["belief_r0"] = torch.tensor([[1 - 1e-5, 1e-5]] * 2, dtype=torch.float64)
    (x, y), (sx, sy) = rs.rocks[0], rs.start
    td["context"] = torch.tensor([x * rs.n + y, sx * rs.n + sy])
    sample = model.actions.index("sample")
    which = torch.zeros(2, model.n_actions, dtype=torch.bool)
    which[:, sample] = True
    r = cap.expected_reward(td, which)
    assert r[:, sample].tolist() == pytest.approx([10 * 1e-5 - 10 * (1 - 1e-5), -100.0], abs=1e-12)
    assert (r[:, :sample] == 0).all()   # not asked for


def test_a_checkpoint_loads_with_and_without_the_backup_in_the_loss():
    """learner.self_loop_target puts the backup inside the value network; its parameters keep
    their names, so a checkpoint written either way loads into the other, the same Q-network."""
    model = RockSample.instance("7_8").model()
    kw = dict(model=model, n_actions=model.n_actions, hidden=[8], gamma=0.95, self_loop_backup=True)
    plain, inside = DQNLearner(seed=1, **kw), DQNLearner(seed=2, self_loop_target=True, **kw)
    inside.load_state_dict(plain.state_dict())
    for a, b in zip(plain.net.state_dict().values(), inside.net.state_dict().values()):
        assert torch.equal(a, b)
    plain.load_state_dict(DQNLearner(seed=3, self_loop_target=True, **kw).state_dict())


def test_a_checkpoint_whose_parameters_have_other_names_says_so():
    model = RockSample.instance("7_8").model()
    learner = DQNLearner(model=model, n_actions=model.n_actions, hidden=[8], gamma=0.95)
    state = learner.state_dict()
    state["loss_module"] = {k.replace("module.0.module.", "module.0.module.0.module."): v
                            for k, v in state["loss_module"].items()}
    with pytest.raises(ValueError, match="parameters have other names"):
        learner.load_state_dict(state)


@pytest.mark.parametrize("domain", ["rocksample", "fetch"])
def test_looking_only_at_the_pairs_that_can_move_a_marginal_changes_nothing(domain, request):
    """The self-loops against every (attribute, action) pair's update computed outright from
    the model's tables, on beliefs drawn at random, many nearly certain: RS(7, 8) (one group of
    two-valued rocks) and the fetch task (three attributes of two shapes, eight contexts)."""
    model = (RockSample.instance("7_8").model() if domain == "rocksample"
             else request.getfixturevalue("fetch_map").model())
    A, C = model.n_actions, model.n_contexts
    cap = SelfLoopBackup(model, gamma=0.95, tol=0.01)
    g = torch.Generator().manual_seed(0)
    B = 300
    td = TensorDict({"context": torch.randint(C, (B,), generator=g)}, [B])
    for a in model.attributes:
        logits = torch.randn(B, model.sizes[a], generator=g, dtype=torch.float64)
        sharp = torch.rand(B, 1, generator=g) < 0.5
        td[f"belief_{a}"] = torch.where(sharp, 12 * logits, logits).softmax(-1)
    c = td["context"]
    stays = torch.empty(A, C, dtype=torch.bool)   # every possible outcome keeps c, ends nothing
    for act in range(A):
        p = model.prob.expand(A, C, -1, -1)[act] > 0
        ok = (model.next_context.expand(A, C, -1, -1)[act] == torch.arange(C).view(C, 1, 1)) \
            & ~model.terminated.expand(A, C, -1, -1)[act]
        stays[act] = (ok | ~p).flatten(1).all(-1)
    expected = stays[:, c].t().clone()
    T = model.factored_transition()
    for a in model.attributes:
        b = td[f"belief_{a}"]
        pred = torch.einsum("bm,abmn->ban", b, T[a][:, c])                      # (B, A, M)
        Z = model.observation[a].expand(A, C, -1, -1)[:, c].permute(1, 0, 2, 3)
        joint = pred.unsqueeze(-1) * Z
        p_obs = joint.sum(-2)
        post = joint / p_obs.unsqueeze(-2).clamp_min(1e-300)
        moved = (post - b[:, None, :, None]).abs().amax(-2).masked_fill(p_obs <= 0.01, 0.0)
        expected &= ((pred - b[:, None]).abs().amax(-1) < 0.01) & (moved.amax(-1) < 0.01)
    got = cap.self_loops(td)
    assert torch.equal(got, expected)
    assert 0 < int(got.sum()) < got.numel()   # some actions are self-loops, some not