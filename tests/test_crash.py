"""Crash safety under SIGKILL: a training run killed at random moments -- writes of
its checkpoint included -- always leaves a readable run dir, the same command resumes it from
its last checkpoint, and the finished run's eval.json is the uninterrupted run's."""

import csv
import filecmp
import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import yaml
import pytest

from dbelief.cli.train import train
from dbelief.runtime.checkpoint import load_checkpoint

from conftest import make_cfg

ROOT = Path(__file__).resolve().parents[1]
# Short episodes and a checkpoint every 4 episodes (a few steps of 8 envs), so that kills land
# in checkpoint writes as well as between them.
CRASH = ["method=normal", "env.max_steps=30", "train.episodes=120", "train.num_envs=8",
         "train.log_interval=8", "train.checkpoint_interval=4", "train.progress=false",
         "eval.episodes=8", "eval.num_envs=4"]
TIMING = {"env_steps_per_s", "updates_per_s", "wall_time_s"}


def readable(out: Path, header: list[str]) -> int | None:
    """Assert that ``out`` is a run dir that the same command can take up again; return the
    episodes of its checkpoint (None where the run was killed before its first one)."""
    names = {p.name for p in out.iterdir()} if out.is_dir() else set()
    if "checkpoint.pt" not in names:
        # killed before the first checkpoint: nothing that a fresh start would refuse
        assert not names & {"config.yaml", "metrics.csv", "eval.json", "timing.json"}, names
        return None
    episodes = load_checkpoint(out / "checkpoint.pt")["episodes"]  # raises if damaged
    if "config.yaml" in names:
        assert yaml.safe_load((out / "config.yaml").read_text())["output_dir"] == str(out)
    if "metrics.csv" in names:
        with open(out / "metrics.csv", newline="") as f:
            rows = list(csv.reader(f))
        assert not rows or rows[0] == header
        assert all(len(r) == len(header) and all(r) for r in rows[1:]), rows
    for name in ("eval.json", "timing.json"):
        if name in names:
            json.loads((out / name).read_text())
    return episodes


def resumed_from(out: Path) -> list[int]:
    log = out / "train.log"
    text = log.read_text() if log.is_file() else ""
    return [int(n) for n in re.findall(r"resuming \S+ from episode (\d+)", text)]


def metric_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume(tmp_path):
    reference = tmp_path / "reference"
    train(make_cfg(*CRASH, f"output_dir={reference}"))
    with open(reference / "metrics.csv", newline="") as f:
        header = next(csv.reader(f))

    out = tmp_path / "run"
    overrides = [*CRASH, f"output_dir={out}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CRASH_RUN_LOG": str(out / "train.log")}
    driver = subprocess.Popen([sys.executable, str(ROOT / "tests" / "crash_driver.py"), *overrides],
                              cwd=tmp_path, env=env, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    rng = random.Random(13)
    # Kill moments as shares of the reference's training time, so that the ten kills together
    # stop the run well before its end whatever the machine's speed (each loses the episodes
    # since its last checkpoint, too).
    span = json.loads((reference / "timing.json").read_text())["train_time_s"] / 15
    # [delay after training starts, or None; k: die half-way through the k-th checkpoint write]
    trials = [[None, 1]]  # the very first checkpoint (before config.yaml exists)
    trials += [[rng.uniform(0.0, span), None] for _ in range(10)]
    trials[3:3] = [[None, 2]]
    trials[8:8] = [[None, 4]]
    try:
        checkpoint, kills, torn = None, 0, 0
        for delay, k in trials:
            driver.stdin.write(json.dumps([delay, k]) + "\n")
            driver.stdin.flush()
            result = json.loads(driver.stdout.readline())
            assert result["killed"], (delay, k, result, (tmp_path / "child.log").read_text()[-3000:])
            kills += 1
            torn += any(out.glob(".checkpoint.pt.*.tmp"))
            before, seen = checkpoint, len(resumed_from(out))
            checkpoint = readable(out, header)
            resumes = resumed_from(out)
            if len(resumes) > seen:  # this start got as far as resuming: from the last checkpoint
                assert resumes[-1] == before
            if checkpoint is not None and before is not None:
                assert checkpoint >= before
        driver.stdin.write(json.dumps([None, None]) + "\n")  # the same command, left to finish
        driver.stdin.flush()
        assert json.loads(driver.stdout.readline()) == {"killed": False, "exit": 0}
    finally:
        driver.stdin.close()
        driver.wait(timeout=60)
    assert kills >= 10 and torn >= 3  # the three kills inside a checkpoint write left a torn file
    assert resumed_from(out)[-1] == checkpoint
    assert filecmp.cmp(reference / "eval.json", out / "eval.json", shallow=False)
    assert metric_rows(reference / "metrics.csv") == metric_rows(out / "metrics.csv")
    assert not list(out.glob(".*.tmp"))  # the torn temporaries were cleaned up
