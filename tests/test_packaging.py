"""Packaging: the torch-only import boundary, the layering that import-linter checks, the lazy
gym registration, and a wheel that runs ``python -m dbelief.train`` from another directory with
its own config.

Each check runs in a fresh interpreter: this test process has imported everything already.
"""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torchrl", "tensordict", "hydra", "omegaconf", "gymnasium")
# The names the README promises at a torch-only cost; the test below covers every name of the
# table that maps into dbelief.core, these included.
PROMISED = ("Normalization", "JeffreyRevision", "JeffreyNormalization", "bias_belief", "Knowledge",
            "FactoredFilter", "BayesFilter")


def python(code: str, cwd: Path, pythonpath: Path = ROOT, timeout: float = 120) -> str:
    """Run ``python -c code`` with only ``pythonpath`` added to the path; return its stdout."""
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


BOUNDARY = """
import importlib, json, pkgutil, sys
import dbelief
import dbelief.core
core = sorted(n for n, m in dbelief._EXPORTS.items() if m.startswith("dbelief.core"))
for name in core:
    getattr(dbelief, name)
for info in pkgutil.walk_packages(dbelief.core.__path__, "dbelief.core."):
    importlib.import_module(info.name)
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(%r))
print(json.dumps({"file": dbelief.__file__, "core": core, "loaded": loaded}))
""" % (HEAVY,)


@pytest.mark.slow
def test_core_names_import_torch_alone(tmp_path):
    out = json.loads(python(BOUNDARY, cwd=tmp_path))
    assert Path(out["file"]).resolve() == ROOT / "dbelief" / "__init__.py"
    assert set(PROMISED) <= set(out["core"]), "a promised name no longer maps into dbelief.core"
    assert out["loaded"] == [], f"the torch-only core imported {out['loaded']}"


# lint-imports has no ``python -m`` entry point; this is its console script, run from the
# repository root (where it reads pyproject.toml), writing no cache there.
LINT = "from importlinter.cli import lint_imports_command; lint_imports_command(['--no-cache', '--no-logo'])"


def test_import_contracts_hold():
    """``lint-imports`` passes: the layers cli > runtime > rl > domains > core, the core without
    TorchRL, tensordict, Hydra, OmegaConf or gymnasium, and the private top-level utilities
    (``dbelief._files``, ...) without any layer (``[tool.importlinter]`` in pyproject.toml)."""
    pytest.importorskip("importlinter", reason="import-linter is not installed (pip install -e .[test])")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", LINT], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, (done.stdout + done.stderr)[-5000:]
    assert "0 broken" in done.stdout, done.stdout[-5000:]


@pytest.mark.slow
@pytest.mark.parametrize("order", [
    "import dbelief\nimport gymnasium",
    "import gymnasium\nimport dbelief",
    # TorchRL probes with find_spec before importing: the hook must survive the probe.
    "import dbelief, importlib.util\nassert importlib.util.find_spec('gymnasium')\nimport gymnasium",
])
def test_gym_id_registered_in_either_import_order(order, tmp_path):
    code = order + """
import json, sys
assert "torchrl" not in sys.modules  # registering records the entry point, nothing more
env = gymnasium.make("dbelief/Fetch-v0")
obs, _ = env.reset(seed=0)
print(json.dumps([sorted(obs), env.step(0)[1]]))
"""
    keys, reward = json.loads(python(code, cwd=tmp_path))
    assert keys == ["heading", "holding", "obs_l", "obs_x", "obs_y"] and reward == -1.0


def build_wheel(dest: Path) -> Path:
    """Build the wheel from a copy of the sources (the checkout gets no build/ folder)."""
    src = dest / "src"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("dbelief", "conf"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", str(dest / "dist"), str(src)],
        check=True, capture_output=True, timeout=300,
    )
    (wheel,) = (dest / "dist").glob("dbelief-*.whl")
    return wheel


TRAIN = ["-m", "dbelief.train", "train.episodes=200", "eval.episodes=20", "train.progress=false"]


def train_from(cwd: Path, pythonpath: Path, out: Path) -> bytes:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    done = subprocess.run([sys.executable, *TRAIN, f"output_dir={out}"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return (out / "eval.json").read_bytes()


@pytest.mark.slow
def test_wheel_runs_train_from_another_directory(tmp_path):
    wheel = build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = {p.relative_to(ROOT).as_posix() for p in (ROOT / "dbelief").rglob("*.py")}
    assert sources - names == set(), "pyproject's package list misses a package"
    configs = {"dbelief/" + p.relative_to(ROOT).as_posix() for p in (ROOT / "conf").rglob("*.yaml")}
    assert configs - names == set(), "the wheel lacks config files"

    site, elsewhere = tmp_path / "site", tmp_path / "elsewhere"
    zipfile.ZipFile(wheel).extractall(site)
    elsewhere.mkdir()
    where = json.loads(python(
        "import json, dbelief, dbelief.cli.train, dbelief.runtime.paths as p\n"
        "print(json.dumps([dbelief.__file__, dbelief.cli.train.__file__, str(p.CONF_DIR)]))",
        cwd=elsewhere, pythonpath=site))
    assert all(Path(w).is_relative_to(site) for w in where), f"not the wheel's copy: {where}"

    installed = train_from(elsewhere, site, tmp_path / "run_wheel")
    result = json.loads(installed)
    assert result["episodes"] == 20 and result["train_episodes"] == 200
    assert result["method"] == "proposed" and result["learner"] == "tabular"  # conf/config.yaml's defaults
    # the checkout's code and config, run from the same directory, give the same evaluation
    assert train_from(elsewhere, ROOT, tmp_path / "run_checkout") == installed
