"""DQN on the continuous belief through TorchRL: config errors, the loop, demos."""

import csv
import json
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners import DQNLearner
from dbelief.rl.learners.dqn import large_margin
from dbelief.domains.rocksample import RockSample
from dbelief.rl.rollout import Rollout
from dbelief.runtime.loop import METRIC_FIELDS
from dbelief.cli.train import train
from dbelief.runtime.checkpoint import load_checkpoint

from conftest import make_cfg, tiny

SIZES = {"x": 13, "y": 13, "l": 4}
HORIZON = 200


@pytest.fixture(scope="module")
def model(fetch_map):
    """The fetch task's model: its beliefs' sizes and its context's features."""
    return fetch_map.model()
SMALL = ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32",
         "learner.buffer_size=2000", "learner.learning_starts=64"]


def greedy_action(learner, td):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return learner.policy(td.clone())["action"]


def belief_td(B, g):
    return TensorDict({
        "belief_x": torch.rand(B, 13, generator=g).softmax(-1),
        "belief_y": torch.rand(B, 13, generator=g).softmax(-1),
        "belief_l": torch.rand(B, 4, generator=g).softmax(-1),
        "context": torch.randint(8, (B,), generator=g),
    }, [B])


@pytest.mark.parametrize("override, match", [
    ("learner.hidden=[16,0]", "hidden"),
    ("learner.hidden=[]", "hidden"),
    ("learner.lr=0", "lr"),
    ("learner.lr=-1e-3", "lr"),
    ("learner.buffer_size=16", "buffer_size"),
    ("learner.tau=0", "tau"),
    ("learner.demo_episodes=-1", "demo_episodes"),
    ("learner.n_step=0", "learner.n_step must be an integer >= 1"),
    ("learner.n_step=1.5", "learner.n_step must be an integer >= 1"),
])
def test_bad_config_fails_before_training(override, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        train(tiny(*SMALL, override, tmp_path=tmp_path))
    assert not (tmp_path / "metrics.csv").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_gpu_fails_before_training(tmp_path):
    with pytest.raises(ValueError, match="cuda"):
        train(tiny(*SMALL, "device=cuda", tmp_path=tmp_path))
    assert not (tmp_path / "metrics.csv").exists()


@pytest.mark.slow
def test_short_dqn_run_through_the_loop(tmp_path):
    metrics = train(tiny(*SMALL, "learner.demo_episodes=8", "learner.demo_margin=0.8",
                         "method=normal", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["learner"] == "dqn" and record == metrics
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert record["train_updates"] > 0 and timing["train_updates_per_s"] > 0
    assert record["final_demo_episodes_played"] == 8
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert list(rows[0])[: len(METRIC_FIELDS)] == METRIC_FIELDS
    assert {"epsilon", "loss", "buffer"} <= set(rows[0])
    assert int(rows[-1]["updates"]) == record["train_updates"]
    assert float(rows[-1]["updates_per_s"]) > 0 and float(rows[-1]["env_steps_per_s"]) > 0
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")  # torch.load(weights_only=True)
    assert ckpt["learner"]["updates"] == record["train_updates"]


def test_demonstrations_are_played_by_the_planner_and_flagged(model):
    from dbelief.rl.learners import QMDPPlanner

    learner = DQNLearner(model=model, hidden=[8], batch_size=4, learning_starts=10**6,
                         demo_episodes=3, horizon=HORIZON, epsilon_start=1.0)
    planner = QMDPPlanner(model, horizon=HORIZON)
    g = torch.Generator().manual_seed(0)
    td = belief_td(5, g)
    tr = learner.policy(td.clone())
    a = tr["action"]
    # envs 0..2 play demonstrations (the planner has no ties on random beliefs)
    assert torch.equal(a[:3], planner.policy(td.clone())["action"][:3])
    assert tr["demo_best"].sum(-1).tolist() == [1, 1, 1, 0, 0]
    assert torch.equal(tr["demo_best"][:3].float().argmax(-1), a[:3])
    nxt = belief_td(5, g)
    nxt["reward"] = torch.full((5, 1), -1.0)
    nxt["done"] = torch.tensor([[True], [False], [False], [True], [True]])
    nxt["terminated"] = nxt["done"].clone()
    tr["next"] = nxt
    learner.update(tr)
    # demonstrations are kept apart (DQfD), so the agent's own transitions never overwrite them
    assert learner.demo_buffer[:]["demo"].tolist() == [True] * 3
    assert learner.buffer[:]["demo"].tolist() == [False] * 2 and learner.stored == 5
    batch = learner._sample()
    assert batch.shape == (4,) and int(batch["demo"].sum()) == 2  # share 3/5 of 4 -> 2
    # 3 demonstrations were handed out at the start; none is left for the envs that finished
    assert learner.demo_started == 3
    assert learner.mixer.mask.tolist() == [False, True, True, False, False]
    # greedy (exploration off): the network's own action, the demonstrator left out
    assert torch.equal(greedy_action(learner, td), learner.actor(td.clone())["action"])


def test_margin_loss_hand_computed(model):
    learner = DQNLearner(model=model, hidden=[8], demo_margin=0.5)
    q = torch.tensor([[1.0, 2.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0], [9.0, 9.0, 9.0, 9.0]])
    learner.net.forward = lambda *inputs: q[: inputs[0].shape[0]]
    batch = belief_td(3, torch.Generator().manual_seed(1))
    batch["demo_best"] = torch.nn.functional.one_hot(torch.tensor([0, 0, 1]), 4).bool()
    batch["demo"] = torch.tensor([True, True, False])
    # row 0: max(1, 2.5, .5, .5) - 1 = 1.5; row 1: max(3, .5, .5, .5) - 3 = 0; mean over 3
    loss = learner.margin_loss
    assert loss(batch)["loss_margin"].item() == pytest.approx(1.5 / 3)
    assert {"demo_best", "demo", "belief_x", "context"} <= set(loss.in_keys)
    # the keys are declared, so they can be renamed (TorchRL's LossModule.set_keys)
    renamed = batch.rename_key_("demo", "expert")
    loss.set_keys(demo="expert")
    assert loss(renamed)["loss_margin"].item() == pytest.approx(1.5 / 3)
    renamed["expert"] = torch.zeros(3, dtype=torch.bool)
    assert loss(renamed)["loss_margin"].item() == 0.0


def test_margin_over_a_set_of_tied_best_actions():
    q = torch.tensor([[1.0, 2.0, 0.0, 0.0], [1.0, 2.0, 0.0, 0.0], [0.0, 1.0, 3.0, 0.0]])
    best = torch.tensor([[True, False, False, False],   # DQfD's a_E = 0
                         [True, True, False, False],    # 0 and 1 tie for the demonstrator
                         [True, True, False, False]])
    # row 0: max(1, 2.5, .5, .5) - 1 = 1.5, DQfD's form bit for bit
    # row 1: max(1, 2, .5, .5) - max(1, 2) = 0: either tied action may be the greedy one
    # row 2: max(0, 1, 3.5, .5) - max(0, 1) = 2.5: the best untied action must fall below
    torch.testing.assert_close(large_margin(q, best, 0.5), torch.tensor([1.5, 0.0, 2.5]))
    dqfd = (q[0] + torch.tensor([0.0, 0.5, 0.5, 0.5])).max() - q[0, 0]
    assert large_margin(q[:1], best[:1], 0.5)[0].item() == dqfd.item()


def test_mixer_marks_the_demonstrators_tied_checks():
    """On RockSample's uniform start belief QMDP's k Checks tie (docs/design.md), so every Check
    is a best action of each demonstrated step, and none of an env not demonstrating."""
    rs = RockSample(n=3, rocks=[[0, 0], [2, 1]], start=[1, 0])
    m = rs.model()
    td = TensorDict({**{f"belief_{a}": torch.full((3, 2), 0.5) for a in m.attributes},
                     "context": torch.full((3,), rs.cell(0, 0))}, [3])  # on rock 0
    td["action"] = torch.zeros(3, dtype=torch.long)
    checks = torch.tensor([a.startswith("check") for a in m.actions])
    for over in ("best", "shown"):
        learner = DQNLearner(model=m, sizes=m.sizes, n_actions=m.n_actions, hidden=[8],
                             demo_episodes=2, demo_margin=0.8, demo_margin_over=over, horizon=10)
        with set_exploration_type(ExplorationType.RANDOM):
            out = learner.mixer(td.clone())
        assert bool(checks[out["action"][:2]].all())
        shown = torch.nn.functional.one_hot(out["action"][:2], m.n_actions).bool()
        marked = checks.expand(2, -1) if over == "best" else shown
        assert torch.equal(out["demo_best"][:2], marked), over
        assert not out["demo_best"][2].any()
    with pytest.raises(ValueError, match="learner.demo_margin_over must be one of"):
        DQNLearner(model=m, sizes=m.sizes, n_actions=m.n_actions, hidden=[8], demo_margin_over="all")


def test_demonstrator_ties_by_information_through_the_config():
    """``learner.demo_tie_break=information`` reaches the demonstrator: on RockSample's rock 0,
    with both rocks unknown, every demonstrated step checks rock 0 (a perfect reading), where the
    random tie-break also checks rock 1."""
    cfg = make_cfg("env=rocksample", "env.instance=null", "env.n=3", "env.rocks=[[0,0],[2,1]]",
                   "env.start_cell=[0,0]", "learner=dqn", "learner.demo_tie_break=information")
    env = make_env(cfg, 64, seed=0)
    learner = make_learner(cfg, env, 10)
    assert learner.planner.tie_break == "information"
    td = env.reset()
    names = env.base_env.rules.action_names
    assert {names[a] for a in learner.planner.policy(td)["action"].tolist()} == {"check_0"}


def test_demonstrator_tie_break_is_checked_without_demonstrations(model):
    with pytest.raises(ValueError, match="learner.demo_tie_break must be one of"):
        DQNLearner(model=model, hidden=[8], demo_tie_break="informaton")


def test_raw_observation_env_gives_an_informed_demonstrator_its_belief():
    """With ``filter=none`` a ``true_state`` demonstrator that breaks its ties by information
    still reads the marginals, so the env computes the factored belief for it."""
    cfg = make_cfg("env=rocksample", "env.instance=null", "env.n=3", "env.rocks=[[0,0],[2,1]]",
                   "env.start_cell=[0,0]", "filter=none", "learner=drqn", "learner.demo_episodes=2",
                   "learner.demo_rule=true_state", "learner.demo_tie_break=information")
    env = make_env(cfg, 4, seed=0, return_state=True)
    learner = make_learner(cfg, env, 10)
    td = env.reset()
    assert set(learner.planner.in_keys) <= set(td.keys(True))
    assert learner.planner.policy(td.select(*learner.planner.in_keys))["action"].shape == (4,)


def test_checkpoint_from_before_the_best_actions_were_kept_loads(model):
    """A buffer saved without ``demo_best`` (runs before 2026-12-24) gets the shown action on its
    demonstrated rows: the margin those runs were trained with."""
    from dbelief.rl.learners.dqn import with_demo_best
    from dbelief.rl.replay import buffer_state, unpack
    learner = filled_learner(model, demo_episodes=1, demo_margin=0.8, horizon=HORIZON)
    state = learner.state_dict()
    for key in ("buffer", "demo_buffer"):
        del state[key]["transitions"]["demo_best"]
    fresh = DQNLearner(model=model, hidden=[16, 8], batch_size=32, learning_starts=10**6, seed=1,
                       demo_episodes=1, demo_margin=0.8, horizon=HORIZON)
    fresh.load_state_dict(state)
    for rb, old in ((fresh.buffer, learner.buffer), (fresh.demo_buffer, learner.demo_buffer)):
        assert torch.equal(rb[:]["demo_best"], old[:]["demo_best"])
    # a buffer that holds it, or one it cannot read, is passed on unchanged
    kept = buffer_state(learner.buffer)
    assert with_demo_best(kept, 4) is kept and with_demo_best({"x": 1}, 4) == {"x": 1}
    assert unpack(kept["transitions"]["demo_best"]).shape == (40, 4)


def test_state_dict_round_trip_and_epsilon_annealing(model):
    learner = DQNLearner(model=model, hidden=[8], total_episodes=100, epsilon_fraction=0.5,
                         epsilon_start=1.0, epsilon_end=0.1, seed=3)
    learner.set_progress(25)
    assert learner.epsilon == pytest.approx(0.55)
    learner.set_progress(80)
    assert learner.epsilon == pytest.approx(0.1)
    other = DQNLearner(model=model, hidden=[8], total_episodes=100, seed=4)
    other.load_state_dict(learner.state_dict())
    td = belief_td(6, torch.Generator().manual_seed(2))
    assert torch.equal(greedy_action(learner, td), greedy_action(other, td))
    assert other.epsilon == pytest.approx(0.1) and other.episodes == 80


@pytest.mark.cuda
def test_cuda_run_puts_env_belief_and_network_on_the_gpu(tmp_path):
    from dbelief.rl.builders import make_env, make_learner

    cfg = tiny(*SMALL, "device=cuda", tmp_path=tmp_path)
    env = make_env(cfg, 4)
    learner = make_learner(cfg, env, 10)
    td = env.reset()
    assert td["belief_x"].device.type == "cuda"
    assert next(learner.net.parameters()).device.type == "cuda"
    train(cfg)
    assert json.loads((tmp_path / "eval.json").read_text())["train_updates"] > 0


def test_outer_product_input(model):
    from dbelief.rl.learners.dqn import BeliefQNet

    net = BeliefQNet(SIZES, 4, [8], outer=True, context_features=model.context_features)
    assert net.n_in == 13 * 13 + 4 + 4 + 1
    td = belief_td(3, torch.Generator().manual_seed(5))
    q = net(*(td[k] for k in ("belief_x", "belief_y", "belief_l", "context")))
    assert q.shape == (3, 4)


def test_log_input_adds_each_belief_entrys_scaled_log():
    """log_input: the beliefs, then log(max(b, 1e-6)) / log(1e6) of each entry, in [-1, 0]."""
    from dbelief.rl.learners.dqn import BeliefQNet

    net = BeliefQNet({"r0": 2, "r1": 3}, 4, [8], log_input=True)
    assert net.n_in == 2 * (2 + 3)
    b0, b1 = torch.tensor([[1e-8, 1.0]]), torch.tensor([[0.5, 0.25, 0.25]])
    # By hand: 1e-8 is floored to 1e-6 (-1), log 1 = 0, ln 0.5 / ln 1e6 = -0.693147 / 13.815511.
    want = torch.tensor([[1e-8, 1.0, 0.5, 0.25, 0.25, -1.0, 0.0, -0.0501717, -0.1003433, -0.1003433]])
    torch.testing.assert_close(net.features(b0, b1), want, atol=1e-6, rtol=0)
    assert net(b0, b1).shape == (1, 4)


def test_log_input_comes_after_the_beliefs_and_before_the_context(model):
    """Default off, the input is the beliefs and the context's features, as before; on, the
    logs of the beliefs sit between the two, in the beliefs' dtype."""
    from dbelief.rl.learners.dqn import BeliefQNet

    td = belief_td(5, torch.Generator().manual_seed(2))
    rows = [td[k].double() for k in ("belief_x", "belief_y", "belief_l")] + [td["context"]]
    plain = BeliefQNet(SIZES, 4, [8], context_features=model.context_features)
    logs = BeliefQNet(SIZES, 4, [8], context_features=model.context_features, log_input=True)
    table = model.context_features.double()[td["context"].long()]
    assert plain.n_in == 13 + 13 + 4 + table.shape[1] and logs.n_in == plain.n_in + 30
    assert torch.equal(plain.features(*rows), torch.cat([*rows[:3], table], -1))
    got = logs.features(*rows)
    assert got.dtype == torch.float64
    assert torch.equal(got[:, :30], torch.cat(rows[:3], -1)) and torch.equal(got[:, 60:], table)
    torch.testing.assert_close(got[:, 30:60], torch.cat(rows[:3], -1).clamp_min(1e-6).log() / math.log(1e6))


def test_a_checkpoint_without_the_log_input_is_refused_by_one_with_it(model):
    learner = DQNLearner(model=model, hidden=[8])
    other = DQNLearner(model=model, hidden=[8], log_input=True)
    with pytest.raises(ValueError, match=r"log_input=False\), this learner's as \(outer_input=False, log_input=True\)"):
        other.load_state_dict(learner.state_dict())


@pytest.mark.parametrize("key", ["outer_input", "log_input"])
def test_an_input_flag_that_is_not_a_bool_is_one_line(model, key):
    with pytest.raises(ValueError, match=rf"^learner\.{key} must be true or false, got 'maybe'$"):
        DQNLearner(model=model, hidden=[8], **{key: "maybe"})


def test_inputs_of_equal_width_but_other_meaning_are_refused():
    """Two 4-valued beliefs: their outer product (16) and beliefs with logs (2 · 8) are one
    width, so the parameter shapes agree; the checkpoint's input flags tell them apart."""
    sizes = {"a": 4, "b": 4}
    outer = DQNLearner(sizes=sizes, n_actions=3, hidden=[8], outer_input=True)
    logs = DQNLearner(sizes=sizes, n_actions=3, hidden=[8], log_input=True)
    assert outer.net.n_in == logs.net.n_in == 16
    with pytest.raises(ValueError, match=r"outer_input=True, log_input=False\), this learner's as \(outer_input=False, log_input=True"):
        logs.load_state_dict(outer.state_dict())
    state = outer.state_dict()
    del state["net_input"]                     # a checkpoint from before the flags were kept
    DQNLearner(sizes=sizes, n_actions=3, hidden=[8], outer_input=True).load_state_dict(state)


def test_fetch_input_is_the_beliefs_heading_one_hot_and_holding_flag(model):
    """The network reads the model's context features; fetch's are the heading one-hot and
    the holding flag of the learner before the model (issue 19), so its input, bit for bit."""
    learner = DQNLearner(model=model, hidden=[8])
    assert learner.in_keys == ["belief_x", "belief_y", "belief_l", "context"]
    td = belief_td(64, torch.Generator().manual_seed(6))
    heading, holding = td["context"] // 2, td["context"] % 2 == 1
    before = torch.cat([td["belief_x"], td["belief_y"], td["belief_l"],
                        torch.nn.functional.one_hot(heading, 4).float(), holding.float().unsqueeze(-1)], -1)
    assert torch.equal(learner.net.features(*(td[k] for k in learner.in_keys)), before)
    # without a model the network reads the beliefs alone
    plain = DQNLearner(SIZES, hidden=[8])
    assert plain.in_keys == ["belief_x", "belief_y", "belief_l"] and plain.net.n_in == 30
    with pytest.raises(ValueError, match="model"):
        DQNLearner(SIZES, hidden=[8], demo_episodes=2)


def filled_learner(model, **kwargs):
    """A learner whose agent and demonstration buffers hold random transitions."""
    learner = DQNLearner(model=model, hidden=[16, 8], batch_size=32, learning_starts=10**6, seed=1,
                         **kwargs)
    g = torch.Generator().manual_seed(7)
    for demo in (True, False) if learner.demo_buffer is not None else (False,):
        tr = belief_td(40, g)
        tr["action"] = torch.randint(4, (40,), generator=g)
        tr["demo"] = torch.full((40,), demo)
        tr["demo_best"] = torch.nn.functional.one_hot(tr["action"], 4).bool() & demo
        nxt = belief_td(40, g)
        nxt["reward"] = torch.randn(40, 1, generator=g)
        nxt["terminated"] = torch.rand(40, 1, generator=g) < 0.3
        # some truncated (done, not terminated): those bootstrap
        nxt["done"] = nxt["terminated"] | (torch.rand(40, 1, generator=g) < 0.3)
        tr["next"] = nxt
        (learner.demo_buffer if demo else learner.buffer).extend(tr.select(*learner.stored_keys))
    return learner


def params_of(learner):
    return [p.detach().clone() for p in learner._params]


def targets_of(learner):
    return [p.detach().clone() for p in learner.loss.target_value_network_params.values(True, True)]


def perturb_target(learner):
    """A target network that differs from the online one (as after some updates)."""
    with torch.no_grad():
        for p in learner.loss.target_value_network_params.values(True, True):
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))


def hand_td_loss(learner, batch, gamma, double_dqn, distance):
    """The (double) DQN TD(0) loss written out: ``y = r + γ (1 − terminated) ·
    Q_target(s', argmax_a Q(s', a))`` (``max_a Q_target(s', a)`` without double DQN)."""
    obs = [batch.get(k) for k in learner.in_keys]
    nxt = [batch.get(("next", k)) for k in learner.in_keys]
    target = learner.net.__class__(learner.model.sizes, learner.n_actions, learner.hidden,
                                   context_features=learner.model.context_features)
    target.mlp.load_state_dict(dict(zip(target.mlp.state_dict(), targets_of(learner))))
    with torch.no_grad():
        q_next_target = target(*nxt)
        if double_dqn:
            a = learner.net(*nxt).argmax(-1, keepdim=True)
            v = q_next_target.gather(-1, a).squeeze(-1)
        else:
            v = q_next_target.max(-1).values
        done = batch.get(("next", "terminated")).squeeze(-1).float()
        y = batch.get(("next", "reward")).squeeze(-1) + gamma * (1 - done) * v
    q = learner.net(*obs).gather(-1, batch.get("action").unsqueeze(-1)).squeeze(-1)
    return distance(q, y)


@pytest.mark.parametrize("double_dqn", [True, False])
@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2"])
def test_update_is_dqn_loss_with_its_settings(double_dqn, loss_function, model):
    learner = filled_learner(model, double_dqn=double_dqn, loss_function=loss_function, gamma=0.9)
    perturb_target(learner)
    batch = learner._sample()
    distance = (torch.nn.functional.smooth_l1_loss if loss_function == "smooth_l1"
                else torch.nn.functional.mse_loss)
    expected = hand_td_loss(learner, batch, 0.9, double_dqn, distance)
    torch.testing.assert_close(learner.loss_of(batch), expected, rtol=1e-5, atol=1e-6)


def test_changing_dqn_loss_settings_changes_the_update(model):
    """The update is DQNLoss's: its settings, changed on the live module, change the loss and
    the parameters after one step (a learner that bypassed the module would ignore them)."""
    a, b = filled_learner(model), filled_learner(model)
    perturb_target(a), perturb_target(b)
    batch = a._sample()
    assert torch.equal(a.loss_of(batch), b.loss_of(batch.clone()))
    b.loss.make_value_estimator(gamma=0.5)
    assert not torch.equal(a.loss_of(batch), b.loss_of(batch.clone()))
    expected = hand_td_loss(b, batch, 0.5, True, torch.nn.functional.smooth_l1_loss)
    torch.testing.assert_close(b.loss_of(batch.clone()), expected, rtol=1e-5, atol=1e-6)
    b.loss.double_dqn = False
    expected = hand_td_loss(b, batch, 0.5, False, torch.nn.functional.smooth_l1_loss)
    torch.testing.assert_close(b.loss_of(batch.clone()), expected, rtol=1e-5, atol=1e-6)
    a._gradient_step(batch), b._gradient_step(batch.clone())
    assert any(not torch.equal(x, y) for x, y in zip(params_of(a), params_of(b)))


def test_loss_with_margin_adds_the_margin_loss_module(model):
    learner = filled_learner(model, demo_episodes=1, demo_margin=0.8, demo_loss_weight=0.5, horizon=HORIZON)
    batch = learner._sample()
    assert 0 < int(batch["demo"].sum()) < 32  # both buffers in the batch
    td = learner.loss(batch.clone())["loss"]
    margin = learner.margin_loss(batch)["loss_margin"]
    assert margin > 0
    torch.testing.assert_close(learner.loss_of(batch), td + margin)


def test_batches_come_from_the_learners_generator(model):
    """The replay buffers draw from the learner's own generator: the same seed gives the
    same batch, and the global generator is neither read nor advanced."""
    a, b = filled_learner(model), filled_learner(model)
    state = torch.get_rng_state()
    x = a._sample()
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(123)  # whatever the global generator holds
    y = b._sample()
    assert torch.equal(x["action"], y["action"]) and torch.equal(x["belief_x"], y["belief_x"])
    assert not torch.equal(a._sample()["belief_x"], x["belief_x"])  # it advances


@pytest.mark.parametrize("kind", ["soft", "hard"])
def test_target_update_is_torchrls(kind, model):
    learner = filled_learner(model, target_update=kind, tau=0.1, hard_update_interval=2)
    perturb_target(learner)
    old = targets_of(learner)
    learner._gradient_step(learner._sample())
    online = params_of(learner)
    if kind == "soft":  # Polyak: target <- (1 - tau) target + tau online, after the step
        for t, o, new in zip(old, online, targets_of(learner)):
            torch.testing.assert_close(new, 0.9 * t + 0.1 * o)
    else:  # HardUpdate: unchanged after one update, a copy after the second
        assert all(torch.equal(t, new) for t, new in zip(old, targets_of(learner)))
        learner._gradient_step(learner._sample())
        assert all(torch.equal(o, new) for o, new in zip(params_of(learner), targets_of(learner)))


def test_dqn_on_the_corridor_model():
    """DQN with demonstrations on a model no learner code was written for
    (examples/corridor_model.py, ``env=model``: one context, so no context features)."""
    cfg = make_cfg("env=model", *SMALL, "learner.demo_episodes=4")
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 50)
    assert learner.in_keys == ["belief_x", "belief_z", "context"] and learner.net.n_in == 12 + 3
    assert learner.planner.horizon == cfg.env.max_steps
    rollout = Rollout(env, learner.policy)
    for _ in range(40):
        learner.update(rollout.step())
    assert learner.demo_started >= 4 and learner.updates > 0
    assert evaluate(make_env(cfg, 4, seed=1), learner.policy, 4)["episodes"] == 4


