"""Checkpoints, exact resume, signals, damaged checkpoints and determinism."""

import csv
import filecmp
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dbelief.runtime.checkpoint import CheckpointError, atomic_write, load_checkpoint, save_checkpoint
from dbelief.cli.train import train
from dbelief.runtime.signals import Interrupted

from conftest import TINY, tiny

ROOT = Path(__file__).resolve().parents[1]
# Every learner behind dbelief.rl.learners.base.Learner; each must resume exactly. The overrides
# keep each run to a couple of seconds. DQN's fill and wrap both replay buffers (the agent's and
# the demonstrations') and take gradient steps and hard target updates on both sides of the
# checkpoints; at the one after 40 episodes demonstrations are still being played and the
# agent's buffer is empty, at the one after 80 both buffers have wrapped.
LEARNER_OVERRIDES = {
    "tabular": ["learner=tabular"],
    "dqn": ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32",
            "learner.buffer_size=300", "learner.learning_starts=64", "learner.demo_episodes=45",
            "learner.target_update=hard", "learner.hard_update_interval=5", "env.max_steps=40"],
    "drqn": ["learner=drqn", "learner.hidden_size=16", "learner.input_hidden=[16]",
             "learner.head_hidden=[16]", "learner.batch_size=8", "learner.seq_len=4",
             "learner.buffer_size=300", "learner.learning_starts=64", "learner.demo_episodes=45",
             "learner.transitions_per_update=8", "env.max_steps=40"],
    # the TD loss through the belief: the projected filter's K and its windows resume too
    "dqn_train_belief": ["learner=dqn", "learner.hidden=[16]", "learner.batch_size=32",
                         "learner.buffer_size=300", "learner.learning_starts=64",
                         "learner.demo_episodes=45", "learner.train_belief=true",
                         "filter=projected", "filter.knowledge=uniform", "env.max_steps=40"],
}
LEARNERS = list(LEARNER_OVERRIDES)
TIMING_FIELDS = {"env_steps_per_s", "updates_per_s", "wall_time_s"}


