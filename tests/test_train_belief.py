"""Beliefs trained by the RL loss (learner.train_belief, dbelief.rl.belief_windows)."""

import pytest
import torch

from dbelief.rl.belief_windows import CARRY_KEY, WINDOW_KEY
from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.rollout import Rollout
from dbelief.rl.transforms import belief_key

from conftest import make_cfg

LEARNER = ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32", "learner.buffer_size=4000",
           "learner.learning_starts=10000000", "learner.demo_episodes=4", "learner.train_belief=true"]
SMALL = [*LEARNER, "filter=projected", "filter.knowledge=uniform"]


def filled(*extra, B=8, steps=30, window=3):
    cfg = make_cfg(*SMALL, f"learner.belief_window={window}", *extra)
    env = make_env(cfg, B)
    learner = make_learner(cfg, env, 200)
    rollout = Rollout(env, learner.policy)
    for _ in range(steps):
        learner.update(rollout.step())
    return cfg, env, learner


@pytest.mark.parametrize("method", ["normal", pytest.param("proposed", marks=pytest.mark.slow)])
def test_windows_replay_the_envs_beliefs(method):
    """Run again from each stored carry over its window with the same parameters, the
    recursion gives the beliefs the env wrote at t and t + 1 (episode starts inside the
    window included)."""
    _, _, learner = filled(f"method={method}")
    batch = learner.buffer[: len(learner.buffer)]
    assert bool(batch[WINDOW_KEY]["is_init"][:, 1:].any())  # some windows hold a reset
    again = learner.windows.beliefs(batch)
    for a in ("x", "y", "l"):
        key = belief_key(a)
        torch.testing.assert_close(again[key], batch[key], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(again["next", key], batch["next", key], rtol=1e-5, atol=1e-6)


def test_td_loss_moves_k_and_beta_with_finite_gradients():
    _, _, learner = filled("method=proposed")
    names = {id(p): n for n, p in learner.belief.update.named_parameters()}
    trained = {names[id(p)] for p in learner.belief_params}
    assert any("K_logits" in n for n in trained) and any("beta" in n for n in trained)
    before = [p.detach().clone() for p in learner.belief_params]
    batch = learner._sample()
    loss = learner.loss_of(batch)
    learner.optim.zero_grad()
    loss.backward()
    grads = [p.grad for p in learner.belief_params]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert all(float(g.abs().sum()) > 0 for g in grads)
    learner._gradient_step(learner._sample())
    assert all(not torch.equal(b, p.detach()) for b, p in zip(before, learner.belief_params))
    # the env acts with the trained parameters: they are its transform's own
    assert any(p is learner.belief.update.filter.K_logits for p in learner.belief_params)


@pytest.mark.slow
def test_state_dict_round_trip_restores_the_belief_and_the_windows():
    cfg, env, learner = filled("method=normal")
    learner._gradient_step(learner._sample())
    state = learner.state_dict()
    env2 = make_env(cfg, 8)
    other = make_learner(cfg, env2, 200)
    other.load_state_dict(state)
    K, K2 = learner.belief.update.filter.K_logits, other.belief.update.filter.K_logits
    assert torch.equal(K, K2) and K2 is env2.transform.update.filter.K_logits
    assert torch.equal(other.windows.ring["state"], learner.windows.ring["state"])


@pytest.mark.parametrize("extra, match", [
    (["filter=factored", "method=normal"], "nothing to learn"),
    (["filter=exact", "method=normal"], "exact"),
    (["filter=projected", "learner.belief_window=0"], "belief_window"),
])
def test_train_belief_refused_where_it_cannot_work(extra, match):
    cfg = make_cfg(*LEARNER, *extra)
    with pytest.raises(ValueError, match=match):
        make_learner(cfg, make_env(cfg, 4), 10)


@pytest.mark.slow
def test_evaluation_uses_the_trained_belief(tmp_path, monkeypatch):
    """The run's evaluation env acts with the K the TD loss trained (the checkpoint's), not
    the uniform K it was built with."""
    import dbelief.cli.train as train_mod
    from conftest import tiny
    from dbelief.runtime.checkpoint import load_checkpoint

    seen = {}
    real = train_mod.evaluate

    def spy(env, policy, episodes):
        seen["K"] = env.transform.update.filter.K_logits.detach().clone()
        return real(env, policy, episodes)

    monkeypatch.setattr(train_mod, "evaluate", spy)
    train_mod.train(tiny(*SMALL, "method=normal", "learner.learning_starts=64", tmp_path=tmp_path))
    trained = load_checkpoint(tmp_path / "checkpoint.pt")["learner"]["belief"]["filter.K_logits"]
    assert torch.equal(seen["K"], trained)
    assert not torch.equal(trained, torch.full_like(trained, float(trained.flatten()[0])))


def test_drqn_trains_the_belief_through_its_slices():
    """DRQN with train_belief: every step of a slice gets its belief from its own window, the
    recomputed beliefs equal the stored ones before an update, and the update moves K."""
    cfg = make_cfg("learner=drqn", "learner.hidden_size=8", "learner.input_hidden=[8]",
                   "learner.head_hidden=[8]", "learner.batch_size=4", "learner.seq_len=4",
                   "learner.learning_starts=10000000", "learner.demo_episodes=4",
                   "learner.train_belief=true", "filter=projected", "filter.knowledge=uniform",
                   "method=normal")
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 200)
    rollout = Rollout(env, learner.policy)
    for _ in range(30):
        learner.update(rollout.step())
    batch = learner._sample()
    again = learner.windows.beliefs(batch)
    torch.testing.assert_close(again["belief_x"], batch["belief_x"], rtol=1e-5, atol=1e-6)
    K = learner.belief.update.filter.K_logits
    before = K.detach().clone()
    learner._gradient_step(batch)
    assert not torch.equal(before, K.detach()) and bool(torch.isfinite(K).all())


def test_drqn_refuses_to_train_a_belief_it_does_not_have():
    cfg = make_cfg("learner=drqn", "learner.train_belief=true", "filter=none", "method=normal")
    with pytest.raises(ValueError, match="train_belief.*filter=none"):
        make_learner(cfg, make_env(cfg, 4), 10)
