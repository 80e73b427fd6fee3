"""BeliefEnv's auto-reset on the done envs' rows against TorchRL's generic path, and
FetchEnv.reset_envs against a full reset."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, RewardSum, StepCounter, TransformedEnv

from dbelief.domains.fetch.env import FetchEnv
from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.belief_env import BeliefEnv, put_rows
from dbelief.rl.rollout import Rollout

from conftest import make_cfg


def assert_same(a, b, where):
    """Equal entry for entry: integers and flags exactly, floats to 1e-6 (the two paths compute
    the reset beliefs on different batch sizes, which a matrix kernel may round differently)."""
    assert set(a.keys(True, True)) == set(b.keys(True, True)), where
    for k in a.keys(True, True):
        x, y = a.get(k), b.get(k)
        assert x.dtype == y.dtype and x.shape == y.shape, (where, k)
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=0, atol=1e-6, msg=lambda m: f"{where} {k}: {m}")
        else:
            assert torch.equal(x, y), (where, k)


@pytest.mark.parametrize("overrides,return_state", [
    (["method=proposed"], False),
    (["method=normal", "env.max_steps=5"], True),  # truncations and many resets
    (["method=normal", "filter=projected"], False),
    (["method=normal", "filter=exact"], False),
])
@pytest.mark.slow
def test_row_reset_equals_torchrl_generic_path(overrides, return_state):
    """The same transitions and running tensordicts, entry for entry, as TorchRL's own
    ``step`` and ``maybe_reset`` on a plain ``TransformedEnv`` of the same env and transform;
    with the tabular policy, whose extra root entries are carried and zeroed in the reset rows."""
    cfg = make_cfg(*overrides)
    fast = make_env(cfg, 24, return_state=return_state)
    ref = make_env(cfg, 24, return_state=return_state)
    # TorchRL's plain form of the same env: the domain's env under Compose(RewardSum, belief)
    generic = TransformedEnv(ref.base_env.base_env, Compose(RewardSum(), ref.transform.clone()))
    assert isinstance(fast, BeliefEnv) and not isinstance(generic, BeliefEnv)
    learners = [make_learner(cfg, e, 1000) for e in (fast, generic)]
    rf, rg = Rollout(fast, learners[0].policy), Rollout(generic, learners[1].policy)
    assert_same(rf.td, rg.td, "reset")
    resets = 0
    for t in range(120):
        a, b = rf.step(), rg.step()
        resets += int(a["next", "done"].sum())
        assert_same(a, b, t)
        assert_same(rf.td, rg.td, t)
        learners[0].update(a)
        learners[1].update(b)
    assert resets > 10
    assert torch.equal(learners[0].q, learners[1].q)


def test_row_reset_keeps_the_transition_next():
    """The reset rows are new tensors: the transition keeps the observation that ended the
    episode."""
    env = make_env(make_cfg("method=proposed", "env.start=[6,0,3]"), 4)
    td = env.reset()
    td["action"] = torch.tensor([2, 0, 0, 0])  # env 0 crashes into the west wall
    stepped, nxt = env.step_and_maybe_reset(td)
    assert stepped["next", "done"].squeeze(-1).tolist() == [True, False, False, False]
    kept = stepped["next"].clone()
    assert not nxt["done"].any()
    assert_same(stepped["next"], kept, "next")
    assert nxt["action"].tolist() == [0, 0, 0, 0]  # the reset row's is 0, as TorchRL pads it


def test_appended_transform_takes_the_generic_path():
    env = make_env(make_cfg("method=normal", "env.max_steps=3"), 8)
    env.append_transform(StepCounter())
    assert env.row_path_transform() is None
    td = env.reset()
    for _ in range(5):
        td["action"] = torch.zeros(8, dtype=torch.long)
        _, td = env.step_and_maybe_reset(td)
    assert (td["step_count"] <= 3).all()


@pytest.mark.parametrize("start", ["hall", [6, 0, 3]])
def test_reset_envs_rows_equal_a_full_reset(fetch_map, start):
    """``reset_envs(idx)`` makes the full reset's draws, so the reset rows are those a full
    reset from the same generator state gives, and the other envs keep their state."""
    from omegaconf import OmegaConf
    from dbelief.runtime.paths import CONF_DIR

    kw = {**OmegaConf.load(CONF_DIR / "env" / "fetch.yaml"), "start": start}
    kw.pop("_target_", None)
    a, b = (FetchEnv(**kw, batch_size=[16], seed=3, return_state=True) for _ in range(2))
    for env in (a, b):
        env.reset()
        env.step(TensorDict({"action": torch.full((16,), 2)}, batch_size=[16]))
    before = a.state()
    idx = torch.tensor([1, 4, 5, 15])
    rows = a.reset_envs(idx)
    full = b.reset_envs()
    assert_same(rows, full[idx], "rows")
    keep = torch.ones(16, dtype=torch.bool).index_fill_(0, idx, False)
    after = a.state()
    for k in ("x", "y", "d", "h", "t", "obs_x", "obs_y", "obs_l"):
        assert torch.equal(after[k][keep], before[k][keep]), k
        assert torch.equal(after[k][idx], b.state()[k][idx]), k
    assert torch.equal(a.rng.get_state(), b.rng.get_state())


def test_put_rows_pads_and_adds():
    td = TensorDict({"a": torch.arange(4.0), "n": TensorDict({"b": torch.ones(4, 2, dtype=torch.long)}, [4])}, [4])
    rows = TensorDict({"a": torch.tensor([9.0]), "c": torch.tensor([True])}, [1])
    a_before = td["a"]
    out = put_rows(td, torch.tensor([2]), rows)
    assert out["a"].tolist() == [0.0, 1.0, 9.0, 3.0] and a_before.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert out["n", "b"][:, 0].tolist() == [1, 1, 0, 1]
    assert out["c"].tolist() == [False, False, True, False]


def test_read_state_stacks_the_belief_keys():
    """read_state gives back the state write_state wrote (the belief keys, stacked and
    zero-padded), and follows an entry that is replaced."""
    env = make_env(make_cfg("method=proposed"), 8)
    t = env.transform
    td = env.reset()
    state = t.read_state(td)
    assert state.shape == (8, 3, 13) and (state[:, 2, 4:] == 0).all()
    assert torch.equal(state, t.update.filter.stack({a: td[f"belief_{a}"] for a in t.attributes}))
    td["belief_x"] = td["belief_x"].clone()
    assert torch.equal(t.read_state(td), state)
    td["belief_y"] = torch.full_like(td["belief_y"], 1 / 13)
    assert torch.equal(t.read_state(td)[:, 1, :13], td["belief_y"])


def test_step_and_maybe_reset_writes_the_beliefs_and_keeps_a_preset_next():
    """``step_and_maybe_reset`` writes the beliefs into the transition's ``"next"``; an input
    with a preset ``"next"`` keeps the preset's extra entries."""
    env = make_env(make_cfg("method=normal"), 6)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.randint(4, (6,))
        transition, td = env.step_and_maybe_reset(td)
        assert "belief_x" in transition["next"].keys() and "belief_x" in td.keys()
    td["action"] = torch.randint(4, (6,))
    td["next"] = TensorDict({"extra": torch.ones(6)}, batch_size=[6])
    transition, td = env.step_and_maybe_reset(td)
    assert torch.equal(transition["next", "extra"], torch.ones(6))