def saved_bytes(state) -> int:
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    return len(buf.getvalue())


from dbelief.rl.replay import pack as _pack, unpack as _unpack  # noqa: E402


def test_packed_entries_round_trip_losslessly():
    g = torch.Generator().manual_seed(0)
    for t in (torch.rand(50, 13, generator=g).softmax(-1), torch.randint(9, (50,), generator=g),
              torch.rand(50, 1, generator=g) < 0.5, torch.rand(4, generator=g, dtype=torch.float64)):
        p = _pack(t)
        assert p["zlib"].dtype == torch.uint8 and torch.equal(_unpack(p), t) and _unpack(p).dtype == t.dtype


def test_checkpoint_holds_the_buffer_at_its_filled_length(model):
    """A checkpoint grows with the transitions stored, not with ``buffer_size``; with
    ``keep_replay`` off (``checkpoint.replay=false``) it holds none of the agent's."""
    small = filled_learner(model, buffer_size=1000)
    large = filled_learner(model, buffer_size=10**6)  # would be ~270 MB preallocated
    assert len(small.buffer) == len(large.buffer) == 40
    a, b = saved_bytes(small.state_dict()), saved_bytes(large.state_dict())
    assert b < 200_000 and abs(a - b) < 2_000
    large.keep_replay = False
    state = large.state_dict()
    assert state["buffer"]["transitions"] is None and saved_bytes(state) < b
    other = filled_learner(model, buffer_size=10**6)
    other.load_state_dict(state)  # resumes with an empty buffer, to be refilled
    assert len(other.buffer) == 0 and other.updates == large.updates


