"""The documentation's Python examples run as written, and its links point at files that exist."""

import importlib.util
import json
import re
import statistics
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


@pytest.mark.parametrize("path", [p for p in PAGES if _blocks(p)], ids=lambda p: str(p.relative_to(ROOT)))
def test_python_examples_run(path, capsys):
    for block in _blocks(path):
        exec(compile(block, str(path), "exec"), {})


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_exist(path):
    text = path.read_text()
    assert "../shared" not in text and "shared/" not in text, f"{path.name} points outside the repository"
    for target in re.findall(r"\]\(([^)#\s]+)", text):
        if "://" in target:
            continue
        assert (path.parent / target).exists(), f"{path.name} links to missing {target}"


def test_study_random_policy_script(capsys):
    """docs/why_table1/random_policy.py runs and counts every episode as crash, time-out or success."""
    import runpy

    script = runpy.run_path(str(ROOT / "docs" / "why_table1" / "random_policy.py"))
    ends = script["main"](["--episodes", "300", "--envs", "32", "--start", "any"])
    assert ends["episodes"] == 300 and ends["start"] == "any"
    assert ends["success_rate"] + ends["crash_rate"] + ends["timeout_rate"] == pytest.approx(1.0)
    assert 1 <= ends["mean_length"] <= 200 and ends["crash_rate"] > 0.5


def _readme_results() -> list[list[str]]:
    """The cells of the README's "Results in one table", one list per row, markup removed."""
    section = (ROOT / "README.md").read_text().split("## Results in one table", 1)[1]
    return _doc_table(section, "| belief")


def _report_row(path: Path, **match) -> dict:
    import csv

    rows = [r for r in csv.DictReader(path.open()) if all(r.get(k, v) == v for k, v in match.items())]
    assert len(rows) == 1, (path, match, rows)
    return rows[0]


def _success_return(row: dict) -> str:
    return f"{100 * float(row['success_rate']):.1f} %, {float(row['mean_return']):.2f}".replace(".0 %", " %")


def test_readme_results_table_equals_its_data():
    """The README's summary quotes the data files it came from: the NLL column
    docs/belief_eval/belief_eval.json, the QMDP column docs/qmdp_table/report.csv, the DQN
    column docs/results_deep/deep.json (the current code's runs) and, for `proposed`,
    docs/dqn_table/report.csv (the current code's runs too)."""
    import json

    rows = _readme_results()
    labels = ["factored/normal", "factored/proposed", "projected/normal", "projected/observation_fit",
              "exact/normal"]
    nll = json.loads((ROOT / "docs" / "belief_eval" / "belief_eval.json").read_text())
    for row, label in zip(rows, labels):
        assert row[1] == f"{nll[label]['nll']:.3f}", (label, row[1])
    qmdp, dqn = ROOT / "docs" / "qmdp_table" / "report.csv", ROOT / "docs" / "dqn_table" / "report.csv"
    for i, label in ((0, "factored/normal"), (1, "factored/proposed"), (2, "projected/normal"),
                     (4, "exact/normal")):
        filt, method = label.split("/")
        assert rows[i][2].startswith(_success_return(_report_row(qmdp, filter=filt, method=method))), label
    # DQN: the current code's runs (docs/results_deep/deep.json, 1x budget, seeds 0-2; the
    # method table docs/dqn_table for `proposed`)
    deep = json.loads((ROOT / "docs" / "results_deep" / "deep.json").read_text())
    for i, row in ((0, "dqn_factored"), (2, "dqn_projected"), (4, "dqn_exact")):
        runs = list(deep[row]["1"].values())
        cell = (f"{100 * statistics.fmean(r['success'] for r in runs):.1f} %, "
                f"{statistics.fmean(r['return'] for r in runs):.2f} ({len(runs)} seeds)")
        assert rows[i][3] == cell, (row, rows[i][3], cell)
    proposed = _report_row(dqn, method="proposed")
    assert rows[1][3] == f"{_success_return(proposed)} ({proposed['seeds']} seeds)", rows[1][3]


