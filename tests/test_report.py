"""dbelief.cli.report and the sweep launchers (issue: experiments at scale)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dbelief.cli.report import collect_runs, main, write_against, write_report

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "train.episodes=12", "train.num_envs=4", "train.log_interval=4", "train.progress=false",
    "eval.episodes=4", "eval.num_envs=2",
]


def fake_run(d: Path, method="normal", seed=0, episodes=100, ret=-50.0, success=0.25, eval_text=None):
    d.mkdir(parents=True)
    cfg = {"method": {"name": method}, "learner": {"name": "tabular"}, "seed": seed,
           "train": {"episodes": episodes}, "eval": {"episodes": 10}, "env": {"p": 0.3}}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    record = {"method": method, "learner": "tabular", "seed": seed, "episodes": 10,
              "mean_return": ret, "return_sem": 1.0, "success_rate": success}
    (d / "eval.json").write_text(eval_text if eval_text is not None else json.dumps(record))
    (d / "metrics.csv").write_text(
        "episodes,env_steps,mean_return,success_rate\n"
        f"50,500,{ret - 10},{success / 4}\n100,1000,{ret},{success}\n"
    )


def test_table_values_and_half_final(tmp_path):
    fake_run(tmp_path / "a", seed=0, ret=-40.0, success=0.2)
    fake_run(tmp_path / "b", seed=1, ret=-60.0, success=0.4)
    out = write_report([tmp_path])
    (row,) = out["rows"]
    assert row["seeds"] == 2 and row["mean_return"] == pytest.approx(-50.0)
    assert row["return_sem"] == pytest.approx(10.0)  # std 14.14 / sqrt 2
    assert row["success_rate"] == pytest.approx(0.3)
    # success 0.05 at 50 episodes is below half of final (0.1 / 0.2): first reached at 100
    assert row["episodes_to_half_final"] == pytest.approx(100.0)
    assert (tmp_path / "report.md").is_file() and (tmp_path / "learning_curves.png").stat().st_size > 0


@pytest.mark.slow
def test_episode_ends_and_reevaluations(tmp_path):
    """The crash / time-out rates and mean length are averaged over seeds (n/a for evaluations
    without them); --eval-file reports each run's reeval.json instead."""
    for seed, (crash, length) in enumerate(((0.7, 10.0), (0.5, 30.0))):
        fake_run(tmp_path / f"r{seed}", seed=seed)
        record = json.loads((tmp_path / f"r{seed}" / "eval.json").read_text())
        record.update(mean_return=-20.0 - seed, crash_rate=crash, timeout_rate=1 - crash - 0.25, mean_length=length)
        (tmp_path / f"r{seed}" / "reeval.json").write_text(json.dumps(record))
    (row,) = write_report([tmp_path])["rows"]
    assert math.isnan(row["crash_rate"]) and row["mean_return"] == -50.0
    assert "| n/a % / n/a % | n/a |" in (tmp_path / "report.md").read_text()
    (row,) = write_report([tmp_path], eval_file="reeval.json")["rows"]
    assert row["crash_rate"] == pytest.approx(0.6) and row["timeout_rate"] == pytest.approx(0.15)
    assert row["mean_length"] == 20.0 and row["mean_return"] == -20.5
    assert "| 60.0 % / 15.0 % | 20.0 |" in (tmp_path / "report.md").read_text()
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--eval-file", "../eval.json"])


def test_no_runs_is_a_clear_message(tmp_path):
    with pytest.raises(ValueError, match="no complete runs"):
        write_report([tmp_path])


def test_half_written_and_mixed_runs_are_named(tmp_path):
    fake_run(tmp_path / "good0", seed=0)
    fake_run(tmp_path / "good1", seed=1)
    fake_run(tmp_path / "broken", seed=2, eval_text='{"method": "normal", "mean_ret')
    fake_run(tmp_path / "other", seed=3, episodes=999)
    (tmp_path / "crashed" / ".hydra").mkdir(parents=True)
    (tmp_path / "crashed" / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"seed": 4}))
    out = write_report([tmp_path])
    text = "\n".join(out["problems"])
    assert "broken" in text and "half-written" in text
    assert "crashed" in text and "no eval.json" in text
    # The run with another config is an experiment of its own, neither averaged in nor set aside.
    rows = [(r["method"], r["config"], r["seeds"], r["seed_list"], r["train_episodes"]) for r in out["rows"]]
    assert rows == [("normal", "train.episodes=100", 2, "0 1", 100),
                    ("normal", "train.episodes=999", 1, "3", 999)]
    md = (tmp_path / "report.md").read_text()
    assert "Problems" in md and "`train.episodes=999`" in md


