"""Training metrics of a learner that plays demonstrations: metrics.csv, the
progress bar and the loop state keep the demonstrator's episodes apart from the learner's."""

import csv
import math
from types import SimpleNamespace

import torch
import pytest
from tensordict import TensorDict

from dbelief.runtime.loop import DEMO_FIELDS, METRIC_FIELDS, LoopState, TrainingLoop
from dbelief.cli.train import train

from conftest import tiny

DQN = ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32", "learner.buffer_size=300",
       "learner.learning_starts=64", "learner.demo_episodes=45", "env.max_steps=40",
       "train.episodes=100", "train.log_interval=20"]


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_dqn_metrics_keep_demonstrations_apart(tmp_path):
    train(tiny(*DQN, tmp_path=tmp_path))
    table = rows(tmp_path / "metrics.csv")
    header = list(table[0])
    assert header[:len(METRIC_FIELDS) + len(DEMO_FIELDS)] == METRIC_FIELDS + DEMO_FIELDS
    episodes = [int(r["episodes"]) for r in table]
    demos = [int(r["demo_episodes"]) for r in table]
    assert demos == sorted(demos) and all(d <= e for d, e in zip(demos, episodes))
    assert demos[-1] == 45 == int(table[-1]["demo_episodes_played"])  # every one was played out
    # The first 45 episodes to end are all demonstrations (each env takes the next one when
    # its episode ends until 45 have started), so the first row has none of the learner's own.
    first, last = table[0], table[-1]
    assert int(first["episodes"]) == int(first["demo_episodes"]) < 45
    assert math.isnan(float(first["success_rate"])) and math.isnan(float(first["mean_return"]))
    assert not math.isnan(float(first["demo_mean_return"]))
    # After the last demonstration, an interval holds only the learner's own episodes.
    assert math.isnan(float(last["demo_mean_return"])) and not math.isnan(float(last["mean_return"]))


@pytest.mark.slow
def test_learner_without_demonstrations_has_no_demo_columns(tmp_path):
    train(tiny("method=normal", "train.episodes=20", tmp_path=tmp_path))
    table = rows(tmp_path / "metrics.csv")
    assert not set(DEMO_FIELDS) & set(table[0])
    assert all(not math.isnan(float(r["success_rate"])) for r in table)


def test_progress_bar_shows_the_learners_own_success():
    loop = TrainingLoop.__new__(TrainingLoop)  # only postfix is exercised
    loop.learner = SimpleNamespace(demonstrates=True)
    st = LoopState(td=TensorDict({}, batch_size=[2]), demo_episodes=12)
    assert loop.postfix(st) == {"success": "n/a", "demos": "12"}
    st.recent = torch.tensor([1.0, 0.0, 0.0, 1.0])
    assert loop.postfix(st) == {"success": "0.500", "demos": "12"}
    loop.learner = SimpleNamespace(demonstrates=False)
    assert loop.postfix(st) == {"success": "0.500"}


def test_loop_state_from_a_checkpoint_without_demo_fields():
    """A checkpoint written before the demonstration bookkeeping resumes with none counted."""
    st = LoopState(td=TensorDict({"x": torch.zeros(2)}, batch_size=[2]),
                   window_returns=torch.tensor([1.0, 2.0]),
                   window_success=torch.tensor([True, False]))
    old = st.to_dict()
    del old["window_demo"], old["demo_episodes"]
    back = LoopState.from_dict(old, 2, "cpu")
    assert back.demo_episodes == 0 and back.window_demo.tolist() == [False, False]


def test_loop_state_from_a_checkpoint_with_its_returns_beside_the_tensordict():
    """A checkpoint from before the env counted returns (TorchRL's RewardSum) kept them as
    "ep_return" (B,): they become the tensordict's "episode_reward" (B, 1), where the env
    continues them."""
    st = LoopState(td=TensorDict({"x": torch.zeros(2)}, batch_size=[2]))
    old = {**st.to_dict(), "ep_return": torch.tensor([-3.0, -12.0])}
    back = LoopState.from_dict(old, 2, "cpu")
    assert back.td["episode_reward"].tolist() == [[-3.0], [-12.0]]
    new = LoopState.from_dict(back.to_dict(), 2, "cpu")
    assert torch.equal(new.td["episode_reward"], back.td["episode_reward"]) and "ep_return" not in back.to_dict()
