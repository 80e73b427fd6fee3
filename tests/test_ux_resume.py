"""``train.resume=RUN_DIR`` takes the run's own saved config (issue 22, item 1): a run started
with overrides resumes from the run dir alone, overrides on top are applied where they may
change and refused, with the precise diff, where they would change what the run trains."""

import filecmp

import pytest

from dbelief.cli.train import train
from dbelief.runtime.checkpoint import CheckpointError, load_checkpoint

from conftest import TINY, make_cfg

# A DQN run that is not the default config anywhere it matters (learner, sizes, budget).
DQN = ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32", "learner.buffer_size=300",
       "learner.learning_starts=64", "learner.demo_episodes=30", "env.max_steps=40",
       "method=normal", "seed=3"]


def command(*overrides: str):
    """What ``python -m dbelief.train OVERRIDES`` runs: the composed config and its overrides."""
    return train(make_cfg(*overrides), overrides=list(overrides))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    assert command(*TINY, *DQN, f"output_dir={out}") is not None
    return out


@pytest.fixture
def stopped(tmp_path):
    """A DQN run stopped after its first session of 20 episodes."""
    out = tmp_path / "run"
    assert command(*TINY, *DQN, "train.episodes_per_session=20", f"output_dir={out}") is None
    return out


@pytest.mark.slow
def test_resume_from_the_run_dir_alone_is_the_same_run(stopped, uninterrupted):
    assert command(f"train.resume={stopped}") is None  # the run's own 20 episodes per session
    assert 40 <= load_checkpoint(stopped / "checkpoint.pt")["episodes"] < 60
    # an allowed override on top: a longer session finishes the run
    record = command(f"train.resume={stopped}", "train.episodes_per_session=1000")
    assert record is not None and record["learner"] == "dqn" and record["seed"] == 3
    assert filecmp.cmp(stopped / "eval.json", uninterrupted / "eval.json", shallow=False)
    assert (stopped / "metrics.csv").read_text().count("\n") == (
        uninterrupted / "metrics.csv").read_text().count("\n")


@pytest.mark.slow
def test_rerunning_the_first_command_resumes_too(stopped):
    """The first command line, rerun: the learner=dqn it names is the option the run has."""
    assert command(*TINY, *DQN, "train.episodes_per_session=20", f"output_dir={stopped}") is None
    assert load_checkpoint(stopped / "checkpoint.pt")["episodes"] >= 40


@pytest.mark.slow
@pytest.mark.parametrize("override, says", [
    ("learner.gamma=0.5", "learner.gamma: 0.99 in the checkpoint, now 0.5"),
    ("learner=tabular", "learner.name: 'dqn' in the checkpoint, now 'tabular'"),
    ("train.episodes=500", "train.episodes: 60 in the checkpoint, now 500 (the learner's ε and α"),
    ("+alpha=constant", "learner.alpha: absent in the checkpoint, now 0.1"),
    ("seed=4", "seed: 3 in the checkpoint, now 4"),
])
def test_an_override_that_changes_the_run_is_refused_with_the_diff(stopped, override, says):
    before = {p.name: p.read_bytes() for p in stopped.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError) as e:
        command(f"train.resume={stopped}", override)
    assert says in str(e.value)
    # only the override's own keys are listed, not every default that differs from the run's
    assert "train.num_envs" not in str(e.value) and "eval.episodes" not in str(e.value)
    assert {p.name: p.read_bytes() for p in stopped.iterdir() if p.is_file()} == before


@pytest.mark.slow
def test_the_command_resumes_a_dqn_run_from_its_dir(tmp_path):
    """The issue's command line: ``python -m dbelief.train train.resume=RUN_DIR`` on a DQN run
    that was started with overrides (it failed with a config diff naming the tabular learner)."""
    import subprocess
    import sys

    run = tmp_path / "run"

    def dbelief_train(*overrides):
        return subprocess.run([sys.executable, "-m", "dbelief.train", *overrides], cwd=tmp_path,
                              capture_output=True, text=True, timeout=300)

    first = dbelief_train(*TINY, *DQN, "train.episodes_per_session=20", f"hydra.run.dir={run}")
    assert first.returncode == 0, first.stderr
    assert f"Resume with: python -m dbelief.train train.resume={run}" in (run / "train.log").read_text()
    again = dbelief_train(f"train.resume={run}")
    assert again.returncode == 0, again.stderr
    assert load_checkpoint(run / "checkpoint.pt")["episodes"] >= 40