def test_checkpointed_buffer_wraps_where_the_saved_one_would(model):
    learner = filled_learner(model, buffer_size=50)  # 40 stored
    g = torch.Generator().manual_seed(9)

    def batch(n):
        tr = belief_td(n, g)
        tr["action"], tr["demo"] = torch.randint(4, (n,), generator=g), torch.zeros(n, dtype=torch.bool)
        tr["demo_best"] = torch.zeros(n, 4, dtype=torch.bool)
        nxt = belief_td(n, g)
        nxt["reward"], nxt["terminated"] = torch.randn(n, 1, generator=g), torch.zeros(n, 1, dtype=torch.bool)
        nxt["done"] = nxt["terminated"].clone()
        tr["next"] = nxt
        return tr.select(*learner.stored_keys)

    learner.buffer.extend(batch(30))  # wraps: 70 written into 50
    other = filled_learner(model, buffer_size=50)
    other.load_state_dict(learner.state_dict())
    more = batch(7)
    learner.buffer.extend(more), other.buffer.extend(more.clone())
    assert torch.equal(learner.buffer[:]["belief_x"], other.buffer[:]["belief_x"])
    assert torch.equal(learner._sample()["action"], other._sample()["action"])


@pytest.mark.parametrize("corrupt, match", [
    (lambda s: s["buffer"].pop("writer"), "replay buffer"),
    (lambda s: s["buffer"]["transitions"].pop("action"), "lacks"),
    (lambda s: s["buffer"]["transitions"].update(action=_pack(torch.zeros(3, dtype=torch.long))), "inconsistent"),
    (lambda s: s["buffer"]["transitions"]["action"].update(zlib=torch.zeros(9, dtype=torch.uint8)), "damaged"),
])
def test_a_damaged_buffer_in_a_checkpoint_is_refused_before_anything_changes(corrupt, match, model):
    learner = filled_learner(model)
    state = learner.state_dict()
    state = {**state, "buffer": {**state["buffer"], "transitions": dict(state["buffer"]["transitions"])}}
    corrupt(state)
    other = DQNLearner(model=model, hidden=[16, 8], batch_size=32, seed=2)
    before = params_of(other)
    with pytest.raises(ValueError, match=match):
        other.load_state_dict(state)
    assert all(torch.equal(x, y) for x, y in zip(before, params_of(other)))


@pytest.mark.parametrize("where", ["loss", "gradient"])
def test_a_nan_stops_the_update_before_the_step(where, model):
    from dbelief.rl.finite import NonFiniteError

    learner = filled_learner(model)
    batch = learner._sample()
    before = params_of(learner)
    if where == "loss":
        batch.set(("next", "reward"), torch.full_like(batch.get(("next", "reward")), float("nan")))
    else:  # a finite loss whose gradient is not: a hook poisons one parameter's gradient
        learner._params[0].register_hook(lambda g: g * float("inf"))
    with pytest.raises(NonFiniteError, match=f"{where} at update 1"):
        learner._gradient_step(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, params_of(learner)))
    assert learner.updates == 0