def assert_same(a, b, where="state"):
    """Recursive equality of two checkpoint payloads (tensors bit for bit)."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    else:
        assert a == b, where


def metric_rows(path):
    rows = list(csv.DictReader(open(path)))
    return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows]


def snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def assert_runs_identical(a: Path, b: Path):
    assert filecmp.cmp(a / "eval.json", b / "eval.json", shallow=False)
    assert_same(load_checkpoint(a / "checkpoint.pt")["learner"],
                load_checkpoint(b / "checkpoint.pt")["learner"], "learner")
    assert metric_rows(a / "metrics.csv") == metric_rows(b / "metrics.csv")


# ---------------------------------------------------------------------------- resume
# The run that the interrupted ones are compared with: 100 episodes, a metrics row every 10 and
# a checkpoint every 20 (so that a crash falls between checkpoints).
REF = ["train.episodes=100", "train.log_interval=10", "train.checkpoint_interval=20"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """``reference(learner)``: the run dir of the uninterrupted run, trained once per module."""
    runs = {}

    def get(learner: str) -> Path:
        if learner not in runs:
            out = tmp_path_factory.mktemp(f"reference_{learner}")
            assert train(tiny(*REF, *LEARNER_OVERRIDES[learner], tmp_path=out)) is not None
            runs[learner] = out
        return runs[learner]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("learner", LEARNERS)
def test_resume_in_sessions_is_the_same_run(learner, reference, tmp_path):
    """N + M episodes in one go == N, then resumed to N + M (by rerunning the same command)."""
    chunked = tiny(*REF, *LEARNER_OVERRIDES[learner], "train.episodes_per_session=40",
                   tmp_path=tmp_path)
    assert train(chunked) is None  # stopped after >= 40 episodes, checkpoint written
    stopped = load_checkpoint(tmp_path / "checkpoint.pt")
    assert 40 <= stopped["episodes"] < 100 and not (tmp_path / "eval.json").exists()
    assert train(chunked) is None  # >= 80
    assert train(chunked) is not None  # 100, evaluated
    assert_runs_identical(reference(learner), tmp_path)


class Crash(RuntimeError):
    pass


@pytest.mark.slow
@pytest.mark.parametrize("learner", LEARNERS)
def test_resume_after_crash_is_the_same_run(learner, reference, tmp_path):
    """A run killed between checkpoints loses only the episodes since the last one: resuming
    with ``train.resume`` drops the rows logged after it and gives the uninterrupted run."""

    def crash_at_50(row, learner):
        if row["episodes"] >= 50:
            raise Crash("simulated crash")

    with pytest.raises(Crash):
        train(tiny(*REF, *LEARNER_OVERRIDES[learner], tmp_path=tmp_path), on_log=crash_at_50)
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert 40 <= ckpt["episodes"] < 50  # the checkpoint of the 40-episode interval
    assert int(metric_rows(tmp_path / "metrics.csv")[-1]["episodes"]) >= 50

    train(tiny(*REF, *LEARNER_OVERRIDES[learner], f"train.resume={tmp_path}"))
    assert_runs_identical(reference(learner), tmp_path)


@pytest.mark.slow
def test_checkpoint_holds_everything_the_loop_carries(tmp_path):
    train(tiny("train.episodes_per_session=30", tmp_path=tmp_path))
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert {"config", "learner", "env", "loop", "rng", "episodes", "env_steps"} <= ckpt.keys()
    assert {"q", "index", "rng", "episodes"} <= ckpt["learner"].keys()
    assert {"x", "y", "d", "h", "t", "rng"} <= ckpt["env"].keys()
    loop = ckpt["loop"]
    assert {"belief_x", "belief_y", "belief_l"} <= loop["td"].keys()
    # the running returns are the env's (TorchRL's RewardSum), in the tensordict
    assert loop["td"]["episode_reward"].shape == (8, 1) and "ep_return" not in loop
    assert loop["episodes"] == ckpt["episodes"] >= 30
    assert ckpt["rng"]["torch"].dtype == torch.uint8
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"episodes": 1})

    def half_then_fail(f):
        f.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(path, half_then_fail)
    assert load_checkpoint(path)["episodes"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


# ---------------------------------------------------------------------------- signals
def _start(out: Path, overrides):
    cmd = [sys.executable, "-m", "dbelief.cli.train", *overrides, f"output_dir={out}",
           f"hydra.run.dir={out / 'hydra'}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_for_first_row(proc, metrics: Path, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"training exited before the signal:\n{proc.stdout.read()}")
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 2:
            return
        time.sleep(0.02)
    proc.kill()
    pytest.fail("no metrics row within the timeout")


@pytest.mark.slow
def test_sigterm_checkpoints_and_resumes(reference, tmp_path):
    """SIGTERM to a real ``python -m dbelief.train`` after its first metrics row (10 of 100
    episodes): it finishes its step, checkpoints, says how to resume and exits with 128 + 15;
    resuming gives the uninterrupted run."""
    out = tmp_path / "run"
    proc = _start(out, [*TINY, *REF])
    _wait_for_first_row(proc, out / "metrics.csv")
    proc.send_signal(signal.SIGTERM)
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, log
    assert "Resume with: python -m dbelief.train" in log and f"train.resume={out}" in log
    stopped = load_checkpoint(out / "checkpoint.pt")
    assert 10 <= stopped["episodes"] < 100
    assert not (out / "eval.json").exists()
    train(tiny(*REF, f"train.resume={out}"))
    assert_runs_identical(reference("tabular"), out)


@pytest.mark.slow
def test_sigint_stops_after_the_step(reference, tmp_path):
    """Ctrl-C (SIGINT to this process, from inside the loop) takes the same path in-process:
    :class:`Interrupted` after the checkpoint, the previous handler back in place."""
    handler = signal.getsignal(signal.SIGINT)

    def interrupt_at_30(row, learner):
        if row["episodes"] >= 30:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(Interrupted) as e:
        train(tiny(*REF, tmp_path=tmp_path), on_log=interrupt_at_30)
    assert e.value.signum == signal.SIGINT and "train.resume=" in e.value.command
    assert signal.getsignal(signal.SIGINT) is handler
    assert 30 <= load_checkpoint(tmp_path / "checkpoint.pt")["episodes"] < 40
    train(tiny(*REF, tmp_path=tmp_path))  # a run dir with a checkpoint resumes on its own
    assert_runs_identical(reference("tabular"), tmp_path)


# ---------------------------------------------------------------------------- damage
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished")
    train(tiny("method=normal", "train.episodes=30", tmp_path=out))
    return out


@pytest.fixture
def run_copy(finished_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    return out


def _rerun(out, *overrides):
    return train(tiny("method=normal", "train.episodes=30", *overrides, tmp_path=out))


@pytest.mark.slow
def test_truncated_checkpoint_is_refused_and_outputs_kept(run_copy):
    ckpt = run_copy / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    before = snapshot(run_copy)
    with pytest.raises(CheckpointError, match="unreadable"):
        _rerun(run_copy)
    assert snapshot(run_copy) == before


@pytest.mark.slow
@pytest.mark.parametrize("content", ["tensors", "text"])
def test_foreign_checkpoint_is_refused(run_copy, content):
    ckpt = run_copy / "checkpoint.pt"
    if content == "tensors":
        torch.save({"weights": torch.zeros(3)}, ckpt)
        match = "not a dbelief checkpoint"
    else:
        ckpt.write_text("hello")
        match = "unreadable"
    before = snapshot(run_copy)
    with pytest.raises(CheckpointError, match=match):
        _rerun(run_copy)
    assert snapshot(run_copy) == before


@pytest.mark.parametrize("override, key", [
    ("method=proposed", "method.name"),
    ("train.num_envs=4", "train.num_envs"),
    ("seed=1", "seed"),
    ("learner.alpha=0.2", "learner.alpha"),
])
def test_incompatible_config_is_refused(run_copy, override, key):
    before = snapshot(run_copy)
    with pytest.raises(CheckpointError, match=rf"different config[\s\S]*{key}"):
        train(tiny("method=normal", "train.episodes=30", override, tmp_path=run_copy))
    assert snapshot(run_copy) == before


def test_checkpoint_that_does_not_fit_the_learner(run_copy):
    ckpt = run_copy / "checkpoint.pt"
    data = load_checkpoint(ckpt)
    del data["learner"]["index"]
    save_checkpoint(ckpt, {k: v for k, v in data.items() if k != "format"})
    before = snapshot(run_copy)
    with pytest.raises(CheckpointError, match="does not fit"):
        _rerun(run_copy)
    assert snapshot(run_copy) == before


@pytest.mark.slow
def test_dqn_checkpoint_of_another_network_is_refused(reference, env_kwargs, tmp_path):
    """A DQN checkpoint whose networks have other hidden sizes is refused: by the config check
    when the config says so, by the learner's load (wrapped by the loop) when only the state
    does."""
    from dbelief.domains.fetch.grid import fetch_map
    from dbelief.rl.learners import DQNLearner

    out = tmp_path / "run"
    shutil.copytree(reference("dqn"), out)
    cfg = [*REF, *LEARNER_OVERRIDES["dqn"]]
    before = snapshot(out)
    with pytest.raises(CheckpointError, match=r"different config[\s\S]*learner.hidden"):
        train(tiny(*cfg, "learner.hidden=[8]", tmp_path=out))
    assert snapshot(out) == before
    data = load_checkpoint(out / "checkpoint.pt")
    model = fetch_map(env_kwargs).model(env_kwargs.get("start", "hall"))
    other = DQNLearner({"x": 13, "y": 13, "l": 4}, hidden=[8], demo_episodes=45, model=model,
                       horizon=int(env_kwargs["max_steps"]))
    data["learner"] = other.state_dict()
    save_checkpoint(out / "checkpoint.pt", {k: v for k, v in data.items() if k != "format"})
    before = snapshot(out)
    with pytest.raises(CheckpointError, match=r"does not fit this run[\s\S]*Q-network has"):
        train(tiny(*cfg, tmp_path=out))
    assert snapshot(out) == before


def test_outputs_without_checkpoint_are_not_overwritten(run_copy):
    (run_copy / "checkpoint.pt").unlink()
    before = snapshot(run_copy)
    with pytest.raises(ValueError, match="already holds outputs"):
        _rerun(run_copy)
    assert snapshot(run_copy) == before


def test_resume_needs_a_checkpoint_and_one_run_dir(tmp_path, run_copy):
    with pytest.raises(CheckpointError, match="no checkpoint.pt"):
        train(tiny(f"train.resume={tmp_path / 'nothing'}"))
    with pytest.raises(ValueError, match="different run dirs"):
        train(tiny(f"train.resume={run_copy}", tmp_path=tmp_path / "elsewhere"))


def test_finished_run_resumes_to_the_same_evaluation(run_copy):
    before = (run_copy / "eval.json").read_bytes()
    _rerun(run_copy, "train.progress=false", "train.checkpoint_interval=7")
    assert (run_copy / "eval.json").read_bytes() == before


@pytest.mark.slow
def test_max_env_steps_ends_training(tmp_path):
    train(tiny("train.max_env_steps=200", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert 200 <= record["train_env_steps"] < 208 and record["train_episodes"] < 60


@pytest.mark.parametrize("key", ["train.episodes_per_session", "train.max_env_steps"])
def test_bad_budget_is_rejected_before_any_output(key, tmp_path):
    with pytest.raises(ValueError, match=key):
        train(tiny(f"{key}=0", tmp_path=tmp_path))
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_soak_samples_memory_at_every_metrics_row(tmp_path):
    from dbelief.cli.soak import soak

    summary = soak(["train.num_envs=8", "train.max_env_steps=1500", "train.log_interval=10",
                    *TINY[-2:], f"output_dir={tmp_path}"])
    samples = summary["samples"]
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    # one sample per metrics row of the real loop, which train.max_env_steps ended
    assert [s["env_steps"] for s in samples] == [int(r["env_steps"]) for r in rows]
    assert [s["episodes"] for s in samples] == [int(r["episodes"]) for r in rows]
    assert 1500 <= summary["env_steps"] == samples[-1]["env_steps"] < 1500 + 8
    first, last = samples[0], samples[-1]
    assert summary["peak_rss_growth_mb"] == round(last["peak_rss_mb"] - first["peak_rss_mb"], 1)
    assert summary["learner_growth_mb"] == round(last["learner_mb"] - first["learner_mb"], 1)
    assert summary["learner_mb_end"] == last["learner_mb"] > 0
    assert json.loads((tmp_path / "soak.json").read_text()) == summary


def test_held_bytes_counts_each_storage_once():
    from types import SimpleNamespace

    from dbelief.cli.soak import held_bytes

    q = torch.zeros(10)  # 40 bytes; a view of it adds nothing
    obj = SimpleNamespace(q=q, view=q[2:5], parts={"k": torch.zeros(3, dtype=torch.float64)},
                          rows=[torch.zeros(2, dtype=torch.long)], net=torch.nn.Linear(2, 1),
                          name="ignored", count=3)
    assert held_bytes(obj) == 40 + 24 + 16 + (2 + 1) * 4


# ---------------------------------------------------------------------------- determinism
@pytest.mark.slow
def test_same_config_and_seed_give_the_same_eval_json(reference, tmp_path):
    train(tiny(*REF, tmp_path=tmp_path))
    assert (tmp_path / "eval.json").read_bytes() == (reference("tabular") / "eval.json").read_bytes()
    assert metric_rows(tmp_path / "metrics.csv") == metric_rows(reference("tabular") / "metrics.csv")