def test_each_config_is_its_own_row(tmp_path):
    fake_run(tmp_path / "a0", method="normal", seed=0)
    fake_run(tmp_path / "a1", method="normal", seed=1, ret=-70.0)
    fake_run(tmp_path / "b0", method="normal", seed=0, episodes=20000, ret=10.0)
    fake_run(tmp_path / "p0", method="proposed", seed=0, episodes=20000)
    # settings that do not enter the result keep runs together
    cfg = yaml.safe_load((tmp_path / "a1" / "config.yaml").read_text())
    cfg["train"].update(log_interval=7, progress=False)
    cfg["output_dir"] = "/somewhere/else"
    (tmp_path / "a1" / "config.yaml").write_text(yaml.safe_dump(cfg))
    out = write_report([tmp_path])
    got = [(r["method"], r["config"], r["seeds"], r["mean_return"]) for r in out["rows"]]
    assert got == [("normal", "train.episodes=100", 2, -60.0),
                   ("normal", "train.episodes=20000", 1, 10.0),
                   ("proposed", "", 1, -50.0)]  # one config only: nothing to tell apart
    assert not out["problems"]


@pytest.mark.parametrize("other_return, same", [(-50.0, "the same"), (-20.0, "a DIFFERENT")])
def test_duplicate_seeds_count_once_and_are_named(tmp_path, other_return, same):
    fake_run(tmp_path / "a", seed=0, ret=-50.0)
    fake_run(tmp_path / "b", seed=0, ret=other_return)
    fake_run(tmp_path / "c", seed=1, ret=-70.0)
    out = write_report([tmp_path])
    (row,) = out["rows"]
    assert (row["seeds"], row["duplicates"], row["seed_list"]) == (2, 1, "0 1")
    assert row["mean_return"] == pytest.approx(-60.0)  # a (kept) and c; b is left out
    (problem,) = out["problems"]
    assert problem.startswith("DUPLICATE SEED: factored/normal/tabular: seed 0") and same in problem
    assert str(tmp_path / "b") in problem
    assert "2 (+1 DUPLICATE)" in (tmp_path / "report.md").read_text()


def test_all_zero_success_axis_spans_zero_to_one(tmp_path):
    fake_run(tmp_path / "a", seed=0, success=0.0)
    fake_run(tmp_path / "b", seed=1, success=0.0)
    out = write_report([tmp_path])
    lo, hi = out["limits"]["success_rate"]
    assert lo <= 0 < 1 <= hi < 1.1


def test_demonstration_episodes_are_not_the_learners(tmp_path):
    """metrics.csv of a learner with demonstrations: the curve and "episodes to half final
    success" count its own episodes (episodes - demo_episodes) and its own success only."""
    fake_run(tmp_path / "a", seed=0)
    (tmp_path / "a" / "metrics.csv").write_text(
        "episodes,env_steps,mean_return,success_rate,demo_episodes,demo_mean_return,demo_success_rate\n"
        "50,500,nan,nan,50,40.0,0.9\n"          # demonstrations only: no point of the learner's
        "100,1000,-60.0,0.1,50,nan,nan\n"       # its own 50 episodes
        "150,1500,-20.0,0.4,50,nan,nan\n"       # 100: half of its final 0.4 first reached here
    )
    (run,), _ = collect_runs([tmp_path])
    assert run.curve["episodes"].tolist() == [50.0, 100.0]
    assert run.curve["success_rate"].tolist() == [0.1, 0.4]
    (row,) = write_report([tmp_path])["rows"]
    assert row["episodes_to_half_final"] == 100.0


def revision_run(d: Path, method: str, beta: float, r: float, seed: int, ret: float, success: float):
    fake_run(d, method=method, seed=seed, ret=ret, success=success)
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    cfg["method"]["revision"] = {"beta": beta, "r": r, "threshold": 0.1 if method == "jeffrey" else None}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))


