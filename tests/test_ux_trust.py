"""A shared run dir is data (issue 22, item 3): ``dbelief.evaluate RUN_DIR``, ``render.run=RUN_DIR``
and ``train.resume=RUN_DIR`` build a saved config's ``_target_``s (and ``env.model``) only from
dbelief's own parts, the shipped example model and the modules named by ``trust=[...]``; a run
dir whose config names ``numpy.savetxt`` or ``torch.save`` writes nothing and exits 1 with the
target named."""

import shutil
import sys
from pathlib import Path

import pytest
import yaml

from dbelief.cli.train import train
from dbelief.runtime.trust import UntrustedTarget, allowed, check_saved_config, take_trust

from conftest import TINY, tiny

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    """A finished QMDP run (no training: evaluation only)."""
    out = tmp_path_factory.mktemp("clean")
    train(tiny("learner=qmdp", "method=normal", tmp_path=out))
    return out


def poisoned(clean_run, tmp_path, where: str, node) -> tuple[Path, Path]:
    """A copy of the run whose config.yaml has ``node`` at ``where`` (dotted); returns the run
    dir and the file that the node would write."""
    run = tmp_path / "shared_run"
    shutil.copytree(clean_run, run)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    parent, _, last = where.rpartition(".")
    target = cfg
    for part in parent.split(".") if parent else []:
        target = target[part]
    target[last] = node
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    return run, tmp_path / "written.txt"


def savetxt(path):
    return {"_target_": "numpy.savetxt", "_args_": [str(path), [1.0]]}


def torch_save(path):
    return {"_target_": "torch.save", "_args_": [[1.0], str(path)]}


def run_main(monkeypatch, tmp_path, command, *args):
    import importlib

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", [f"dbelief.{command}", *args])
    main = importlib.import_module(f"dbelief.cli.{command}").main
    with pytest.raises(SystemExit) as e:
        main(list(args)) if command == "evaluate" else main()
    return e.value.code


@pytest.mark.slow
@pytest.mark.parametrize("make", [savetxt, torch_save], ids=["numpy.savetxt", "torch.save"])
@pytest.mark.parametrize("command", ["evaluate", "render", "train"])
def test_a_foreign_target_writes_nothing(make, command, clean_run, tmp_path, monkeypatch, capsys):
    run, written = poisoned(clean_run, tmp_path, "method.revision", make(tmp_path / "written.txt"))
    args = {"evaluate": [str(run)], "render": [f"render.run={run}", f"render.out_dir={tmp_path / 'r'}"],
            "train": [f"train.resume={run}"]}[command]
    assert run_main(monkeypatch, tmp_path, command, *args) == 1
    err = capsys.readouterr().err
    name = {savetxt: "numpy.savetxt", torch_save: "torch.save"}[make]
    assert f"method.revision._target_='{name}' is not one of dbelief's own parts" in err, err
    assert f"add trust=[{name.split('.')[0]}] to the command line" in err
    assert not written.exists() and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_env_model_is_checked_too(clean_run, tmp_path, monkeypatch, capsys):
    run, written = poisoned(clean_run, tmp_path, "env", {
        "_target_": "dbelief.domains.model_env.ModelEnv", "model": "numpy.savetxt",
        "model_args": {"fname": str(tmp_path / "written.txt"), "X": [1.0]}, "max_steps": 5})
    assert run_main(monkeypatch, tmp_path, "evaluate", str(run)) == 1
    assert "env.model='numpy.savetxt'" in capsys.readouterr().err and not written.exists()


def test_what_is_allowed():
    assert allowed("dbelief.rl.learners.DQNLearner")
    assert allowed("dbelief.core.factored.FactoredFilter.from_model")  # a classmethod
    assert not allowed("dbelief.rl.params.save_params")  # a dbelief function that writes files
    assert not allowed("dbelief.runtime.loop.TrainingLoop")
    # a class that a dbelief module merely imports is not dbelief's
    assert not allowed("dbelief.core.revision.torch.nn.Module")
    assert not allowed("dbeliefx.Thing") and not allowed("numpy.savetxt")
    assert allowed("numpy.savetxt", trusted=["numpy"]) and allowed("mypkg.sub.f", trusted=["mypkg"])
    assert not allowed("mypkgx.f", trusted=["mypkg"])


def test_the_shipped_example_model_only_from_dbeliefs_checkout(tmp_path, monkeypatch):
    cfg = {"env": {"_target_": "dbelief.domains.model_env.ModelEnv", "model": "examples.corridor_model.corridor"}}
    monkeypatch.syspath_prepend(str(ROOT))
    check_saved_config(cfg, "run")
    other = tmp_path / "elsewhere"
    (other / "examples").mkdir(parents=True)
    (other / "examples" / "corridor_model.py").write_text("raise SystemExit('ran')\n")
    monkeypatch.syspath_prepend(str(other))  # another examples/ comes first on the path
    with pytest.raises(UntrustedTarget, match="add trust=\\[examples\\]"):
        check_saved_config(cfg, "run")
    check_saved_config(cfg, "run", trusted=["examples"])
    with pytest.raises(UntrustedTarget):
        check_saved_config({"env": {"model": "examples.custom_map.main"}}, "run")


def test_trust_on_the_command_line():
    assert take_trust(["a=1", "trust=[mypkg,other]", "b=2"]) == ["a=1", "b=2"]
    from dbelief.runtime.trust import trusted_modules

    assert trusted_modules() == ("mypkg", "other")
    assert take_trust(["+trust=solo"]) == [] and trusted_modules() == ("solo",)
    take_trust([])
    assert trusted_modules() == ()


def test_trusted_module_is_built(clean_run, tmp_path, monkeypatch, capsys):
    """With trust=[sharpen] a saved config naming examples/sharpen.py's revision evaluates."""
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    run, _ = poisoned(clean_run, tmp_path, "method.revision", {"_target_": "sharpen.Sharpen", "weight": 0.3})
    assert run_main(monkeypatch, tmp_path, "evaluate", str(run)) == 1
    assert "trust=[sharpen]" in capsys.readouterr().err
    from dbelief.cli.evaluate import main

    take_trust([])
    assert main([str(run), "trust=[sharpen]", "eval.episodes=5", "eval.num_envs=5"]) == 0
    assert (run / "reeval.json").is_file()


def test_a_target_typed_again_on_the_resuming_command_is_the_users(tmp_path):
    """Rerunning one's own command (``method.revision._target_=sharpen.Sharpen``) into its run
    dir resumes it without trust=: the command line names the same callable at the same key."""
    cfg = {"method": {"revision": {"_target_": "sharpen.Sharpen"}}}
    check_saved_config(cfg, "run", trusted=(), typed=cfg)
    with pytest.raises(UntrustedTarget):
        check_saved_config(cfg, "run", trusted=(), typed={"method": {"revision": {"_target_": "x.Y"}}})
