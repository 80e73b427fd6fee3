"""A NaN or an inf in training stops the run with one line and leaves the last good
checkpoint (dbelief.rl.finite, the loop's guard)."""

import subprocess
import sys

import pytest
import torch

from dbelief.cli.train import train
from dbelief.rl.finite import NonFiniteError, check_finite
from dbelief.runtime.checkpoint import load_checkpoint

from conftest import TINY, tiny

# A learning rate so large that the first updates blow the Q-network up: its loss turns
# inf or NaN within a few updates (an injected divergence, no test hook in the code).
DIVERGING = ["learner=dqn", "method=normal", "learner.hidden=[8]", "learner.batch_size=16",
             "learner.learning_starts=16", "learner.demo_episodes=0", "learner.lr=1e30",
             "learner.grad_clip=null", "learner.transitions_per_update=1"]


def test_check_finite_names_the_part():
    check_finite("x", torch.ones(3))
    with pytest.raises(NonFiniteError, match="belief_y is not finite"):
        check_finite("belief_y", torch.tensor([0.5, float("inf")]))


def test_a_diverging_run_stops_and_keeps_its_last_good_checkpoint(tmp_path):
    with pytest.raises(NonFiniteError, match=r"training stopped at env step \d+ .*(loss|gradient) at update \d+"):
        train(tiny(*DIVERGING, tmp_path=tmp_path))
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")  # the start's: readable and finite
    params = ckpt["learner"]["loss_module"]
    assert all(bool(torch.isfinite(v).all()) for v in params.values() if torch.is_tensor(v))
    assert not (tmp_path / "eval.json").exists()


def test_a_nan_belief_stops_the_loop(tmp_path, monkeypatch):
    """A belief the env writes with a NaN (injected into the filter's output) stops the loop
    at that step, naming the key."""
    from dbelief.rl.transforms import BeliefTransform

    real = BeliefTransform.write_state
    calls = {"n": 0}

    def poisoned(self, td, state):
        calls["n"] += 1
        if calls["n"] == 5:
            state = state.clone()
            state[..., 0, 0] = float("nan")
        return real(self, td, state)

    monkeypatch.setattr(BeliefTransform, "write_state", poisoned)
    with pytest.raises(NonFiniteError, match="belief_x is not finite"):
        train(tiny("method=normal", tmp_path=tmp_path))
    assert load_checkpoint(tmp_path / "checkpoint.pt")["episodes"] == 0


@pytest.mark.slow
def test_the_command_reports_it_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "dbelief.train", *TINY, *DIVERGING,
                           f"output_dir={tmp_path}"], capture_output=True, text=True)
    assert done.returncode == 1
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) <= 2 and "not finite" in lines[-1] and "Traceback" not in done.stderr
    assert "resumes" in lines[-1] and (tmp_path / "checkpoint.pt").is_file()
