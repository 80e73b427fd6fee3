"""A user's mistake is one line on stderr and exit status 1, for every command (issue 22,
item 2): no "Error executing job", no traceback; a bug keeps its traceback, and so does
everything with ``HYDRA_FULL_ERROR=1``. The commands run in-process, as their ``python -m``
shims run them (``main()`` reading ``sys.argv``)."""

import importlib
import sys

import pytest

from dbelief.runtime.errors import user_error_message


def run(monkeypatch, tmp_path, command: str, *args: str):
    """``python -m dbelief.<command> ARGS`` in ``tmp_path``: the exit status."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [f"dbelief.{command}", *args])
    main = importlib.import_module(f"dbelief.cli.{command}").main
    try:
        code = main(list(args)) if command in ("evaluate", "report") else main()
    except SystemExit as e:
        return e.code
    return 0 if code is None else code


# (command, arguments, the whole of stderr)
MISTAKES = [
    ("train", ["seed=abc"], ["dbelief.train: error: seed must be an integer, got 'abc'"]),
    ("train", ["method.revision.beta=-1"],
     ["dbelief.train: error: method.revision: beta must be in (0, 1), got -1"]),
    ("train", ["train.episdes=5"],
     ["dbelief.train: error: train.episdes is not a config key (did you mean train.episodes?)",
      "hint: to append to your config use +train.episdes=5"]),
    ("train", ["method=propsed"],
     ["dbelief.train: error: method=propsed: no such option; the options of method are "
      "bias_combine, bias_init, jeffrey, learned, normal, proposed"]),
    ("render", ["render.methods=[factored/propsed]"],
     ["dbelief.render: error: render.methods: unknown method 'propsed' in 'factored/propsed' "
      "(known: ['bias_combine', 'bias_init', 'jeffrey', 'learned', 'normal', 'proposed'])"]),
    ("fit", ["method.revision.beta=2"],
     ["dbelief.fit: error: method.revision: beta must be in (0, 1), got 2"]),
    ("belief_eval", ["belief_eval.methods=[]"],
     ["dbelief.belief_eval: error: belief_eval.methods and belief_eval.filters must not be empty"]),
    ("bench", ["bench.num_threads=abc"],
     ["dbelief.bench: error: bench.num_threads must be an integer >= 1, got 'abc'"]),
    ("soak", ["train.num_envs=0"], ["dbelief.soak: error: train.num_envs must be an integer >= 1, got 0"]),
    ("evaluate", ["nowhere"], ["dbelief.evaluate: error: nowhere is not a run dir of dbelief.train: no config.yaml"]),
    ("report", ["nowhere"], ["dbelief.report: error: no complete runs under nowhere", "  nowhere: not a directory"]),
    ("report", ["--against"], ["dbelief.report: error: argument --against: expected one argument",
                               "hint: usage: python -m dbelief.report [-h] [--out OUT] [--against KEY]"
                               " [--eval-file NAME] [--html] paths [paths ...]"]),
]


@pytest.mark.parametrize("command, args, says", MISTAKES, ids=[f"{c}:{a[0]}" for c, a, _ in MISTAKES])
def test_a_users_mistake_is_one_line_and_status_1(command, args, says, monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    assert run(monkeypatch, tmp_path, command, *args) == 1
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if "[INFO]" not in line] == says


def test_an_override_that_does_not_parse(monkeypatch, tmp_path, capsys):
    assert run(monkeypatch, tmp_path, "train", "train.episodes=[") == 1
    first, hint = capsys.readouterr().err.splitlines()
    assert first == ("dbelief.train: error: the override 'train.episodes=[' does not parse "
                     "(no viable alternative at input '[')")
    assert hint.startswith("hint: key=value, +key=value")


def test_a_bug_keeps_its_traceback(monkeypatch, tmp_path):
    """Any other exception (here a RuntimeError, and a ValueError raised outside dbelief's own
    code) reaches the caller as it is, so Python prints its traceback."""
    import dbelief.cli.train as cli

    def broken(cfg, **kw):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "train", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        run(monkeypatch, tmp_path, "train")

    def torch_fails(cfg, **kw):
        import torch

        torch.zeros(2) @ torch.zeros(3)  # torch's own error, not a validation

    monkeypatch.setattr(cli, "train", torch_fails)
    with pytest.raises(RuntimeError):
        run(monkeypatch, tmp_path, "train")
    assert user_error_message(ValueError("x")) is not None  # no traceback: counted as ours


def test_hydra_full_error_gives_the_traceback(monkeypatch, tmp_path):
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
    with pytest.raises(ValueError, match="seed must be an integer"):
        run(monkeypatch, tmp_path, "train", "seed=abc")
    import os

    assert os.environ["HYDRA_FULL_ERROR"] == "1"  # as the user set it


def test_hydra_full_error_is_restored(monkeypatch, tmp_path):
    import os

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    run(monkeypatch, tmp_path, "train", "seed=abc")
    assert "HYDRA_FULL_ERROR" not in os.environ


@pytest.mark.slow
def test_the_shell_sees_one_line(tmp_path):
    """The issue's case through ``python -m``: stderr is the one line, the status 1."""
    import subprocess

    done = subprocess.run([sys.executable, "-m", "dbelief.train", "method.revision.beta=-1"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.splitlines() == ["dbelief.train: error: method.revision: beta must be in (0, 1), got -1"]
