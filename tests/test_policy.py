"""Learners as TorchRL policies: ``env.rollout`` and collectors take ``learner.policy``, the
exploration follows TorchRL's exploration type, and the one rollout path feeds the learners."""

import io

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.builders import make_env, make_learner
from dbelief.rl.learners.tabular import TabularQLearner
from dbelief.rl.rollout import RETURN_KEY, RandomPolicy, Rollout, episode_ends

from conftest import make_cfg

LEARNERS = {
    "tabular": [],
    "dqn": ["learner.hidden=[8]", "learner.batch_size=16", "learner.learning_starts=16",
            "learner.demo_episodes=2"],
    "qmdp": [],
}


def setup(name, B=4, *extra):
    cfg = make_cfg(f"learner={name}", *LEARNERS[name], *extra)
    env = make_env(cfg, B)
    return cfg, env, make_learner(cfg, env, total_episodes=100)


@pytest.mark.parametrize("name", LEARNERS)
def test_env_rollout_takes_the_policy(name):
    _, env, learner = setup(name)
    td = env.rollout(200, policy=learner.policy)  # stops at the first done, as TorchRL does
    assert td.batch_size[0] == 4 and 1 <= td.batch_size[1] <= 200
    assert td["next", "done"][:, -1].any() or td.batch_size[1] == 200
    td = env.rollout(30, policy=learner.policy, break_when_any_done=False)
    assert td.batch_size == (4, 30)
    assert td["action"].dtype == torch.int64 and ((td["action"] >= 0) & (td["action"] < 4)).all()
    assert torch.allclose(td["next", "belief_x"].sum(-1), torch.ones(4, 30), atol=1e-5)


@pytest.mark.parametrize("name", LEARNERS)
def test_collector_batches_train_the_learner(name):
    cfg, env, learner = setup(name)
    collector = Collector(make_env(cfg, 4), learner.policy, frames_per_batch=40, total_frames=80,
                          auto_register_policy_transforms=False)
    frames = 0
    for batch in collector:
        assert batch.batch_size == (4, 10)
        frames += batch.numel()
        for t in range(batch.batch_size[1]):  # the transitions as the loop hands them over
            learner.update(batch[:, t])
    collector.shutdown()
    assert frames == 80
    if name == "tabular":
        assert learner.updates == 20 and learner.table_size > 0
        assert bool((learner.q[: learner.table_size] != 0).any())
    elif name == "dqn":
        assert learner.stored == 80 and learner.updates > 0
    else:
        assert learner.updates == 0  # a planner does not learn


def test_exploration_type_turns_exploration_off():
    # ε = 1: exploring, every action is uniform; with exploration off, the table's argmax.
    env = make_env(make_cfg(), 64)
    learner = TabularQLearner(model=env.base_env.model, epsilon_start=1.0, epsilon_end=1.0,
                              total_episodes=10)
    td = env.reset()
    rows = learner.index.add(learner.digits(td))
    assert int(rows.max()) < learner.q.shape[0]  # the first table holds 1,024 rows
    learner.q[rows] = torch.tensor([0.0, 0.0, 0.0, 5.0])  # Grab is best everywhere
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = learner.policy(td.clone())
    assert (greedy["action"] == 3).all()
    assert torch.equal(greedy["action_value"][:, 3], torch.full((64,), 5.0))
    assert torch.equal(greedy["table_row"], rows) and torch.equal(greedy["table_key"], learner.digits(td))
    explored = learner.policy(td.clone())["action"]  # no exploration type set: TorchRL explores
    assert set(explored.tolist()) == {0, 1, 2, 3}


def test_tabular_update_does_not_trust_stale_table_entries():
    """The actor leaves its key and row in the tensordict, and a root tensordict carries the
    previous step's entries forward. A loop that sets the action by other means leaves those
    stale entries in the transition: the update must still be the one its own key gives."""
    cfg = make_cfg()
    env = make_env(cfg, 8)
    trusting, fresh = (make_learner(cfg, env, 100) for _ in range(2))
    td = env.reset()
    trusting.policy(td)  # leaves table_key / table_row of this first step in td
    g = torch.Generator().manual_seed(0)
    for _ in range(40):
        td.set("action", torch.randint(4, (8,), generator=g))  # not the policy's action
        transition, td = env.step_and_maybe_reset(td)
        trusting.update(transition)
        fresh.update(transition.exclude("table_key", "table_row"))
    assert len(trusting.index) == len(fresh.index) > 0
    assert torch.equal(trusting.q, fresh.q)


