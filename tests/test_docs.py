"""The documentation's Python examples run as written, and its links point at files that exist."""

import re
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
