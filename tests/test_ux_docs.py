"""What the commands say about themselves (issue 22, item 9): run dir names that tell tabular
runs apart by key, q_init and α schedule, "1 session", what a projected fit fitted, and a
``--help`` that needs no torch."""

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from dbelief.cli.fit import fitted_line
from dbelief.cli.train import train

from conftest import CONF, tiny

ROOT = Path(__file__).resolve().parents[1]


def run_dir_name(*overrides: str) -> str:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
    from omegaconf import OmegaConf

    sweep = OmegaConf.to_container(cfg.hydra.sweep, resolve=False)
    return Path(cfg.hydra.run.dir).name.split("_", 2)[2], sweep["subdir"]


@pytest.mark.parametrize("overrides, name", [
    ([], "factored_proposed_tabular_seed0"),
    (["learner.key=true_state", "learner.q_init=100"], "factored_proposed_tabular_true_state_q100_seed0"),
    (["+alpha=constant", "method=normal"], "factored_normal_tabular_alpha-constant_seed0"),
    (["+alpha=stretched"], "factored_proposed_tabular_alpha-decay40_seed0"),
    (["learner.alpha_decay=0.5"], "factored_proposed_tabular_alpha0.1x0.5per500_seed0"),
    (["+alpha=paper"], "factored_proposed_tabular_seed0"),  # the defaults: nothing added
    (["learner=dqn"], "factored_proposed_dqn_seed0"),
])
def test_run_dir_names_show_what_differs(overrides, name):
    run, sub = run_dir_name(*overrides)
    assert run == name
    assert sub == "${hydra.job.num}_${filter.name}_${method.name}_${learner.name}${dbelief_run_tag:}_seed${seed}"


@pytest.mark.slow
def test_one_session_is_singular(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="dbelief.train"):
        train(tiny("method=normal", "train.episodes=20", tmp_path=tmp_path))
    assert "1 session)" in caplog.text and "1 sessions" not in caplog.text


def test_a_projected_fit_says_what_it_fitted():
    assert fitted_line({"filter": "projected", "fitted": {}}) == "the projected filter's knowledge K (knowledge.pt)"
    assert fitted_line({"filter": "factored", "fitted": {"beta": 0.31234, "r": 1.0}}) == "beta=0.3123, r=1"
    assert "{}" not in fitted_line({"filter": "factored", "fitted": {}})


@pytest.mark.slow
@pytest.mark.parametrize("command", ["train", "render"])
def test_help_imports_no_torch(command):
    code = ("import runpy, sys\nsys.argv = ['x', '--help']\n"
            f"try:\n    runpy.run_module('dbelief.{command}', run_name='__main__')\n"
            "except SystemExit:\n    pass\nprint(json.dumps(sorted(m for m in ('torch', 'torchrl') if m in sys.modules)))")
    done = subprocess.run([sys.executable, "-c", "import json\n" + code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    *text, imported = done.stdout.strip().splitlines()
    assert json.loads(imported) == []
    assert text[0].startswith(f"python -m dbelief.{command} [GROUP=OPTION ...]")
    assert any(line.strip() == "filter=" for line in text)
