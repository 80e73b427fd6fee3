"""The example of reusing the operators inside a user's own nn.Module (examples/)."""

import importlib.util
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def test_revising_qnet_trains_beta_and_r(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the example finds its config wherever it is run from
    spec = importlib.util.spec_from_file_location("revising_qnet", ROOT / "examples" / "revising_qnet.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(envs=6, steps=12, iters=4)
    assert out["last_loss"] < out["first_loss"]
    assert out["after"]["beta"] != out["before"]["beta"] and out["after"]["r"] != out["before"]["r"]
    assert torch.isfinite(torch.tensor(out["last_loss"]))
