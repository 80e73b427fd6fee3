"""Pictures (env render modes, ``dbelief.render``), re-evaluation of a saved run
(``dbelief.evaluate``), ``batch_size`` conventions and the gymnasium env's belief option."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from PIL import Image

import dbelief
from dbelief.runtime.gym import ENV_ID
from dbelief.cli.evaluate import main as evaluate_main
from dbelief.cli.evaluate import reevaluate
from dbelief.cli.render import render
from dbelief.domains.fetch import FetchEnv
from dbelief.domains.fetch.env import as_batch_size
from dbelief.runtime.gym import FetchGymEnv, default_env_config
from dbelief.rl.builders import make_env
from dbelief.cli.train import train
from dbelief.runtime.belief_specs import Variant

from conftest import make_cfg, tiny

SMALL = dict(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])


# ---------------------------------------------------------------- the env's render modes
def test_ansi_of_a_known_state():
    env = FetchEnv(**SMALL, start=[1, 1, 1], batch_size=[2], seed=0, render_mode="ansi")
    env.reset()
    assert env.render() == "T#O\nh>h"
    env.step(env.reset().set("action", torch.tensor([0, 1])))  # env 0 turns left, env 1 right
    assert env.render(index=0) == "T#O\nh^h"
    assert env.render(index=1) == "T#O\nhvh"


def test_rgb_array_draws_the_cells():
    env = FetchEnv(**SMALL, start=[1, 0, 0], batch_size=[1], seed=0)
    env.reset()
    img = env.render("rgb_array")
    assert img.shape == (2 * 16, 3 * 16, 3) and img.dtype == np.uint8
    assert tuple(img[16 + 8, 8]) == (0, 0, 0)  # the robot's triangle in the middle of (1, 0)
    assert tuple(img[0, 0]) == (217, 26, 26)  # the target's red frame at (0, 0)
    assert tuple(img[8, 2 * 16 + 8]) == (26, 51, 230)  # the object at (0, 2), not held
    assert tuple(img[8, 16 + 8]) == (64, 64, 64)  # the wall at (0, 1)


def test_render_rejects_bad_modes_and_indices():
    with pytest.raises(ValueError, match="render_mode"):
        FetchEnv(**SMALL, render_mode="human")
    env = FetchEnv(**SMALL, batch_size=[2], seed=0)
    env.reset()
    with pytest.raises(ValueError, match="render mode"):
        env.render()
    with pytest.raises(ValueError, match="index"):
        env.render("ansi", index=2)


@pytest.mark.parametrize("size", [3, [3], (3,), torch.Size([3])])
def test_batch_size_int_list_or_size(size):
    env = FetchEnv(**SMALL, batch_size=size, seed=0)
    assert env.batch_size == torch.Size([3])
    assert env.reset()["obs_x"].shape == (3,)
    assert make_env(make_cfg("method=normal"), size).batch_size == torch.Size([3])


@pytest.mark.parametrize("bad,error", [([2, 2], ValueError), (0, ValueError), ("3", TypeError),
                                       (True, TypeError), (2.0, TypeError), ([2.5], TypeError)])
def test_batch_size_refused(bad, error):
    with pytest.raises(error, match="batch_size"):
        as_batch_size(bad)


# ---------------------------------------------------------------- gymnasium
def test_gym_render_modes():
    env = gym.make("dbelief/Fetch-v0", render_mode="ansi")
    env.reset(seed=3)
    text = env.render()
    assert text == env.unwrapped.base_env.render("ansi")
    assert len(text.splitlines()) == 13 and sum(text.count(c) for c in "^>v<") == 1
    env = gym.make("dbelief/Fetch-v0", render_mode="rgb_array")
    env.reset(seed=3)
    assert env.render().shape == (13 * 16, 13 * 16, 3)
    plain = gym.make("dbelief/Fetch-v0")
    plain.reset(seed=0)
    assert plain.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        FetchGymEnv(render_mode="human")


def test_registered_time_limit_agrees_with_the_env():
    assert gym.spec(ENV_ID).max_episode_steps == default_env_config()["max_steps"]
    env = FetchGymEnv()  # without gymnasium's TimeLimit: the env's own truncation
    env.reset(seed=0)
    for t in range(1, 201):
        _, _, terminated, truncated, _ = env.step(0)  # turning in place never ends an episode
        assert not terminated and truncated == (t == 200)
    wrapped = gym.make("dbelief/Fetch-v0")
    wrapped.reset(seed=0)
    flags = [wrapped.step(0)[3] for _ in range(200)]
    assert flags == [False] * 199 + [True]


def test_gym_belief_option_passes_the_checker():
    env = gym.make("dbelief/Fetch-v0", belief="proposed", render_mode="rgb_array")
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for a in "xyl":
        b = obs[f"belief_{a}"]
        assert b.dtype == np.float32 and abs(float(b.sum()) - 1.0) < 1e-5
    obs2, *_ = env.step(2)
    assert env.observation_space.contains(obs2)


def test_gym_belief_option_differs_by_method_and_is_validated():
    beliefs = {}
    for m in ("normal", "proposed", "exact"):
        env = gym.make("dbelief/Fetch-v0", belief=m)
        beliefs[m], _ = env.reset(seed=5)
    assert not np.allclose(beliefs["normal"]["belief_x"], beliefs["proposed"]["belief_x"])
    assert set(beliefs["exact"]) == set(beliefs["normal"])
    with pytest.raises(ValueError, match="belief: unknown method"):
        gym.make("dbelief/Fetch-v0", belief="nope")


def test_variant_specs():
    assert (Variant("proposed").filter, Variant("proposed").method) == (None, "proposed")
    assert Variant("factored/normal").method == "normal"
    for bad in ("", "a/b/c", "/normal", "factored/"):
        with pytest.raises(ValueError, match="filter/method"):
            Variant(bad)
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        Variant("nope")


# ---------------------------------------------------------------- dbelief.render
def _render_cfg(tmp_path, *overrides):
    return make_cfg(f"render.out_dir={tmp_path}", "render.dpi=30", *overrides, config="render")


def _gif_frames(path):
    with Image.open(path) as im:
        return im.n_frames, im.size


@pytest.mark.slow
def test_render_shortest_path_side_by_side(tmp_path):
    cfg = _render_cfg(tmp_path, "render.steps=5", "render.strip_frames=4",
                      "render.methods=[factored/normal,proposed,exact]")
    summaries = render(cfg, tmp_path)
    assert list(summaries) == ["factored/normal", "proposed", "exact"]
    # The scripted path acts on the true state: the same actions under every belief.
    assert len({tuple(s["actions"]) for s in summaries.values()}) == 1
    assert all(s["steps"] == 5 for s in summaries.values())  # no shortest path is that short
    n, (w, h) = _gif_frames(tmp_path / "render.gif")
    assert n == 6  # the reset and five steps
    with Image.open(tmp_path / "render.png") as strip:
        assert strip.size == (w, 4 * h)  # a grid: one row a step, the methods side by side
    assert (tmp_path / "render.gif").stat().st_size > 1000
    rec = json.loads((tmp_path / "render.json").read_text())
    assert rec["policy"] == "shortest_path" and rec["frames"] == 6


@pytest.mark.slow
def test_render_planner_and_defaults(tmp_path):
    cfg = _render_cfg(tmp_path, "learner=qmdp", "render.steps=3")
    summaries = render(cfg, tmp_path)
    assert list(summaries) == ["normal", "proposed"]
    assert json.loads((tmp_path / "render.json").read_text())["policy"] == "learner"
    assert _gif_frames(tmp_path / "render.gif")[0] == 4


def test_render_errors(tmp_path):
    with pytest.raises(ValueError, match="render.policy=run needs render.run"):
        render(_render_cfg(tmp_path, "render.policy=run"), tmp_path)
    with pytest.raises(ValueError, match="render.policy must be"):
        render(_render_cfg(tmp_path, "render.policy=greedy"), tmp_path)
    with pytest.raises(ValueError, match="render.methods: unknown method"):
        render(_render_cfg(tmp_path, "render.methods=[nope]"), tmp_path)
    assert not (tmp_path / "render.gif").exists()


# ---------------------------------------------------------------- a saved run
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(tiny("method=normal", tmp_path=out))
    return out


@pytest.mark.slow
def test_evaluate_equals_the_runs_eval_json(tiny_run, capsys):
    saved = json.loads((tiny_run / "eval.json").read_text())
    assert evaluate_main([str(tiny_run)]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads((tiny_run / "reeval.json").read_text())
    assert printed == written
    assert written.pop("overrides") == []
    assert written == saved
    assert json.loads((tiny_run / "eval.json").read_text()) == saved  # left as it was


@pytest.mark.slow
def test_evaluate_a_run_keyed_by_the_true_state(tmp_path):
    """A learner that reads the true state (learner.key=true_state) is re-evaluated on an env
    that provides it, with the run's own result."""
    train(tiny("learner.key=true_state", tmp_path=tmp_path))
    assert reevaluate(tmp_path, out=None) | {"overrides": None} == \
        json.loads((tmp_path / "eval.json").read_text()) | {"overrides": None}


