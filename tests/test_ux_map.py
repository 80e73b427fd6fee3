"""Maps from files (issue 22, item 5): ``env.map_file=PATH`` reads a text file of rows (comments
are ``#`` and a space); a string given to ``env.map`` is refused naming ``env.map`` and
``env.map_file``."""

import filecmp

import pytest

from dbelief.cli.train import train
from dbelief.domains.fetch.grid import fetch_map, read_map_file
from dbelief.rl.builders import make_env

from conftest import make_cfg, tiny

ROWS = ["11#22", "11c22", "##c##", "hhhhh"]
SMALL = ["env.areas=1c2h", "env.target=[0,0]", "env.object=[0,4]"]


@pytest.fixture
def map_file(tmp_path):
    path = tmp_path / "small.map"
    path.write_text("# two rooms above a hall\n#\n\n" + "\n".join(f"{r}  " for r in ROWS) + "\n# end\n")
    return path


def test_the_file_is_read_as_rows(map_file):
    # '#' and a space is a comment; '##c##' (a row that starts with a wall) is a row
    assert read_map_file(map_file) == ROWS
    m = fetch_map({"map_file": str(map_file), "areas": "1c2h", "target": [0, 0], "object": [0, 4]})
    assert list(m.map) == ROWS


def test_a_run_on_a_map_file_is_the_run_on_its_rows(map_file, tmp_path):
    env = make_env(make_cfg(*SMALL, f"+env.map_file={map_file}"), 2)
    assert list(env.base_env.map.map) == ROWS
    a, b = tmp_path / "file", tmp_path / "rows"
    train(tiny(*SMALL, f"+env.map_file={map_file}", "method=normal", "train.episodes=20", tmp_path=a))
    train(tiny(*SMALL, "env.map=[" + ",".join(f"'{r}'" for r in ROWS) + "]", "method=normal", "train.episodes=20", tmp_path=b))
    assert filecmp.cmp(a / "eval.json", b / "eval.json", shallow=False)


def test_a_string_for_env_map_names_the_keys(tmp_path):
    with pytest.raises(ValueError) as e:
        train(tiny(f"env.map={tmp_path / 'x.txt'}", tmp_path=tmp_path / "run"))
    assert "env.map takes a list of rows" in str(e.value) and "env.map_file=PATH" in str(e.value)
    assert "unknown character" not in str(e.value) and not (tmp_path / "run").exists()


@pytest.mark.parametrize("content, says", [(None, "env.map_file: no file at"),
                                           ("# only a comment\n", "holds no map rows")])
def test_a_bad_map_file_names_the_key(content, says, tmp_path):
    path = tmp_path / "m.txt"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=says):
        make_env(make_cfg(f"+env.map_file={path}"), 1)


def test_the_one_line(monkeypatch, tmp_path, capsys):
    from test_ux_errors import run

    assert run(monkeypatch, tmp_path, "train", "env.map=/abs/path.txt") == 1
    assert capsys.readouterr().err.splitlines() == [
        "dbelief.train: error: env.map takes a list of rows such as ['11#22', 'hhhhh'], got the "
        "string '/abs/path.txt'; for a map in a text file use env.map_file=PATH"]


def test_a_generated_map_refuses_a_map_file(tmp_path):
    with pytest.raises(ValueError, match="env.map_file: a generated map"):
        make_env(make_cfg("env=generated", "env.size=9", "env.rooms=2", f"+env.map_file={tmp_path}"), 1)
