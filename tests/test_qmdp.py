"""Value iteration on the fetch MDP and the QMDP planner."""

import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict

from dbelief.domains.fetch import FetchEnv
from dbelief.rl.learners import QMDPPlanner
from dbelief.domains.fetch.planning import shortest_path_lengths, value_iteration
from dbelief.cli.train import train

from conftest import tiny

SIZES = {"x": 13, "y": 13, "l": 4}


def test_values_are_shortest_paths(fetch_map):
    # Undiscounted and deterministic: V = 120 + (steps with reward -1 replaced) - path length,
    # i.e. 122 - d before the grab (the grab and goal steps are not -1) and 101 - d after it.
    v = value_iteration(fetch_map, 200).max(-1).values
    d = shortest_path_lengths(fetch_map)
    free = fetch_map.tensors()["free"][..., None, None].expand_as(d)
    expected = torch.stack([122 - d[..., 0], 101 - d[..., 1]], -1)
    assert torch.isfinite(d[free]).all()
    assert torch.equal(v[free], expected[free])


def test_move_success_and_collision_rule(fetch_map):
    # Holding, just south of the target, facing North: V = 0.5 * 100 + 0.5 * (-1 + V) -> 99.
    slippery = dataclasses.replace(fetch_map, move_success=0.5)
    q = value_iteration(slippery, 200)
    assert q[1, 0, 0, 1, 2].item() == pytest.approx(99.0)
    # A collision ends the episode by default: Move into the west wall from (6, 0) is -10 ...
    q = value_iteration(fetch_map, 200)
    assert q[6, 0, 3, 0, 2].item() == -10.0
    # ... and otherwise costs -10 and the episode goes on from the same state.
    q = value_iteration(fetch_map, 200, collision_ends_episode=False)
    v = q.max(-1).values
    assert q[6, 0, 3, 0, 2].item() == pytest.approx(-10.0 + v[6, 0, 3, 0].item())
    with pytest.raises(ValueError, match="horizon"):
        value_iteration(fetch_map, 0)


def test_one_hot_belief_follows_a_shortest_path(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [6, 6, 0]}, batch_size=[1], return_state=True, seed=0)
    planner = QMDPPlanner(env_kwargs, SIZES, seed=0)
    td = env.reset()
    total, steps = 0.0, 0
    while True:
        s = td.get("state")
        td.set("belief_x", torch.nn.functional.one_hot(s.get("x"), 13).float())
        td.set("belief_y", torch.nn.functional.one_hot(s.get("y"), 13).float())
        td = planner.policy(td)
        td = env.step(td).get("next")
        total += td.get("reward").item()
        steps += 1
        if td.get("done").item():
            break
    assert td.get("success").item()
    assert (steps, total) == (33, 89.0)


def test_cell_belief_renormalized_over_free_cells(env_kwargs):
    planner = QMDPPlanner(env_kwargs, SIZES)
    bx = torch.zeros(2, 13)
    by = torch.zeros(2, 13)
    bx[0, 5], by[0, 5], by[0, 6] = 1.0, 0.5, 0.5  # row 5: (5, 5) is a wall, (5, 6) is free
    bx[1, 5], by[1, 0] = 1.0, 1.0                 # all mass on the wall (5, 0): uniform
    td = TensorDict({"belief_x": bx, "belief_y": by}, [2])
    b = planner.cell_belief(td)
    assert b[0, 5, 6].item() == 1.0 and b[0].sum().item() == pytest.approx(1.0)
    free = planner.free.bool()
    assert torch.allclose(b[1][free], torch.full((149,), 1 / 149, dtype=torch.float64))


def test_mls_acts_on_the_most_likely_cell(env_kwargs):
    qmdp = QMDPPlanner(env_kwargs, SIZES)
    mls = QMDPPlanner(env_kwargs, SIZES, rule="mls")
    # 60 % on (6, 0), 40 % on (6, 1), facing West: MLS reads Q at (6, 0) alone, QMDP the
    # 60/40 mixture of the two cells' Q (Move collides from (6, 0) only).
    bx, by = torch.zeros(1, 13), torch.zeros(1, 13)
    bx[0, 6], by[0, 0], by[0, 1] = 1.0, 0.6, 0.4
    td = TensorDict({"belief_x": bx, "belief_y": by, "heading": torch.tensor([3]),
                     "holding": torch.tensor([False])}, [1])
    q = mls.q_values(td)[0]
    assert torch.equal(q, mls.q[6, 0, 3, 0])
    expected = 0.6 * qmdp.q[6, 0, 3, 0] + 0.4 * qmdp.q[6, 1, 3, 0]
    assert torch.allclose(qmdp.q_values(td)[0], expected)
    with pytest.raises(ValueError, match="rule"):
        QMDPPlanner(env_kwargs, SIZES, rule="best")


def test_planner_config_errors(env_kwargs):
    with pytest.raises(ValueError, match="sizes"):
        QMDPPlanner(env_kwargs, {"x": 12, "y": 13, "l": 4})
    with pytest.raises(ValueError, match="env"):
        QMDPPlanner({"p": 0.3}, SIZES)


def test_qmdp_through_the_loop_without_training(tmp_path):
    # learner=qmdp declares train_episodes: 0, so train.episodes defaults to 0.
    metrics = train(tiny("learner=qmdp", "method=normal", "train.episodes=${learner.train_episodes}", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["learner"] == "qmdp" and record["train_episodes"] == 0
    assert record["train_updates"] == 0 and record["episodes"] == 20
    assert record == metrics
    assert (tmp_path / "checkpoint.pt").is_file()


def test_true_state_rule_is_the_fully_observable_optimum(tmp_path, env_kwargs):
    # Acting on the true cell with the MDP's Q never crashes and always delivers the object:
    # the bound every belief-based policy is measured against (the belief is deliberately wrong).
    metrics = train(tiny("learner=qmdp", "learner.rule=true_state", "method=normal",
                         "train.episodes=${learner.train_episodes}", tmp_path=tmp_path))
    assert metrics["success_rate"] == 1.0
    with pytest.raises(ValueError, match="rule must be one of"):
        QMDPPlanner(env_kwargs, SIZES, rule="oracle")
