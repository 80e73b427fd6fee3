"""End-to-end runs through Hydra's compose API, evaluation counting, and config errors."""

import csv
import json

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from dbelief.rl.evaluate import evaluate
from dbelief.runtime.loop import METRIC_FIELDS
from dbelief.cli.train import train

from conftest import make_cfg, tiny

METHODS = ["normal", "bias_init", "bias_combine", "jeffrey", "proposed"]


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS)
def test_short_run_every_method(method, tmp_path):
    cfg = tiny(f"method={method}", tmp_path=tmp_path)
    metrics = train(cfg)
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record == metrics
    for key in ("method", "learner", "seed", "episodes", "mean_return", "return_sem", "success_rate"):
        assert key in record
    assert record["method"] == method and record["learner"] == "tabular"
    assert record["episodes"] == 20
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "config.yaml").is_file()
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert list(rows[0])[: len(METRIC_FIELDS)] == METRIC_FIELDS
    assert int(rows[-1]["episodes"]) == 60 and len(rows) >= 3
    assert float(rows[-1]["table_keys"]) > 0


class CountingPolicy(TensorDictModuleBase):
    """Crashes at once in even envs, turns forever in odd ones, so episode lengths differ."""

    in_keys, out_keys = [], ["action"]

    def forward(self, td):
        B = td.batch_size[0]
        return td.set("action", torch.where(torch.arange(B) % 2 == 0, torch.full((B,), 2),
                                            torch.zeros(B, dtype=torch.long)))


def test_evaluation_counts_each_episode_once():
    from dbelief import make_env

    cfg = make_cfg("env.max_steps=5", "env.start=[6,0,3]")
    env = make_env(cfg, batch_size=4, start=cfg.env.start)
    out = evaluate(env, CountingPolicy(), episodes=10)
    # envs 0..3 get quotas 3, 3, 2, 2: crash episodes (-10) in envs 0, 2 -> 5 of them;
    # turning episodes (-5, truncated) in envs 1, 3 -> 5 of them. Counting whichever finished
    # first would have taken mostly crashes.
    assert out["episodes"] == 10
    assert out["mean_return"] == pytest.approx((5 * -10 + 5 * -5) / 10)
    assert out["success_rate"] == 0.0
    # how they ended: 5 crashes of one step, 5 time-outs of max_steps = 5 steps
    assert out["crash_rate"] == 0.5 and out["timeout_rate"] == 0.5
    assert out["mean_length"] == pytest.approx((5 * 1 + 5 * 5) / 10)


def test_unknown_method_lists_options():
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match="proposed"):
        make_cfg("method=propsed")


def test_misspelt_key_is_rejected():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="episdes"):
        make_cfg("train.episdes=5")


def test_bad_sizes_before_training(tmp_path):
    with pytest.raises(ValueError, match="train.num_envs"):
        train(tiny("train.num_envs=0", tmp_path=tmp_path))
    with pytest.raises(ValueError, match="beta"):
        train(tiny("method.revision.beta=0", tmp_path=tmp_path / "b"))
    assert not (tmp_path / "b" / "metrics.csv").exists()


@pytest.mark.slow
@pytest.mark.parametrize("backend", [None, "csv"])
def test_metrics_go_to_one_file_by_default(backend, tmp_path):
    """metrics.csv is the one metrics file: no TorchRL logger's logs/ (the default null, and
    csv, which means metrics.csv itself)."""
    extra = [] if backend is None else [f"logger.backend={backend}"]
    train(tiny("method=normal", *extra, tmp_path=tmp_path))
    assert not (tmp_path / "logs").exists()
    assert sorted(p.name for p in tmp_path.rglob("*.csv")) == ["metrics.csv"]
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert int(rows[-1]["episodes"]) == 60