def test_deep_table_equals_its_data():
    """docs/results_deep.md's table is the one its study script prints from deep.json."""
    doc = (ROOT / "docs" / "results_deep.md").read_text()
    study = _study("docs/results_deep/deep_study.py")
    data = json.loads((ROOT / "docs" / "results_deep" / "deep.json").read_text())
    assert study.table(data) in doc


def test_scale_table_equals_its_data():
    """docs/results_scale.md's table is the one docs/results_scale/scale_study.py prints from the
    record it wrote (docs/results_scale/scale.json)."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("scale_study", ROOT / "docs" / "results_scale" / "scale_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    results = json.loads((ROOT / "docs" / "results_scale" / "scale.json").read_text())
    assert study.table(results) in (ROOT / "docs" / "results_scale.md").read_text()
    assert [r["free_cells"] for r in results.values()] == sorted(r["free_cells"] for r in results.values())


def _study(path: str):
    spec = importlib.util.spec_from_file_location(Path(path).stem, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_correlated_dqn_rows_are_grouped_by_the_runs_margin(tmp_path):
    """correlated_study.py --dqn reads each run's learner.demo_margin_over from its config.yaml
    (``shown`` where the key predates it) and makes a row per c and margin."""
    corr = _study("docs/results_rocksample/correlated_study.py")
    runs = {"c0.9_factored_s0": (None, 1.0), "c0.9_factored_s1": (None, 3.0),
            "c0.9_exact_s0": ("best", 5.0), "c0.9_factored_s2": ("best", 7.0),
            "c0.9_jeffrey_s0": ("best", 2.0), "c0.9_bias_combine_s0": ("best", 4.0)}
    for name, (over, ret) in runs.items():
        d = tmp_path / name
        d.mkdir()
        learner = "learner:\n  name: dqn\n" + (f"  demo_margin_over: {over}   # a comment\n" if over else "")
        (d / "config.yaml").write_text(learner)
        (d / "eval.json").write_text(json.dumps({"mean_discounted_return": ret}))
    record = corr.dqn_returns([tmp_path])
    assert list(record) == ["0.9"] and list(record["0.9"]) == ["shown", "best"]
    assert record["0.9"]["shown"]["factored"]["per_seed"] == [1.0, 3.0]
    assert record["0.9"]["shown"]["factored"]["discounted_sem"] == pytest.approx(1.0)
    assert record["0.9"]["best"] == {"factored": {"per_seed": [7.0], "discounted": 7.0, "discounted_sem": None},
                                     "bias_combine": {"per_seed": [4.0], "discounted": 4.0, "discounted_sem": None},
                                     "jeffrey": {"per_seed": [2.0], "discounted": 2.0, "discounted_sem": None},
                                     "exact": {"per_seed": [5.0], "discounted": 5.0, "discounted_sem": None}}
    # Columns: factored, bias_combine, jeffrey, proposed, projected, exact.
    assert ("| 0.9 | best | 7.00 (1 seed) | 4.00 (1 seed) | 2.00 (1 seed) | — | — | 5.00 (1 seed) | 7.00 ; 4.00 ; 2.00 ; — ; — ; 5.00 |"
            in corr.dqn_table(record))


@pytest.mark.parametrize("record", ["drqn_7_8.json", "drqn_best_7_8.json", "drqn_11_11.json"])
def test_rocksample_drqn_figures_are_their_records(record):
    """The DRQN figures of docs/results_rocksample.md are their records' mean ± SEM and seeds."""
    data = json.loads((ROOT / "docs" / "results_rocksample" / record).read_text())
    doc = " ".join((ROOT / "docs" / "results_rocksample.md").read_text().split())
    seeds = ", ".join(f"{r['discounted']:.2f}" for r in data["runs"])
    assert f"{data['discounted']:.2f} ± {data['discounted_sem']:.2f} ({seeds}" in doc
    values = [r["discounted"] for r in data["runs"]]
    assert data["discounted"] == pytest.approx(statistics.fmean(values))
    assert data["discounted_sem"] == pytest.approx(statistics.stdev(values) / len(values) ** 0.5)


