"""``python -m dbelief.report SWEEP --html`` (issue 22, item 8): one self-contained
``report.html`` with the table, the curves and the belief GIF of each row's best run as data
URIs, checked in a real headless browser (Debian's ``chromium``; skipped, saying so, where it is
absent; ``.ci/run`` installs it)."""

import re
import shutil
import subprocess

import pytest

from dbelief.cli import report as report_cli
from dbelief.cli.train import train

from conftest import tiny

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """Two configs (tabular and QMDP), the tabular one with two seeds."""
    root = tmp_path_factory.mktemp("sweep")
    for name, overrides in (("0_tab_s0", ["method=normal", "seed=0"]), ("1_tab_s1", ["method=normal", "seed=1"]),
                            ("2_qmdp", ["learner=qmdp", "method=normal"])):
        train(tiny(*overrides, "train.episodes=20", tmp_path=root / name))
    return root


@pytest.mark.slow
def test_best_run_of_each_row(sweep):
    best = report_cli.best_runs([sweep])
    assert sorted(k[2] for k in best) == ["qmdp", "tabular"]
    tab = next(r for k, r in best.items() if k[2] == "tabular")
    others = [r for r in report_cli.collect_runs([sweep])[0] if r.config["learner"]["name"] == "tabular"]
    assert (tab.eval["success_rate"], tab.eval["mean_return"]) == max(
        (r.eval["success_rate"], r.eval["mean_return"]) for r in others)


@pytest.mark.slow
def test_the_page_holds_everything(sweep, tmp_path, monkeypatch):
    """Structure, with the renders replaced by a small GIF of our own (fast)."""
    from PIL import Image

    def fake_gif(run, out, steps=60):
        out.mkdir(parents=True)
        Image.new("RGB", (8, 8), "purple").save(out / "render.gif")
        return out / "render.gif"

    monkeypatch.setattr(report_cli, "render_gif", fake_gif)
    assert report_cli.main([str(sweep), "--html", "--out", str(tmp_path)]) == 0
    page = (tmp_path / "report.html").read_text()
    srcs = re.findall(r"src='([^']*)'", page)
    assert len(srcs) == 3 and all(s.startswith("data:image/") for s in srcs)  # curves + 2 GIFs
    assert page.count("data:image/gif;base64,") == 2 and "<table id='results'>" in page
    assert "factored/normal/qmdp" in page and "factored/normal/tabular" in page


@pytest.mark.slow
def test_the_page_in_a_headless_browser(sweep, tmp_path):
    if CHROMIUM is None:
        pytest.skip("no chromium on PATH (Debian: apt-get install -y chromium; .ci/run installs it)")
    assert report_cli.main([str(sweep), "--html", "--out", str(tmp_path)]) == 0
    page = tmp_path / "report.html"
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(page, alone / "report.html")  # nothing beside it: self-contained
    done = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
                           "--dump-dom", (alone / "report.html").as_uri()], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    dom = done.stdout
    assert 'data-images-loaded="3"' in dom, dom[:500]  # the curves and both GIFs decoded
    assert dom.count("<tr>") == 3  # the header and the two rows