def test_tabular_policy_rows_are_reused_as_the_plain_update_would():
    """Whatever the policy looked up (and left in the transition) the update gives what it
    gives on a transition without those entries."""
    cfg = make_cfg()
    a, b = (make_learner(cfg, make_env(cfg, 8), 100) for _ in range(2))
    ra, rb = Rollout(make_env(cfg, 8), a.policy), Rollout(make_env(cfg, 8), b.policy)
    for _ in range(40):
        a.update(ra.step())
        b.update(rb.step().exclude("table_key", "table_row"))
    assert torch.equal(a.q, b.q) and a.table_size == b.table_size


class DictIndex:
    """A key index of Python dicts: the :class:`~dbelief.rl.learners.tabular.KeyIndex`
    interface, to show that the table's lookup can be swapped."""

    def __init__(self):
        self.rows = {}

    def lookup(self, digits):
        return torch.tensor([self.rows.get(tuple(r), -1) for r in digits.tolist()], dtype=torch.long)

    def add(self, digits):
        for r in digits.tolist():
            self.rows.setdefault(tuple(r), len(self.rows))
        return self.lookup(digits)

    def __len__(self):
        return len(self.rows)

    def nbytes(self):
        return 0

    def state_dict(self):
        return {"rows": dict(self.rows)}

    def load_state_dict(self, state):
        self.rows = dict(state["rows"])


def test_key_index_can_be_swapped():
    class DictTabular(TabularQLearner):
        def make_index(self, n_digits, base):
            return DictIndex()

    env = [make_env(make_cfg(), 8) for _ in range(2)]
    model = env[0].base_env.model
    learners = [TabularQLearner(model=model, total_episodes=100), DictTabular(model=model, total_episodes=100)]
    rollouts = [Rollout(e, learner.policy) for e, learner in zip(env, learners)]
    for _ in range(30):
        for rollout, learner in zip(rollouts, learners):
            learner.update(rollout.step())
    (a, b) = learners
    assert isinstance(b.index, DictIndex) and len(a.index) == len(b.index) > 0
    # the same keys with the same values (rows are numbered in another order within a step)
    keys = torch.tensor(list(b.index.rows))
    assert torch.equal(a.q[a.index.lookup(keys)], b.q[b.index.lookup(keys)])
    assert bool((b.q != 0).any())


def test_episode_returns_over_a_rollout():
    """TorchRL's RewardSum on make_env's env: ("next", "episode_reward") at the end of each
    episode is its return, and the running one restarts from 0."""
    # From (6, 0) facing West every Move is a collision (-10, the episode ends); Turn costs -1.
    env = make_env(make_cfg("env.start=[6,0,3]", "env.max_steps=3"), 2, start=[6, 0, 3])

    class Fixed(RandomPolicy):
        def forward(self, td):
            return td.set("action", torch.tensor([2, 0]))  # env 0: Move, env 1: turn left

    rollout = Rollout(env, Fixed(4, torch.Generator()))
    ended = []
    for _ in range(3):
        done, returns, success = episode_ends(rollout.step())
        ended += [(i, float(returns[i])) for i in done.nonzero().flatten().tolist()]
        assert not success.any()
    # env 0 crashes at every step; env 1 is truncated after its third turn
    assert ended == [(0, -10.0), (0, -10.0), (0, -10.0), (1, -3.0)]
    assert rollout.td[RETURN_KEY].flatten().tolist() == [0.0, 0.0]


