"""learner.n_step: DQN's multi-step TD targets through TorchRL's MultiStepTransform
(docs/model.md §7f)."""

import json

import pytest
import torch

from dbelief.cli.train import train
from dbelief.rl.learners import DQNLearner
from dbelief.rl.learners.dqn import STEPS_KEY

from conftest import tiny
from test_dqn import SMALL, belief_td, hand_td_loss, perturb_target

GAMMA = 0.5
B, T = 3, 7
# env 0 terminates at step 2, env 1 is truncated at step 4 (done, not terminated), env 2 runs on
TERMINATED = {(0, 2)}
TRUNCATED = {(1, 4)}


@pytest.fixture(scope="module")
def model(fetch_map):
    return fetch_map.model()


def steps(seed=0):
    """``T`` batched steps of ``B`` envs, each with its own reward ``10 * env + step + 1``."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for t in range(T):
        td = belief_td(B, g)
        td["action"] = torch.randint(4, (B,), generator=g)
        nxt = belief_td(B, g)
        nxt["reward"] = torch.tensor([[10.0 * e + t + 1] for e in range(B)])
        nxt["terminated"] = torch.tensor([[(e, t) in TERMINATED] for e in range(B)])
        nxt["done"] = torch.tensor([[(e, t) in TERMINATED | TRUNCATED] for e in range(B)])
        td["next"] = nxt
        out.append(td)
    return out


def learner_of(model, n_step, **kwargs):
    return DQNLearner(model=model, hidden=[8], n_step=n_step, gamma=GAMMA, batch_size=4,
                      learning_starts=10**6, seed=1, **kwargs)


def expected(data, e, t, n):
    """Transition ``(e, t)`` of ``n`` steps, written out: the window runs to ``n`` steps or to
    the episode's end; rewards discounted by GAMMA, the last step's next belief and ends."""
    k = 1
    while k < n and not bool(data[t + k - 1]["next", "done"][e]):
        k += 1
    last = data[t + k - 1]["next"][e]
    reward = sum(GAMMA ** i * float(data[t + i]["next", "reward"][e]) for i in range(k))
    return k, reward, last


@pytest.mark.parametrize("n", [2, 3])
def test_stored_transitions_are_the_hand_written_n_step_ones(model, n):
    learner = learner_of(model, n)
    data = steps()
    for t, td in enumerate(data):
        learner.update(td.clone())
        # a transition is stored n steps after it happened
        assert len(learner.buffer) == B * max(0, t + 1 - n)
    stored = learner.buffer[:]
    assert STEPS_KEY in stored.keys()
    for row in range(len(stored)):
        t, e = divmod(row, B)
        k, reward, last = expected(data, e, t, n)
        got = stored[row]
        assert int(got[STEPS_KEY]) == k
        assert float(got["next", "reward"]) == pytest.approx(reward)
        assert torch.equal(got["belief_x"], data[t]["belief_x"][e])
        assert int(got["action"]) == int(data[t]["action"][e])
        assert torch.equal(got["next", "belief_x"], last["belief_x"])
        assert torch.equal(got["next", "context"], last["context"])
        assert bool(got["next", "terminated"]) == bool(last["terminated"])
    # the window of env 0 at step 1 ends with its termination at step 2; env 1's at step 3
    # with its truncation at step 4 (done but not terminated, so it bootstraps)
    assert int(stored[1 * B + 0][STEPS_KEY]) == 2 and bool(stored[1 * B + 0]["next", "terminated"])
    assert int(stored[3 * B + 1][STEPS_KEY]) == 2 and not bool(stored[3 * B + 1]["next", "terminated"])
    assert bool(stored[3 * B + 1]["next", "done"])


def test_loss_bootstraps_with_gamma_to_the_steps_spanned(model):
    learner = learner_of(model, 3, loss_function="l2")
    for td in steps():
        learner.update(td)
    perturb_target(learner)
    batch = learner.buffer[:]
    k = batch[STEPS_KEY].float()
    assert set(k.tolist()) == {1.0, 2.0, 3.0}
    # hand_td_loss's y = r + γ (1 − terminated) Q' with γ^k per transition in place of γ
    gamma_k = (GAMMA ** k).reshape(-1)
    expected_loss = hand_td_loss(learner, batch, gamma_k, True, torch.nn.functional.mse_loss)
    torch.testing.assert_close(learner.loss_of(batch), expected_loss, rtol=1e-5, atol=1e-6)
    # ... which differs from the one-step discount wherever k > 1
    one_step = hand_td_loss(learner, batch, GAMMA, True, torch.nn.functional.mse_loss)
    assert not torch.allclose(one_step, expected_loss)


def test_one_step_stores_each_transition_at_once_without_a_steps_key(model):
    learner = learner_of(model, 1)
    data = steps()
    learner.update(data[0].clone())
    assert learner.multi_step is None and STEPS_KEY not in learner.stored_keys
    assert torch.equal(learner.buffer[:]["next", "reward"], data[0]["next", "reward"])


def test_a_resumed_learner_stores_what_the_uninterrupted_one_does(model):
    data = steps(seed=3)
    whole = learner_of(model, 3)
    for td in data:
        whole.update(td.clone())
    first = learner_of(model, 3)
    for td in data[:4]:
        first.update(td.clone())
    state = first.state_dict()
    assert state["n_step_window"]["batch_size"] == [B, 3]
    resumed = learner_of(model, 3)
    resumed.load_state_dict(state)
    for td in data[4:]:
        resumed.update(td.clone())
    assert (resumed.buffer[:] == whole.buffer[:]).all()


def test_a_checkpoint_of_another_n_step_is_refused(model):
    with pytest.raises(ValueError, match="n_step=3.*has 2"):
        learner_of(model, 2).load_state_dict(learner_of(model, 3).state_dict())


def test_n_step_with_a_trained_belief_is_one_line(model):
    with pytest.raises(ValueError, match="n_step > 1 cannot go with learner.train_belief"):
        DQNLearner(model=model, hidden=[8], n_step=3, train_belief=True)


@pytest.mark.slow
def test_n_step_run_through_the_loop_on_rocksample(tmp_path):
    cfg = tiny("env=rocksample", "env.instance=7_8", *SMALL, "learner.n_step=3", "learner.gamma=0.95",
               "learner.demo_episodes=4", "learner.demo_margin=0.8", "method=normal", tmp_path=tmp_path)
    record = train(cfg)
    assert record["train_updates"] > 0
    assert json.loads((tmp_path / "eval.json").read_text()) == record


@pytest.mark.slow
def test_an_interrupted_n_step_run_resumed_is_the_uninterrupted_one(tmp_path):
    from test_ux_resume import DQN, TINY, command
    run = [*TINY, *DQN, "learner.n_step=3"]
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    assert command(*run, f"output_dir={whole}") is not None
    assert command(*run, "train.episodes_per_session=20", f"output_dir={stopped}") is None
    assert command(f"train.resume={stopped}", "train.episodes_per_session=1000") is not None
    assert (stopped / "eval.json").read_text() == (whole / "eval.json").read_text()
