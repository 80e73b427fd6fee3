"""DRQN (``learner=drqn``) and ``filter=none`` (docs/model.md §7c): the hidden state's resets,
the slices, the refusals, the checkpoint and an exact resume."""

import filecmp
import io

import pytest
import torch

from conftest import make_cfg, tiny
from dbelief.cli.train import train
from dbelief.rl.builders import (
    OBSERVATION_KEY, ObservationTransform, make_belief_transform, make_env, make_learner,
    reads_true_state,
)
from dbelief.rl.learners.drqn import DRQNLearner
from dbelief.rl.rollout import Rollout
from dbelief.runtime.checkpoint import load_checkpoint

SMALL = ["learner.hidden_size=16", "learner.input_hidden=[16]", "learner.head_hidden=[16]",
         "learner.seq_len=4", "learner.batch_size=4", "learner.learning_starts=64",
         "learner.transitions_per_update=16", "learner.demo_episodes=6"]


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread, as the commands run (``num_threads: 1``): the steps are many small
    ops, which a second thread on a busy machine slows down several times."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def setup(filter_="none", *overrides, B=8, fast_reset=True):
    cfg = make_cfg("method=normal", f"filter={filter_}", "learner=drqn", *SMALL, *overrides)
    env = make_env(cfg, B, return_state=reads_true_state(cfg), fast_reset=fast_reset)
    return cfg, env, make_learner(cfg, env, 100)


def run(env, learner, steps, learn=True):
    rollout, out = Rollout(env, learner.policy), []
    for _ in range(steps):
        transition = rollout.step()
        if learn:
            learner.update(transition)
        out.append(transition)
    return out


# ---------------------------------------------------------------------------- the env side
@pytest.mark.parametrize("filter_,fast_reset", [("none", True), ("projected", True), ("projected", False)])
def test_hidden_state_resets_at_episode_starts(filter_, fast_reset):
    """After every auto-reset (BeliefEnv's or TorchRL's), the reset envs' next step has
    is_init set and a zero hidden state, the others keep theirs; and at an is_init step the
    network ignores whatever hidden state comes in."""
    cfg, env, learner = setup(filter_, B=8, fast_reset=fast_reset)
    transitions = run(env, learner, 60, learn=False)
    resets = 0
    for before, after in zip(transitions, transitions[1:]):
        done = before["next", "done"].squeeze(-1)
        init = after["is_init"].squeeze(-1)
        assert torch.equal(init, done)
        h = after["drqn_h"]
        assert (h[done] == 0).all()
        # the envs that went on carry the state the network wrote at the previous step
        assert torch.equal(h[~done], before["next", "drqn_h"][~done])
        resets += int(done.sum())
    assert resets > 0  # random-ish early policies crash within 60 steps
    td = transitions[-1].exclude("next").clone()
    td["is_init"][:4] = True
    noisy = td.clone()
    noisy["drqn_h"] = torch.randn_like(noisy["drqn_h"]) * 5
    a, b = learner.value_net(td.clone()), learner.value_net(noisy)
    assert torch.allclose(a["next", "drqn_h"][:4], b["next", "drqn_h"][:4])
    zeros = td.clone()
    zeros["drqn_h"] = torch.zeros_like(zeros["drqn_h"])
    assert torch.allclose(learner.value_net(zeros)["action_value"][:4], a["action_value"][:4])


def test_observation_transform_writes_one_hots_and_the_last_action():
    cfg, env, learner = setup("none", B=4)
    t = env.transform[0]
    assert isinstance(t, ObservationTransform) and t.size == 13 + 13 + 4 + 4
    td = env.reset()
    x = td[OBSERVATION_KEY]
    assert x.shape == (4, t.size) and (x[:, -4:] == 0).all()
    assert torch.equal(x[:, :13].argmax(-1), td["obs_x"]) and (x[:, :30].sum(-1) == 3).all()
    td["action"] = torch.tensor([0, 1, 2, 3])
    nxt = env.step(td)["next"]
    assert torch.equal(nxt[OBSERVATION_KEY][:, -4:], torch.eye(4))
    assert torch.equal(nxt[OBSERVATION_KEY][:, 26:30].argmax(-1), nxt["obs_l"])


# ---------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("learner", ["tabular", "qmdp", "dqn"])
def test_filter_none_is_refused_by_learners_that_read_a_belief(learner):
    cfg = make_cfg("method=normal", "filter=none", f"learner={learner}")
    with pytest.raises(ValueError, match=rf"filter=none: learner={learner} reads a belief"):
        make_env(cfg, 2)
    with pytest.raises(ValueError, match="filter=none has no belief"):
        make_belief_transform(cfg, make_env(make_cfg("method=normal"), 1).base_env)