def test_the_loop_counts_hand_summed_returns():
    """The training loop's counted returns (read from RewardSum's entry) equal the rewards
    summed by hand over each episode, on a random rollout with many resets (both env paths)."""
    from types import SimpleNamespace

    from tensordict import TensorDict

    from dbelief.runtime.loop import LoopState, TrainingLoop

    for fast in (True, False):
        B = 6
        env = make_env(make_cfg("method=normal", "env.max_steps=7"), B, seed=3, fast_reset=fast)
        loop = TrainingLoop.__new__(TrainingLoop)  # only the counting is exercised
        loop.budget = SimpleNamespace(episodes=10**6)
        loop.learner = SimpleNamespace(set_progress=lambda episodes: None)
        st = LoopState(td=TensorDict({}, batch_size=[B]))
        rollout = Rollout(env, RandomPolicy(4, torch.Generator().manual_seed(0)))
        running, expected = torch.zeros(B, dtype=torch.float64), []
        for _ in range(40):
            transition = rollout.step()
            running += transition["next", "reward"].reshape(B).double()
            done = transition["next", "done"].reshape(B)
            expected += running[done].tolist()
            running[done] = 0.0
            loop._count(st, transition)
        assert st.episodes == len(expected) > 20
        assert st.window_returns.double().tolist() == pytest.approx(expected, abs=1e-4)


def test_dqn_buffers_round_trip_through_weights_only_checkpoints():
    cfg, env, learner = setup("dqn", 8, "learner.buffer_size=100")
    rollout = Rollout(env, learner.policy)
    for _ in range(20):  # 160 transitions: the agent's buffer wraps
        learner.update(rollout.step())
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    other = make_learner(cfg, env, total_episodes=100)
    other.load_state_dict(state)
    assert len(other.buffer) == len(learner.buffer) == 100
    assert len(other.demo_buffer) == len(learner.demo_buffer) > 0
    assert torch.equal(other.buffer[:]["belief_x"], learner.buffer[:]["belief_x"])
    torch.manual_seed(5)
    a = learner._sample()
    torch.manual_seed(5)
    b = other._sample()
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["next", "reward"], b["next", "reward"])
    # the next writes land at the same place
    transition = rollout.step()
    learner.update(transition)
    other.update(transition.clone())
    assert torch.equal(other.buffer[:]["action"], learner.buffer[:]["action"])
    small = make_learner(make_cfg("learner=dqn", *LEARNERS["dqn"], "learner.buffer_size=50"),
                         env, total_episodes=100)
    with pytest.raises(ValueError, match="buffer_size"):
        small.load_state_dict(state)


@pytest.mark.slow
def test_tabular_adds_unseen_keys_from_the_lookup_probe_as_an_index_without_one_would():
    """The learner keeps the probe stops of its last lookup, so that the update adds the keys
    the actor found unseen without searching for them again, and the actor does not look up
    again a key that was unseen when the index has not changed since; the Q-table, its keys and
    the actions are those of an index that only has ``lookup`` and ``add``."""
    from dbelief.rl.qtable import DigitKeyTable

    class PlainIndex(DigitKeyTable):
        probe_digits = None  # the learner falls back to lookup / add

    class Plain(TabularQLearner):
        def make_index(self, n_digits, base):
            return PlainIndex(n_digits, base=base)

    envs = [make_env(make_cfg(), 64) for _ in range(2)]
    model = envs[0].base_env.model
    learners = [TabularQLearner(model=model, total_episodes=200), Plain(model=model, total_episodes=200)]
    rollouts = [Rollout(env, learner.policy) for env, learner in zip(envs, learners)]
    trusted = []
    insert = learners[0].index.insert
    learners[0].index.insert = lambda w, probe=None: trusted.append(
        probe is not None and probe[2] == learners[0].index.version) or insert(w, probe)
    for step in range(40):
        actions = []
        for rollout, learner in zip(rollouts, learners):
            learner.set_progress(step)
            transition = rollout.step()
            learner.update(transition)
            actions.append(transition["action"])
        assert torch.equal(*actions)
    (a, b) = learners
    assert len(a.index) == len(b.index) > 0 and torch.equal(a.index.keys(), b.index.keys())
    assert torch.equal(a.q, b.q)
    assert len(trusted) >= 30 and all(trusted[1:])
