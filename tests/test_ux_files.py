"""No stray files (issue 22, item 4): a refused command leaves nothing behind, for every
command; a run holds no empty folders; rerunning into a finished run dir changes nothing in it
and says so."""

import pytest

from dbelief.cli.train import train

from conftest import tiny
from test_ux_errors import MISTAKES, run


@pytest.mark.slow
@pytest.mark.parametrize("command, args, says", MISTAKES, ids=[f"{c}:{a[0]}" for c, a, _ in MISTAKES])
def test_a_refused_command_leaves_nothing(command, args, says, monkeypatch, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    assert run(monkeypatch, work, command, *args) == 1
    assert sorted(str(p.relative_to(work)) for p in work.rglob("*")) == []


def test_a_refused_render_after_its_log_started_leaves_nothing(monkeypatch, tmp_path):
    """The issue's case: the render's Hydra dir (``.hydra/`` and ``render.log``) goes, and so
    does ``outputs/render/`` that Hydra made for it."""
    assert run(monkeypatch, tmp_path, "render", "render.methods=[factored/propsed]") == 1
    assert not (tmp_path / "outputs").exists()


@pytest.mark.slow
def test_a_run_holds_no_empty_folders(tmp_path):
    train(tiny("method=normal", "train.episodes=20", tmp_path=tmp_path))
    empty = [str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_dir() and not any(p.iterdir())]
    assert empty == []
    assert not (tmp_path / "logs").exists()  # metrics.csv is the one metrics file


@pytest.mark.slow
def test_rerunning_into_a_finished_run_changes_nothing(monkeypatch, tmp_path):
    run_dir = tmp_path / "run"
    overrides = [f"hydra.run.dir={run_dir}", "method=normal", "train.episodes=20", "train.num_envs=8",
                 "train.progress=false", "eval.episodes=10", "eval.num_envs=5"]
    assert run(monkeypatch, tmp_path, "train", *overrides) == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.suffix != ".log"}
    assert {"eval.json", "timing.json", "checkpoint.pt", "metrics.csv", "config.yaml"} <= before.keys()
    assert run(monkeypatch, tmp_path, "train", *overrides) == 0
    log = (run_dir / "train.log").read_text()
    assert "is a finished run" in log and "nothing in it changed" in log
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.suffix != ".log"}
    assert after == before  # sessions not counted up, eval.json not rewritten