def test_against_a_config_key(tmp_path):
    """--against method.revision.beta: one line per method and r (r varies within a method),
    one point per beta, mean and SEM over seeds; the threshold, which only tells the methods
    apart, does not split the lines."""
    for m, rets in (("jeffrey", {0.1: (-10.0, -20.0), 0.5: (-100.0, -100.0)}),
                    ("bias_combine", {0.1: (5.0, 15.0), 0.5: (-50.0, -70.0)})):
        for beta, pair in rets.items():
            for seed, ret in enumerate(pair):
                revision_run(tmp_path / f"{m}_{beta}_{seed}", m, beta, 1.0, seed, ret, 0.5 * seed)
    revision_run(tmp_path / "jeffrey_r0", "jeffrey", 0.1, 0.0, 0, -1.0, 1.0)
    out = write_against([tmp_path], "method.revision.beta")
    ret = {(p["line"], p["method.revision.beta"]): (p["mean"], p["seeds"]) for p in out["panels"]["mean return"]}
    assert ret == {
        ("factored/bias_combine/tabular [method.revision.r=1.0]", 0.1): (10.0, 2),
        ("factored/bias_combine/tabular [method.revision.r=1.0]", 0.5): (-60.0, 2),
        ("factored/jeffrey/tabular [method.revision.r=0.0]", 0.1): (-1.0, 1),
        ("factored/jeffrey/tabular [method.revision.r=1.0]", 0.1): (-15.0, 2),
        ("factored/jeffrey/tabular [method.revision.r=1.0]", 0.5): (-100.0, 2),
    }
    sem = {(p["line"], p["method.revision.beta"]): p["sem"] for p in out["panels"]["mean return"]}
    assert sem[("factored/bias_combine/tabular [method.revision.r=1.0]", 0.5)] == pytest.approx(10.0)
    succ = {p["line"]: p["mean"] for p in out["panels"]["success rate"] if p["method.revision.beta"] == 0.5}
    assert set(succ.values()) == {0.25}
    rows = (tmp_path / "against_method.revision.beta.csv").read_text().splitlines()
    assert rows[0] == "measure,line,method.revision.beta,seeds,mean,sem" and len(rows) == 1 + 2 * 5
    assert (tmp_path / "against_method.revision.beta.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="config key 'method.revision.betta'"):
        write_against([tmp_path], "method.revision.betta")


def test_against_belief_eval_sweep(tmp_path, capsys):
    """A belief_eval sweep (dirs with belief_eval.json, config in .hydra/): the NLL of each
    filter/method against the swept key; no training report is written."""
    for i, (beta, nll) in enumerate(((0.01, 1.5), (0.5, 3.0))):
        d = tmp_path / str(i)
        (d / ".hydra").mkdir(parents=True)
        (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(
            {"seed": 0, "belief_eval": {"revision": {"beta": beta, "r": None}}}))
        (d / "belief_eval.json").write_text(json.dumps(
            {"factored/normal": {"nll": 1.39}, "factored/proposed": {"nll": nll}}))
    assert main([str(tmp_path), "--against", "belief_eval.revision.beta"]) == 0
    assert not (tmp_path / "report.md").exists()
    got = {(p["line"], p["belief_eval.revision.beta"]): p["mean"]
           for p in write_against([tmp_path], "belief_eval.revision.beta")["panels"]["belief NLL (nats/step)"]}
    assert got == {("factored/normal", 0.01): 1.39, ("factored/normal", 0.5): 1.39,
                   ("factored/proposed", 0.01): 1.5, ("factored/proposed", 0.5): 3.0}


def sweep(tmp_path: Path, launcher: str) -> Path:
    out = tmp_path / launcher
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "dbelief.cli.train", "-m", "method=normal,proposed", "seed=0",
           f"hydra/launcher={launcher}", f"hydra.sweep.dir={out}", *TINY]
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, timeout=300)
    return out


@pytest.mark.slow
def test_joblib_and_submitit_local_sweeps_give_same_report(tmp_path):
    reports = {}
    for launcher in ("local", "slurm_local"):
        d = sweep(tmp_path, launcher)
        runs, problems = collect_runs([d])
        assert not problems, problems
        reports[launcher] = write_report([d])
        assert (d / "report.csv").is_file()
    a, b = (reports[k]["rows"] for k in ("local", "slurm_local"))
    assert [(r["method"], r["learner"], r["seeds"]) for r in a] == [(r["method"], r["learner"], r["seeds"]) for r in b]
    assert [list(r) for r in a] == [list(r) for r in b]
    # same seeds and config: the runs are the same runs whichever launcher ran them
    assert [r["mean_return"] for r in a] == [r["mean_return"] for r in b]


@pytest.mark.parametrize("preset, learner", [("paper_table", "tabular"), ("dqn_table", "dqn"), ("optuna_revision", "tabular"),
    ("why_key", "tabular"), ("why_budget", "tabular"), ("why_start", "tabular"), ("why_beta", "qmdp"),
    ("why_demo", "dqn"), ("why_explore", "tabular")])
def test_experiment_presets_compose(preset, learner):
    from conftest import make_cfg

    cfg = make_cfg(f"+experiment={preset}")
    assert cfg.learner.name == learner
    if preset == "why_explore":
        assert cfg.learner.q_init == 100.0 and cfg.method.name == "normal"
    if preset == "why_start":
        assert cfg.env.start == "any"


def test_belief_eval_preset_composes():
    from conftest import make_cfg

    cfg = make_cfg("+experiment=why_beta_nll", config="belief_eval")
    assert list(cfg.belief_eval.methods) == ["normal", "bias_combine", "jeffrey", "proposed"]
    assert cfg.belief_eval.revision.beta is None   # the sweeper sets it per job
