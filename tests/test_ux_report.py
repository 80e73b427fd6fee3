"""Reports that say what they show (issue 22, item 8): a planner sweep has no training curves
and the report says so instead of embedding empty axes; series at the same values stay
visible (markers of their own, staggered, and a sideways shift of the points)."""

import json

import yaml

from dbelief.cli.report import write_against, write_report

from test_report import fake_run


def planner_run(d, method="normal", seed=0):
    d.mkdir(parents=True)
    cfg = {"method": {"name": method}, "learner": {"name": "qmdp"}, "seed": seed,
           "train": {"episodes": 0}, "eval": {"episodes": 10}}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    (d / "eval.json").write_text(json.dumps({"method": method, "learner": "qmdp", "seed": seed, "episodes": 10,
                                             "mean_return": 70.0, "return_sem": 1.0, "success_rate": 1.0}))
    (d / "metrics.csv").write_text("episodes,env_steps,mean_return,success_rate\n")  # no training rows


def test_a_planner_sweep_has_no_curves_picture(tmp_path):
    planner_run(tmp_path / "a", seed=0)
    planner_run(tmp_path / "b", seed=1)
    out = write_report([tmp_path])
    md = (tmp_path / "report.md").read_text()
    assert "No training curves: planners" in md and "factored/normal/qmdp" in md
    assert "learning_curves.png" not in md and not (tmp_path / "learning_curves.png").exists()
    assert out["limits"] is None


def test_a_mixed_sweep_plots_the_trained_and_names_the_planners(tmp_path):
    fake_run(tmp_path / "t0", seed=0)
    planner_run(tmp_path / "p0")
    write_report([tmp_path])
    md = (tmp_path / "report.md").read_text()
    assert "![learning curves](learning_curves.png)" in md and (tmp_path / "learning_curves.png").is_file()
    assert "No training curves: planners (no training, train.episodes=0): factored/normal/qmdp." in md


def test_equal_series_stay_visible(tmp_path, monkeypatch):
    """Two rows with the same curve: different markers at different points; two lines of an
    against plot at the same values: shifted apart on the page."""
    import matplotlib.axes

    fake_run(tmp_path / "a", method="normal")
    fake_run(tmp_path / "b", method="jeffrey")  # the same numbers
    plotted = []
    plot = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot",
                        lambda self, *a, **kw: plotted.append(kw) or plot(self, *a, **kw))
    write_report([tmp_path])
    styles = {(kw["marker"], kw["markevery"]) for kw in plotted}
    assert len({m for m, _ in styles}) == 2 and len({e for _, e in styles}) == 2

    drawn = []
    errorbar = matplotlib.axes.Axes.errorbar

    def spy(self, x, y, *a, **kw):
        bars = errorbar(self, x, y, *a, **kw)
        drawn.append(bars.lines[0].get_transform().transform([(x[0], y[0])])[0])
        return bars

    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar", spy)
    for d in (tmp_path / "a", tmp_path / "b"):
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        cfg["env"]["p"] = 0.3
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    write_against([tmp_path], "env.p")
    (a, b) = drawn[:2]
    assert a[1] == b[1] and abs(a[0] - b[0]) > 1  # same value, a few pixels apart
