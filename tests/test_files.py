"""Files as users expect: outputs follow the umask, a refused config leaves no run
dir behind and names its key, a resumed run logs into its own train.log, and ``--help`` lists
the config groups."""

import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from dbelief.cli.train import train
from dbelief.runtime.confhelp import config_groups, describe
from dbelief._files import atomic_write, write_json
from dbelief.runtime.paths import CONF_DIR
from dbelief.runtime.rundir import remove_if_stray

from conftest import TINY, tiny

ROOT = Path(__file__).resolve().parents[1]
RUN_OUTPUTS = ("checkpoint.pt", "eval.json", "timing.json", "metrics.csv", "config.yaml")


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def umask():
    """``umask(mask)`` sets the process umask for the test; the old one comes back after."""
    old = os.umask(0o022)
    os.umask(old)
    yield os.umask
    os.umask(old)


@pytest.mark.parametrize("mask, expected", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_atomic_writes_follow_the_umask(umask, mask, expected, tmp_path):
    umask(mask)
    atomic_write(tmp_path / "a.bin", lambda f: f.write(b"x"))
    write_json(tmp_path / "b.json", {"x": 1})
    with open(tmp_path / "plain.txt", "w") as f:  # what open() gives, for comparison
        f.write("x")
    assert {p.name: mode(p) for p in tmp_path.iterdir()} == {
        "a.bin": expected, "b.json": expected, "plain.txt": expected}


@pytest.mark.slow
@pytest.mark.parametrize("mask, expected", [(0o022, 0o644), (0o002, 0o664)])
def test_run_outputs_follow_the_umask(umask, mask, expected, tmp_path):
    umask(mask)
    train(tiny("method=normal", "train.episodes=20", tmp_path=tmp_path))
    assert {name: mode(tmp_path / name) for name in RUN_OUTPUTS} == dict.fromkeys(RUN_OUTPUTS, expected)


def test_seed_must_be_an_integer(tmp_path):
    with pytest.raises(ValueError, match=r"^seed must be an integer, got 'abc'$"):
        train(tiny("seed=abc", tmp_path=tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_remove_if_stray(tmp_path):
    hydra_only = tmp_path / "a"
    (hydra_only / ".hydra").mkdir(parents=True)
    (hydra_only / ".hydra" / "config.yaml").write_text("seed: 0\n")
    (hydra_only / "train.log").touch()
    assert remove_if_stray(hydra_only) and not hydra_only.exists()
    logged = tmp_path / "b"
    logged.mkdir()
    (logged / "train.log").write_text("something happened\n")
    kept = tmp_path / "c"
    (kept / ".hydra").mkdir(parents=True)
    (kept / "metrics.csv").touch()
    assert not remove_if_stray(logged) and not remove_if_stray(kept)
    assert not remove_if_stray(tmp_path / "missing") and not remove_if_stray(None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "c"]


def dbelief_train(cwd: Path, *overrides: str, check=True) -> subprocess.CompletedProcess:
    """``python -m dbelief.train`` in ``cwd`` (so Hydra's run dirs go to ``cwd/outputs``)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "dbelief.train", *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def run_dirs(cwd: Path) -> list[Path]:
    runs = cwd / "outputs" / "runs"
    return sorted(runs.iterdir()) if runs.is_dir() else []


@pytest.mark.slow
@pytest.mark.parametrize("override, says", [
    ("method.revision.beta=1.5", "beta must be in (0, 1), got 1.5"),
    ("device=cuda", "device='cuda'"),
    ("seed=abc", "seed must be an integer, got 'abc'"),
])
def test_refused_config_leaves_no_run_dir(override, says, tmp_path):
    if override == "device=cuda":
        import torch

        if torch.cuda.is_available():
            pytest.skip("a CUDA GPU is available, so device=cuda is not refused")
    proc = dbelief_train(tmp_path, override, *TINY, check=False)
    assert proc.returncode != 0 and says in proc.stderr, proc.stderr
    assert run_dirs(tmp_path) == []


@pytest.mark.slow
def test_resume_logs_into_the_resumed_run(tmp_path):
    dbelief_train(tmp_path, *TINY, "train.episodes_per_session=20")
    (run,) = run_dirs(tmp_path)
    assert not (run / "eval.json").exists()
    # the run's own config, with its sessions of 20 episodes lifted so that it finishes
    dbelief_train(tmp_path, f"train.resume={run}", "train.episodes_per_session=null")
    assert run_dirs(tmp_path) == [run]  # no dated dir for the resuming command
    log = (run / "train.log").read_text()
    # the session stops at the first step at which 20 or more episodes have ended
    assert re.search(r"stopped at episode 2\d ", log) and "resuming" in log and "eval over 20 episodes" in log
    assert log.index("stopped at episode") < log.index("resuming")  # appended, in order
    assert (run / "eval.json").is_file()


@pytest.mark.slow
def test_run_into_output_dir_logs_there(tmp_path):
    out = tmp_path / "mine"
    dbelief_train(tmp_path, *TINY, f"output_dir={out}")
    assert run_dirs(tmp_path) == []
    assert "eval over 20 episodes" in (out / "train.log").read_text()
    assert (out / ".hydra" / "overrides.yaml").is_file()


@pytest.mark.slow
def test_help_lists_every_config_group_and_option(tmp_path):
    proc = dbelief_train(tmp_path, "--help")
    text = proc.stdout
    groups = config_groups(CONF_DIR)
    assert {"env", "method", "learner", "experiment", "hydra/launcher"} <= set(groups)
    for group, options in groups.items():
        assert f"\n{group}=\n" in text, group
        for name, line in options.items():
            assert line, f"{group}/{name}.yaml has no leading comment to describe it"
            assert f"  {name}  " in text and line in text, (group, name)
    assert "method.revision" not in text  # not the config dump
    assert run_dirs(tmp_path) == []


def test_describe_reads_the_first_sentence(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("# @package _global_\n# Normalization after each step, Eq. 7 (model §6; after\n"
                 "# Zhang et al. 2012). More text.\nname: x\n# not this\n")
    assert describe(p) == "Normalization after each step, Eq. 7 (model §6; after Zhang et al. 2012)."
    p.write_text("name: x\n")
    assert describe(p) == ""