@pytest.mark.slow
def test_evaluate_with_overrides(tiny_run):
    rec = reevaluate(tiny_run, ["eval.episodes=7", "eval.num_envs=7"], out="eval_7.json")
    assert rec["episodes"] == 7 and rec["overrides"] == ["eval.episodes=7", "eval.num_envs=7"]
    assert json.loads((tiny_run / "eval_7.json").read_text()) == rec
    with pytest.raises(ValueError, match="eval.json"):
        reevaluate(tiny_run, out="eval.json")
    with pytest.raises(ValueError, match="no key 'eval.episodez'"):
        reevaluate(tiny_run, ["eval.episodez=3"], out=None)
    with pytest.raises(ValueError, match="no config.yaml"):
        reevaluate(tiny_run / "nowhere", out=None)


@pytest.mark.slow
def test_render_a_run_from_its_checkpoint(tiny_run, tmp_path):
    cfg = _render_cfg(tmp_path, f"render.run={tiny_run}", "render.steps=4")
    summaries = render(cfg, tmp_path)
    assert list(summaries) == ["normal"]  # the run's own method
    assert json.loads((tmp_path / "render.json").read_text())["policy"] == "run"
    assert _gif_frames(tmp_path / "render.gif")[0] == summaries["normal"]["steps"] + 1