@pytest.mark.parametrize("override,key", [
    ("learner.cell=rnn", "learner.cell"), ("learner.seq_len=0", "learner.seq_len"),
    ("learner.burn_in=4", "learner.burn_in"), ("learner.burn_in=-1", "learner.burn_in"),
])
def test_bad_options_name_the_key(override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")) as e:
        setup("none", override)
    assert "\n" not in str(e.value)


def test_filter_none_demonstrator_plans_on_a_belief_of_its_own():
    """With filter=none a QMDP demonstrator gets the factored filter's belief in the env; the
    network reads the observation and the context only; without demonstrations (or with a
    true-state one) the env computes no belief."""
    cfg, env, learner = setup("none")
    td = env.reset()
    assert learner.planner.rule == "qmdp" and not reads_true_state(cfg)
    assert learner.value_keys == [OBSERVATION_KEY, "context"]
    assert "belief_x" in td.keys() and torch.allclose(td["belief_x"].sum(-1), torch.ones(8))
    learner.policy(td)  # the demonstrator acts on it
    for over in ("learner.demo_episodes=0", "learner.demo_rule=true_state"):
        cfg, env, learner = setup("none", over)
        assert "belief_x" not in env.reset().keys()
        assert reads_true_state(cfg) == (over.endswith("true_state"))


# ---------------------------------------------------------------------------- replay, loss
@pytest.mark.slow
@pytest.mark.parametrize("filter_", ["none", "projected"])
def test_slices_stay_within_one_episode(filter_):
    """Every real step of a slice is the same episode's, consecutive, and its observation is
    the previous step's next observation; is_init marks only a slice's first step."""
    cfg, env, learner = setup(filter_, "learner.seq_len=6", "learner.burn_in=2", B=8)
    run(env, learner, 80)
    assert learner.updates > 0
    key = learner.value_keys[0]
    for _ in range(5):
        s = learner._sample()
        assert s.batch_size == (learner.batch_size, 8)
        mask = s["collector", "mask"]
        assert mask[:, 0].all()
        ep, step = s["episode"], s["step"]
        real = mask[:, 1:] & mask[:, :-1]
        assert ((ep[:, 1:] == ep[:, :-1]) | ~real).all()
        assert ((step[:, 1:] == step[:, :-1] + 1) | ~real).all()
        same = (s[key][:, 1:] == s["next", key][:, :-1]).all(-1)
        assert (same | ~real).all()
        # an episode's end is a slice's last real step
        done = s["next", "done"].squeeze(-1)
        assert not (done[:, :-1] & mask[:, 1:]).any()


def test_burn_in_and_loss_are_finite_and_train():
    cfg, env, learner = setup("projected", "learner.seq_len=6", "learner.burn_in=2")
    run(env, learner, 40)
    batch = learner._sample()
    td, mask = learner._prepare(batch)
    assert td.batch_size == (learner.batch_size, 6) and td["is_init"][:, 0].all()
    assert not td["is_init"][:, 1:].any()
    # the hidden state stored with an episode's first step is the zero state (is_init reset
    # it), and slices start from the stored state of their first step
    stored = learner.buffer[: len(learner.buffer)]
    first = stored["step"].reshape(-1) == 0
    assert bool(first.any()) and bool((~first).any())
    assert (stored["drqn_h"][first] == 0).all() and (stored["drqn_h"][~first] != 0).any()
    before = [p.detach().clone() for p in learner._params]
    loss = learner.loss_of(batch)
    assert torch.isfinite(loss) and loss > 0
    learner._gradient_step(batch)
    assert any(not torch.equal(a, b) for a, b in zip(before, learner._params))


@pytest.mark.slow
def test_draws_come_from_the_learners_generator():
    """Two learners of the same seed draw the same slices and actions, whatever the global
    generator does in between."""
    outs = []
    for noise in (0, 1):
        torch.manual_seed(noise)
        cfg, env, learner = setup("none")
        run(env, learner, 30)
        torch.rand(noise * 7 + 1)
        outs.append((learner._sample(), [p.detach().clone() for p in learner._params]))
    (a, pa), (b, pb) = outs
    assert torch.equal(a["episode"], b["episode"]) and torch.equal(a["step"], b["step"])
    assert all(torch.equal(x, y) for x, y in zip(pa, pb))


@pytest.mark.slow
def test_state_dict_round_trip_through_weights_only_load():
    cfg, env, learner = setup("none", "learner.buffer_size=2000")
    run(env, learner, 40)
    state = learner.state_dict()
    from dbelief.rl.replay import unpack

    assert len(learner.buffer) < 2000  # the state holds what is stored, not the capacity
    assert all(unpack(v).shape[0] == len(learner.buffer) for v in state["buffer"]["transitions"].values())
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    loaded = torch.load(f, weights_only=True)
    _, env2, other = setup("none", "learner.buffer_size=2000")
    other.load_state_dict(loaded)
    assert len(other.buffer) == len(learner.buffer) and other.updates == learner.updates
    a, b = learner._sample(), other._sample()
    assert torch.equal(a["episode"], b["episode"]) and torch.equal(a["drqn_h"], b["drqn_h"])
    assert torch.equal(learner.loss_of(a), other.loss_of(b))
    _, _, lstm = setup("none", "learner.cell=lstm", "learner.buffer_size=2000")
    with pytest.raises(ValueError, match="recurrent Q-network"):
        lstm.load_state_dict(loaded)


def test_lstm_cell_trains():
    cfg, env, learner = setup("projected", "learner.cell=lstm", "learner.burn_in=1")
    assert learner.hidden_keys == ["drqn_h", "drqn_c"]
    run(env, learner, 40)
    assert learner.updates > 0 and torch.isfinite(torch.as_tensor(learner.last_loss))
