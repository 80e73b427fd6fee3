"""train.select: the greedy policy validated on held-out episodes, the best one kept for the
final evaluation (dbelief.runtime.selection, docs/model.md §7g)."""

import csv
import json

import pytest
import torch

from dbelief.cli.evaluate import reevaluate
from dbelief.cli.train import train
from dbelief.rl.builders import make_env, make_learner
from dbelief.runtime.checkpoint import load_checkpoint
from dbelief.runtime.saved_run import SavedRun
from dbelief.runtime import selection
from dbelief.runtime.selection import PolicySelector, selector_from_cfg

from conftest import TINY, make_cfg, tiny
from test_dqn import SMALL

SELECT = ["train.select.every=20", "train.select.episodes=10"]
# seed 5: its validations (at 21, 40, 60 episodes) choose the policy at 21, not the last one
DQN = [*SMALL, "learner.demo_episodes=8", "learner.demo_margin=0.8", "method=normal", "seed=5"]


def rows(path):
    return list(csv.DictReader(open(path / "validation.csv")))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same tiny DQN run with and without train.select."""
    out = {}
    for name, extra in (("plain", []), ("select", SELECT)):
        path = tmp_path_factory.mktemp(name)
        train(tiny(*DQN, *extra, tmp_path=path))
        out[name] = path
    return out


@pytest.mark.slow
def test_validations_come_on_schedule_and_the_best_is_evaluated(runs):
    path = runs["select"]
    table = rows(path)
    episodes = [int(r["episodes"]) for r in table]
    # every 20 episodes (counted when an episode ends, so at or just after), and at the end
    assert len(episodes) == 3 and episodes[-1] == 60
    assert all(20 * (i + 1) <= e < 20 * (i + 1) + 8 for i, e in enumerate(episodes[:-1]))
    values = [float(r["mean_return"]) for r in table]
    record = json.loads((path / "eval.json").read_text())
    best = values.index(max(values))  # the earliest of equals
    assert record["selected_at_episode"] == episodes[best]
    assert record["selected_validation_value"] == pytest.approx(values[best])
    assert record["last_validation_value"] == pytest.approx(values[-1])
    assert record["validations"] == 3 and record["select_metric"] == "mean_return"
    assert [int(r["best_so_far"]) for r in table][0] == 1
    # python -m dbelief.evaluate reads the kept policy: the run's own figures again; with
    # train.select.every=null, the last policy: the run without selection's figures
    keys = ("mean_return", "success_rate", "mean_length")
    again = reevaluate(path, out=None)
    assert {k: again[k] for k in keys} == {k: record[k] for k in keys}
    last = reevaluate(path, ["train.select.every=null"], out=None)
    plain = json.loads((runs["plain"] / "eval.json").read_text())
    assert {k: last[k] for k in keys} == {k: plain[k] for k in keys}
    # ... which are other networks: the kept one (episode 21) and the last
    ckpt = load_checkpoint(path / "checkpoint.pt")
    kept = ckpt["select"]["best_policy"]["value_network"]
    env = make_env(SavedRun(path).cfg, 2)
    for overrides, expected in (((), "kept"), (("train.select.every=null",), "last")):
        net = SavedRun(path, overrides).learner(env).policy_state()["value_network"]
        same = all(torch.equal(net[k], kept[k]) for k in kept)
        assert same == (expected == "kept")


@pytest.mark.slow
def test_selection_leaves_the_training_as_it_is(runs):
    """The global generators are left alone: the same updates, the same last networks."""
    a = load_checkpoint(runs["plain"] / "checkpoint.pt")["learner"]["loss_module"]
    b = load_checkpoint(runs["select"] / "checkpoint.pt")["learner"]["loss_module"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (runs["plain"] / "metrics.csv").read_text().count("\n") == (
        runs["select"] / "metrics.csv").read_text().count("\n")
    assert not (runs["plain"] / "validation.csv").exists()
    assert "selected_at_episode" not in json.loads((runs["plain"] / "eval.json").read_text())


def test_the_same_policy_meets_the_same_episodes_and_the_best_is_restored():
    cfg = tiny(*DQN, *SELECT)
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 60)
    selector = selector_from_cfg(cfg, learner)
    first = selector.validate(learner, 20)
    assert selector.validate(learner, 40) == first  # the same episodes each time
    assert selector.best_episodes == 20  # the earliest of equals
    kept = {k: v.clone() for k, v in learner.net.state_dict().items()}
    with torch.no_grad():
        for p in learner.net.parameters():
            p.add_(1.0)
    selector.restore(learner)
    assert all(torch.equal(kept[k], v) for k, v in learner.net.state_dict().items())
    # the loss module's parameters are the actor's tensors, so they are restored too
    by_name = dict(zip(kept, learner.loss.value_network_params.values(True, True)))
    assert all(torch.equal(kept[k], v) for k, v in by_name.items())


@pytest.mark.parametrize("learner_name", ["dqn", "tabular"])
def test_a_validation_leaves_every_generator_as_it_was(learner_name):
    """The tabular policy breaks ties with the learner's generator even when greedy: a
    validation must put it (and the global ones) back, or training would change."""
    extra = DQN if learner_name == "dqn" else ["learner=tabular", "seed=1"]
    cfg = tiny(*extra, *SELECT)
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 60)
    own = [g.get_state() for g in learner.generators()]
    assert own  # the learner's rng at least
    cpu = torch.get_rng_state()
    selector_from_cfg(cfg, learner).validate(learner, 20)
    assert torch.equal(torch.get_rng_state(), cpu)
    assert all(torch.equal(g.get_state(), s) for g, s in zip(learner.generators(), own))


@pytest.mark.slow
def test_a_tabular_run_trains_the_same_with_selection(tmp_path):
    out = {}
    for name, extra in (("plain", []), ("select", SELECT)):
        train(tiny("learner=tabular", "seed=1", *extra, tmp_path=tmp_path / name))
        out[name] = load_checkpoint(tmp_path / name / "checkpoint.pt")["learner"]
    assert torch.equal(out["plain"]["q"], out["select"]["q"])
    assert torch.equal(out["plain"]["rng"], out["select"]["rng"])
    record = json.loads((tmp_path / "select" / "eval.json").read_text())
    plain = json.loads((tmp_path / "plain" / "eval.json").read_text())
    # the kept table (episode 20 of 60 here) is evaluated, and evaluated again by
    # python -m dbelief.evaluate; the learner's schedules are those of the end of training
    assert record["selected_at_episode"] == 20 and record["final_epsilon"] == plain["final_epsilon"]
    keys = ("mean_return", "success_rate", "mean_length")
    assert {k: reevaluate(tmp_path / "select", out=None)[k] for k in keys} == {k: record[k] for k in keys}


def test_a_better_policy_later_is_kept(monkeypatch):
    cfg = tiny(*DQN, *SELECT)
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 60)
    selector = selector_from_cfg(cfg, learner)
    values = iter([1.0, 3.0, 2.0])
    monkeypatch.setattr(selection, "evaluate", lambda env, policy, episodes: {"mean_return": next(values)})
    for ep in (20, 40, 60):
        with torch.no_grad():
            learner.net.mlp[-1].bias.fill_(ep)   # a policy that tells the copies apart
        selector.validate(learner, ep)
    assert selector.best_episodes == 40 and selector.best_value == 3.0
    assert [h[0] for h in selector.history] == [20, 40, 60]
    selector.restore(learner)
    assert torch.all(learner.net.mlp[-1].bias == 40)
    assert selector.next_at == 80


@pytest.mark.slow
def test_an_interrupted_run_with_selection_resumed_is_the_uninterrupted_one(tmp_path):
    from test_ux_resume import command
    run = [*TINY, *DQN, *SELECT]
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    assert command(*run, f"output_dir={whole}") is not None
    assert command(*run, "train.episodes_per_session=30", f"output_dir={stopped}") is None
    assert command(f"train.resume={stopped}", "train.episodes_per_session=1000") is not None
    assert (stopped / "eval.json").read_text() == (whole / "eval.json").read_text()
    assert (stopped / "validation.csv").read_text() == (whole / "validation.csv").read_text()


@pytest.mark.parametrize("override, match", [
    ("train.select.every=0", "train.select.every must be"),
    ("train.select.episodes=0", "train.select.episodes must be"),
    ("train.select.metric=best", "train.select.metric must be one of"),
    ("train.select.metric=mean_discounted_return", "needs an env with a discount below 1"),
    ("train.select.every=true", "train.select.every must be an integer >= 1, got True"),
    ("train.select=500", "train.select must hold every, episodes, seed_offset and metric"),
    ("train.select.seed_offset=1000003", "would validate on the evaluation episodes"),
    ("train.select.seed_offset=0", "would validate on the training episodes"),
])
def test_bad_select_settings_are_one_line_before_the_run_dir(override, match, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        train(tiny(*DQN, *SELECT, override, tmp_path=run))
    assert not run.exists()


def test_auto_maximizes_the_discounted_return_where_the_env_discounts():
    cfg = make_cfg(*TINY, "env=rocksample", "env.instance=7_8", *DQN, *SELECT, "learner.gamma=0.95")
    env = make_env(cfg, 4)
    assert selector_from_cfg(cfg, make_learner(cfg, env, 60)).metric == "mean_discounted_return"
    assert selector_from_cfg(make_cfg(*TINY, *DQN), None) is None  # off by default


def test_a_checkpoint_that_chose_by_another_metric_is_refused():
    cfg = tiny(*DQN, *SELECT)
    env = make_env(cfg, 8)
    learner = make_learner(cfg, env, 60)
    mine = selector_from_cfg(cfg, learner)
    other = PolicySelector(mine.env, 20, 10, "success_rate")
    with pytest.raises(ValueError, match="chose its policy by 'success_rate'"):
        mine.load_state_dict(other.state_dict())