def test_metrics_sink_writes_the_row_and_mirrors_it(tmp_path):
    """One place for a row: metrics.csv gets it, and the logger (where there is one) the same
    numbers as train/<column> at the row's episodes; the evaluation goes to the logger only."""
    from dbelief.runtime.metrics import MetricsCSV, MetricsSink

    class Recorder:
        def __init__(self):
            self.calls = []

        def log_scalar(self, name, value, step):
            self.calls.append((name, value, step))

    fields = ["episodes", "mean_return"]
    logger = Recorder()
    sink = MetricsSink(MetricsCSV(tmp_path / "metrics.csv", fields), logger)
    sink.write({"episodes": 20, "mean_return": -3.5, "note": "not a number"})
    sink.evaluation({"success_rate": 0.25}, step=20)
    assert list(csv.DictReader(open(tmp_path / "metrics.csv"))) == [{"episodes": "20", "mean_return": "-3.5"}]
    assert logger.calls == [("train/episodes", 20.0, 20), ("train/mean_return", -3.5, 20),
                            ("eval/success_rate", 0.25, 20)]
    quiet = MetricsSink(MetricsCSV(tmp_path / "b.csv", fields))  # no logger: the CSV alone
    quiet.write({"episodes": 5, "mean_return": 1.0})
    quiet.evaluation({"success_rate": 1.0}, step=5)
    assert len(list(csv.DictReader(open(tmp_path / "b.csv")))) == 1


def test_logger_backend_is_validated(tmp_path):
    with pytest.raises(ValueError, match="logger.backend"):
        train(tiny("logger.backend=mlflowx", tmp_path=tmp_path))
    assert not (tmp_path / "metrics.csv").exists()


def test_entry_points_do_not_import_one_another():
    """What two commands share lives in dbelief.rl or dbelief.runtime, never in a command; the
    exceptions are two commands that run another whole (soak trains through train's
    ``train``, belief_eval fits through fit's ``fit``), as pyproject.toml's independence
    contract of the commands lists them."""
    import ast
    from pathlib import Path

    import dbelief.cli

    runs_another = {"soak.py: dbelief.cli.train", "belief_eval.py: dbelief.cli.fit"}
    offenders = []
    for path in Path(dbelief.cli.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("dbelief.cli")]
    assert set(offenders) - runs_another == set()


@pytest.mark.slow
def test_tensorboard_logger_event_files_read_back(tmp_path):
    """logger.backend=tensorboard: the event files hold every metrics.csv row's success rate
    at its episode count, and the evaluation's."""
    pytest.importorskip("tensorboard", reason="the test extra installs tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    record = train(tiny("method=normal", "logger.backend=tensorboard", tmp_path=tmp_path))
    (run,) = (tmp_path / "logs").iterdir()
    events = EventAccumulator(str(run))
    events.Reload()
    scalars = events.Tags()["scalars"]
    assert {"train/success_rate", "train/mean_return", "train/env_steps", "eval/success_rate"} <= set(scalars)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    got = [(e.step, e.value) for e in events.Scalars("train/success_rate")]
    assert got == [(int(r["episodes"]), pytest.approx(float(r["success_rate"]))) for r in rows]
    (final,) = events.Scalars("eval/success_rate")
    assert final.step == 60 and final.value == pytest.approx(record["success_rate"])
    assert record == json.loads((tmp_path / "eval.json").read_text())


@pytest.mark.parametrize("command", ["train", "fit"])
def test_removed_method_exact_is_refused_in_one_line(command, tmp_path):
    """``method=exact`` (gone in 0.2: the exact filter is ``filter=exact method=normal``) gets
    one line naming the replacement and exit status 1, before any run dir is made; it is no
    option of the method group any more."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", f"dbelief.{command}", "method=exact", f"hydra.run.dir={tmp_path}/run"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: method=exact is gone: the exact joint filter is the filter group's now, use filter=exact method=normal"]
    assert not (tmp_path / "run").exists() and not (tmp_path / "outputs").exists()
    from dbelief.runtime.confhelp import config_groups
    from dbelief.runtime.paths import CONF_DIR
    assert "exact" not in config_groups(CONF_DIR)["method"]
