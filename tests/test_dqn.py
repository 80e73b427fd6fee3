"""DQN on the continuous belief through TorchRL: config errors, the loop, demos."""

import csv
import json

import pytest
import torch
from tensordict import TensorDict

from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.evaluate import evaluate
from dbelief.rl.learners import DQNLearner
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
    a = learner.policy(td.clone())["action"]
    # envs 0..2 play demonstrations (the planner has no ties on random beliefs)
    assert torch.equal(a[:3], planner.policy(td.clone())["action"][:3])
    tr = td.clone()
    tr["action"] = a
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
    batch["action"] = torch.tensor([0, 0, 1])
    batch["demo"] = torch.tensor([True, True, False])
    # row 0: max(1, 2.5, .5, .5) - 1 = 1.5; row 1: max(3, .5, .5, .5) - 3 = 0; mean over 3
    loss = learner.margin_loss
    assert loss(batch)["loss_margin"].item() == pytest.approx(1.5 / 3)
    assert {"action", "demo", "belief_x", "context"} <= set(loss.in_keys)
    # the keys are declared, so they can be renamed (TorchRL's LossModule.set_keys)
    renamed = batch.rename_key_("demo", "expert")
    loss.set_keys(demo="expert")
    assert loss(renamed)["loss_margin"].item() == pytest.approx(1.5 / 3)
    renamed["expert"] = torch.zeros(3, dtype=torch.bool)
    assert loss(renamed)["loss_margin"].item() == 0.0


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
        nxt = belief_td(40, g)
        nxt["reward"] = torch.randn(40, 1, generator=g)
        nxt["terminated"] = torch.rand(40, 1, generator=g) < 0.3
        nxt["done"] = nxt["terminated"].clone()
        tr["next"] = nxt
        (learner.demo_buffer if demo else learner.buffer).extend(tr.select(*learner.stored_keys))
    return learner


def grads_of(learner, loss):
    learner.optim.zero_grad(set_to_none=True)
    loss.backward()
    return [p.grad.clone() for p in learner._params]


@pytest.mark.parametrize("double_dqn", [True, False])
@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2"])
def test_td_loss_is_torchrls_dqn_loss_bit_for_bit(double_dqn, loss_function, model):
    learner = filled_learner(model, double_dqn=double_dqn, loss_function=loss_function)
    for p in learner._target_params:  # a target that differs from the online network
        p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    batch = learner._sample()
    ours = learner.td_loss([batch.get(k) for k in learner.stored_keys])
    theirs = learner.loss(batch.clone())["loss"]
    assert torch.equal(ours, theirs)
    assert all(torch.equal(a, b) for a, b in zip(grads_of(learner, ours), grads_of(learner, theirs)))


def test_td_loss_with_margin_matches_the_margin_loss_module(model):
    learner = filled_learner(model, demo_episodes=1, demo_margin=0.8, demo_loss_weight=0.5, horizon=HORIZON)
    batch = learner._sample()
    assert 0 < int(batch["demo"].sum()) < 32  # both buffers in the batch
    ours = learner.td_loss([batch.get(k) for k in learner.stored_keys])
    theirs = learner.loss(batch.clone())["loss"] + learner.margin_loss(batch)["loss_margin"]
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-7)
    for a, b in zip(grads_of(learner, ours), grads_of(learner, theirs)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_draws_are_the_replay_buffers_own(model):
    learner = filled_learner(model)
    torch.manual_seed(11)
    theirs = learner.buffer.sample(batch_size=32)
    torch.manual_seed(11)
    ours = learner._rows("agent", 32)
    for key, value in zip(learner.stored_keys, ours):
        assert torch.equal(value, theirs.get(key)), key


def test_soft_target_update_is_torchrls(model):
    learner = filled_learner(model, tau=0.1)
    other = filled_learner(model, tau=0.1)
    for a, b in zip(learner._params, other._params):  # online != target, the same in both
        with torch.no_grad():
            a.mul_(2.0), b.mul_(2.0)
    learner._update_target()
    other.target.step()
    assert all(torch.equal(a, b) for a, b in zip(learner._target_params, other._target_params))
    assert not torch.equal(learner._target_params[0], learner._params[0])
    x = [belief_td(3, torch.Generator().manual_seed(0))[k] for k in learner.in_keys]
    with learner.loss.target_value_network_params.to_module(learner.actor):
        q = learner.net(*x)
    assert torch.equal(learner._target_net(*x), q)  # the target module reads those tensors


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
