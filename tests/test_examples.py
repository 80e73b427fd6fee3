"""The examples of docs/extending.md run as documented (small budgets)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from dbelief import NoRevision
from dbelief.rl.builders import make_env
from dbelief.cli.train import train

from conftest import make_cfg, tiny

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------- a revision of your own
@pytest.fixture
def sharpen(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # what PYTHONPATH=examples does for the command
    import sharpen

    return sharpen


SHARPEN = ["method=normal", "method.name=sharpen", "method.revision._target_=sharpen.Sharpen",
           "+method.revision.weight=0.3", "+method.revision.power=1.5"]


def test_sharpen_values(sharpen):
    b = torch.tensor([[0.5, 0.5, 0.0], [0.2, 0.8, 0.0]], dtype=torch.float64)
    bias = torch.tensor([0.25, 0.75, 0.0], dtype=torch.float64)
    assert torch.equal(sharpen.Sharpen(weight=0.0, power=1.0)(b, bias), b)
    out = sharpen.Sharpen(weight=0.5, power=2.0)(b, bias)
    # row 0: (sqrt(.5 * .25), sqrt(.5 * .75)) squared = (.125, .375), normalized (.25, .75)
    assert torch.allclose(out[0], torch.tensor([0.25, 0.75, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="weight"):
        sharpen.Sharpen(weight=2.0)


@pytest.mark.slow
def test_sharpen_through_the_config(sharpen, tmp_path):
    env = make_env(make_cfg(*SHARPEN), 4)
    assert isinstance(env.transform.update.revision, sharpen.Sharpen)
    assert env.transform.update.revision.power == 1.5
    plain = make_env(make_cfg("method=normal"), 4)
    assert isinstance(plain.transform.update.revision, NoRevision)
    a, b = env.reset(), plain.reset()  # same seed, same observations, other revision
    assert torch.equal(a["obs_x"], b["obs_x"]) and not torch.allclose(a["belief_x"], b["belief_x"])
    record = train(tiny(*SHARPEN, "learner=qmdp", tmp_path=tmp_path))
    assert record["method"] == "sharpen" and record["episodes"] == 20


# ---------------------------------------------------------------- a map of your own
@pytest.mark.slow
def test_custom_map_command_as_documented(tmp_path):
    """The command of examples/custom_map.py's docstring, quoting included, through a shell.
    The shell starts this interpreter (``sys.executable``), not whichever ``python`` is on
    PATH: ``/path/to/venv/bin/python -m pytest`` works without that venv on PATH (here PATH
    holds no Python at all)."""
    import shlex

    mod = _load("custom_map")
    overrides = ("learner=qmdp method=normal "
                 "\"env.map=['aa#bb','aa#bb','a###b','hhhhh','hhhhh']\" env.areas=abh "
                 "env.target=[0,0] env.object=[0,4] eval.episodes=40 eval.num_envs=40 "
                 f"train.progress=false output_dir={tmp_path}")
    assert overrides.split()[2].strip('"') == mod.OVERRIDES[0]  # the docstring's map is the module's
    command = f"{shlex.quote(sys.executable)} -m dbelief.train {overrides}"
    no_python = tmp_path / "bin"
    no_python.mkdir()
    done = subprocess.run(command, shell=True, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "PATH": str(no_python)})
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["episodes"] == 40 and record["success_rate"] > 0.9
    config = (tmp_path / "config.yaml").read_text()
    assert "aa#bb" in config and "a###b" in config


def test_custom_map_from_python(tmp_path):
    record = _load("custom_map").main(str(tmp_path), episodes=20)
    assert record["episodes"] == 20 and record["success_rate"] > 0.8


# ---------------------------------------------------------------- an env of your own
def test_corridor_env_passes_the_checker_and_reaches_the_end():
    mod = _load("corridor_env")
    env = mod.CorridorBeliefEnv()
    check_env(env)
    obs, info = env.reset(seed=1)
    for _ in range(env.n):
        obs, reward, terminated, truncated, info = env.step(1)
        assert env.observation_space.contains(obs)
        if terminated:
            break
    assert terminated and reward == 10.0 and info["x"] == env.n - 1
    assert abs(float(obs["belief_z"].sum()) - 1) < 1e-5


def test_corridor_env_revision_matters():
    mod = _load("corridor_env")
    revised, plain = mod.CorridorBeliefEnv(), mod.CorridorBeliefEnv(revision=NoRevision())
    a, _ = revised.reset(seed=3)
    b, _ = plain.reset(seed=3)
    for _ in range(3):  # the same seed: the same observations, other beliefs
        a, *_ = revised.step(1)
        b, *_ = plain.step(1)
    assert not np.allclose(a["belief_x"], b["belief_x"])


@pytest.mark.slow
def test_corridor_env_script_runs():
    out = subprocess.run([sys.executable, str(EXAMPLES / "corridor_env.py")], cwd=ROOT, check=True,
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip().splitlines()[-1].endswith(("reached the end", "truncated"))
