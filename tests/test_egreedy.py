"""The one ε-greedy (issue 21): TorchRL's ``EGreedyModule`` drawing from the project's own
generator (:class:`~dbelief.rl.learners.base.SeededEGreedy`), in the tabular learner's policy
and the fit's behaviour policy."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dbelief.rl.learners.base import SeededEGreedy
from dbelief.rl.learners.tabular import TabularQLearner
from dbelief.rl.trajectories import BehaviourPolicy

N = 4


def actions(B=64, value=0):
    return TensorDict({"action": torch.full((B,), value, dtype=torch.long)}, batch_size=[B])


def test_draws_only_from_its_generator():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    gen = torch.Generator().manual_seed(7)
    out = SeededEGreedy(Categorical(N), 0.5, generator=gen)(actions())["action"]
    # the global generator is where it was: nothing else's draws change
    assert torch.equal(torch.get_rng_state(), before)
    # TorchRL's draws, in TorchRL's order (the coins, then the random actions), from gen alone
    ref = torch.Generator().manual_seed(7)
    coin = torch.rand(64, generator=ref) < 0.5
    rand = torch.randint(0, N, (64,), generator=ref)
    assert torch.equal(out, torch.where(coin, rand, torch.zeros(64, dtype=torch.long)))
    assert torch.equal(gen.get_state(), ref.get_state())
    # the same seed gives the same actions, whatever the global generator holds
    torch.manual_seed(999)
    again = SeededEGreedy(Categorical(N), 0.5, generator=torch.Generator().manual_seed(7))(actions())
    assert torch.equal(again["action"], out)


def test_epsilon_zero_keeps_the_actions_and_one_draws_uniformly_within_the_spec():
    td = actions(B=8, value=3)
    assert SeededEGreedy(Categorical(N), 0.0, generator=torch.Generator())(td)["action"].tolist() == [3] * 8
    B = 40_000
    a = SeededEGreedy(Categorical(N), 1.0, generator=torch.Generator().manual_seed(0))(actions(B, value=0))["action"]
    assert a.dtype == torch.long and int(a.min()) == 0 and int(a.max()) == N - 1
    # uniform: each action 1/4 of the time (4 standard errors: sqrt(p(1-p)/B) ≈ 0.0022)
    freq = torch.bincount(a, minlength=N).double() / B
    assert torch.all((freq - 1 / N).abs() < 4 * (0.25 * 0.75 / B) ** 0.5), freq


def test_off_under_deterministic_exploration():
    gen = torch.Generator().manual_seed(1)
    module = SeededEGreedy(Categorical(N), 1.0, generator=gen)
    state = gen.get_state()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert module(actions(value=2))["action"].tolist() == [2] * 64
    assert torch.equal(gen.get_state(), state)  # no draw was made
    with set_exploration_type(ExplorationType.RANDOM):
        assert (module(actions(value=2))["action"] != 2).any()


def test_epsilon_schedules_and_errors():
    module = SeededEGreedy(Categorical(N), 1.0, 0.2, annealing_num_steps=4, generator=torch.Generator())
    module.step(2)  # TorchRL's linear annealing per call
    assert float(module.eps) == pytest.approx(0.6)
    module.set_eps(0.05)
    assert float(module.eps) == pytest.approx(0.05)
    constant = SeededEGreedy(Categorical(N), 0.3, generator=torch.Generator())
    constant.step(10)
    assert float(constant.eps) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="eps_init must be in"):
        SeededEGreedy(Categorical(N), 1.5, generator=torch.Generator())
    with pytest.raises(ValueError, match="epsilon must be in"):
        module.set_eps(-0.1)
    with pytest.raises(TypeError, match="generator"):
        SeededEGreedy(Categorical(N), 0.3, generator=0)


def test_tabular_epsilon_follows_its_schedule_and_checkpoint():
    sizes = {"x": 3, "y": 3}
    learner = TabularQLearner(sizes=sizes, n_actions=N, total_episodes=100, epsilon_start=1.0,
                              epsilon_end=0.0, epsilon_fraction=0.5, seed=0)
    assert isinstance(learner.policy[-1], SeededEGreedy) and learner.policy[-1].generator is learner.rng
    learner.set_progress(25)
    assert float(learner.explore.eps) == pytest.approx(0.5) == learner.eps
    state = learner.state_dict()
    other = TabularQLearner(sizes=sizes, n_actions=N, total_episodes=100, epsilon_start=1.0,
                            epsilon_end=0.0, epsilon_fraction=0.5, seed=5)
    other.load_state_dict(state)
    assert float(other.explore.eps) == pytest.approx(0.5)
    assert torch.equal(other.rng.get_state(), learner.rng.get_state())
    td = TensorDict({"belief_x": torch.full((16, 3), 1 / 3), "belief_y": torch.full((16, 3), 1 / 3)},
                    batch_size=[16])
    assert torch.equal(learner.policy(td.clone())["action"], other.policy(td.clone())["action"])
    # evaluation: the ε-greedy step draws nothing, only the actor's tie-breaking noise (16, 4)
    ref = torch.Generator()
    ref.set_state(learner.rng.get_state())
    torch.rand((16, N), generator=ref)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        learner.policy(td.clone())
    assert torch.equal(learner.rng.get_state(), ref.get_state())


class Always(torch.nn.Module):
    """Writes action 1; counts whether it ran with exploration off."""

    in_keys, out_keys = [], ["action"]

    def forward(self, td):
        from dbelief.rl.learners.base import exploring

        self.explored = exploring()
        return td.set("action", torch.ones(td.batch_size, dtype=torch.long))


@pytest.mark.parametrize("kind", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_behaviour_policy_explores_whatever_the_exploration_type(kind):
    base = Always()
    policy = BehaviourPolicy(base, 0.5, N, torch.Generator().manual_seed(2))
    with set_exploration_type(kind):
        a = policy(TensorDict({}, batch_size=[200]))["action"]
    assert base.explored is False  # the base policy is greedy
    ref = torch.Generator().manual_seed(2)
    coin = torch.rand(200, generator=ref) < 0.5
    rand = torch.randint(0, N, (200,), generator=ref)
    assert torch.equal(a, torch.where(coin, rand, torch.ones(200, dtype=torch.long)))
    with pytest.raises(ValueError, match="epsilon must be in"):
        BehaviourPolicy(base, 1.2, N, torch.Generator())