def test_rocksample_tables_equal_their_data():
    """docs/results_rocksample.md's tables are the ones its two study scripts print from the
    records beside them (rocksample.json, the pomdp_py records, correlated_nll.json,
    correlated_qmdp.json, correlated_dqn.json)."""
    folder = ROOT / "docs" / "results_rocksample"
    doc = (ROOT / "docs" / "results_rocksample.md").read_text()
    study = _study("docs/results_rocksample/rocksample_study.py")
    peers = study.load_peers()
    assert study.table(json.loads((folder / "rocksample.json").read_text()), peers) in doc
    assert study.peer_rules_table(peers) in doc
    corr = _study("docs/results_rocksample/correlated_study.py")
    assert corr.table(json.loads((folder / "correlated_nll.json").read_text())) in doc
    assert corr.qmdp_table(json.loads((folder / "correlated_qmdp.json").read_text())) in doc
    assert corr.dqn_table(json.loads((folder / "correlated_dqn.json").read_text())) in doc


def _doc_table(doc: str, header: str) -> list[list[str]]:
    """The cells of the markdown table whose header line starts with ``header``, one list per
    row, markup removed and the typographic minus read as ``-``."""
    lines = doc.split("\n" + header, 1)[1].split("\n\n", 1)[0].splitlines()[2:]
    return [[c.strip().replace("*", "").replace("−", "-") for c in r.strip("|").split("|")] for r in lines]


def _return_success(row: dict) -> str:
    """A report row's "return ± SEM, success ± SEM" (no SEMs over one seed)."""
    if row["seeds"] == "1":
        return f"{float(row['mean_return']):.2f}, {100 * float(row['success_rate']):.1f} %"
    return (f"{float(row['mean_return']):.2f} ± {float(row['return_sem']):.2f}, "
            f"{100 * float(row['success_rate']):.1f} % ± {100 * float(row['success_sem']):.1f}")


def test_results_method_table_equals_its_data():
    """docs/results.md's five-method table: its DQN column is docs/dqn_table/report.csv (the
    current code's runs) and its QMDP column docs/qmdp_table/report.csv, row for row."""
    doc = (ROOT / "docs" / "results.md").read_text()
    rows = _doc_table(doc, "| method | tabular")
    dqn, qmdp = ROOT / "docs" / "dqn_table" / "report.csv", ROOT / "docs" / "qmdp_table" / "report.csv"
    assert [r[0] for r in rows] == ["normal", "bias_init", "bias_combine", "jeffrey", "proposed"]
    for r in rows:
        d = _report_row(dqn, method=r[0])
        assert d["seeds"] == "3" and r[2] == _return_success(d), (r[0], r[2])
        assert r[3] == _return_success(_report_row(qmdp, filter="factored", method=r[0])), (r[0], r[3])


def test_results_filters_dqn_table_equals_its_data():
    """docs/results_filters.md's DQN table is docs/dqn_filters/report.csv, row for row (the
    report's config column tells the 256-env runs from the 64-env ones)."""
    import csv

    doc = (ROOT / "docs" / "results_filters.md").read_text()
    rows = _doc_table(doc, "| filter | method | envs | seeds | DQN return")
    data = list(csv.DictReader((ROOT / "docs" / "dqn_filters" / "report.csv").open()))
    assert len(rows) == len(data) == 9
    for r in rows:
        envs = [d for d in data if d["filter"] == r[0] and d["method"] == r[1]
                and ("num_envs=256" in d["config"]) == (r[2] == "256")]
        assert len(envs) == 1, r
        assert r[3] == envs[0]["seeds"] and r[4] == _return_success(envs[0]), r
