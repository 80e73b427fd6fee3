"""dbelief.fit: a tiny fit end to end, loading its params into methods, the
behaviour policies, knowledge from co-occurrence counts, and the bad-input errors."""

import json

import pytest
import torch

from dbelief import Knowledge, make_env
from dbelief.cli.fit import fit, record
from dbelief.rl.fitting import compare_knowledge
from dbelief.domains.fetch.grid import fetch_map
from dbelief.core.knowledge import knowledge_from_counts, row_total_variation
from dbelief.rl.params import ParamsError
from dbelief.cli.train import train

from conftest import make_cfg, tiny

TINY = ["fit.num_envs=8", "fit.steps=20", "fit.window=10", "fit.max_epochs=2", "fit.progress=false",
        "fit.heldout.num_envs=0"]


def tiny_fit(*overrides):
    return make_cfg(*TINY, *overrides, config="fit")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    result = fit(tiny_fit(), out=out)
    return out, result


def test_fit_writes_its_outputs(fitted):
    out, result = fitted
    for name in ("config.yaml", "trajectories.pt", "params.pt", "fit.json", "knowledge.json"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "fit.json").read_text())
    assert saved["val_nll"] == result["val_nll"] and saved["val_nll"] <= saved["initial_val_nll"]
    assert saved["train_streams"] == 6 and saved["val_streams"] == 2 and saved["epochs"] == 2
    assert set(saved["fitted"]) == {"beta", "r", "threshold", "temperature"}
    assert saved["fitted"]["r"] != 1.0  # it moved
    kn = json.loads((out / "knowledge.json").read_text())
    assert kn["states"] == 160 and {"visits", "distinct"} <= set(kn)


def test_learned_method_loads_the_params(fitted):
    out, result = fitted
    env = make_env(make_cfg("method=learned", f"method.params={out / 'params.pt'}"), batch_size=4)
    rev = env.transform.revision
    assert not any(True for _ in rev.parameters())  # fixed in RL
    assert abs(rev.r.item() - result["fitted"]["r"]) < 1e-6
    assert abs(rev.temperature.item() - result["fitted"]["temperature"]) < 1e-6
    td = env.rollout(5, break_when_any_done=False)
    assert torch.allclose(td["next", "belief_x"].sum(-1), torch.ones(4, 5), atol=1e-5)
    # the fitted knowledge is the bias the transform uses
    data = torch.load(out / "params.pt", weights_only=True)
    kn = Knowledge(dict(((k.split("|")[1], k.split("|")[0]), v) for k, v in data["knowledge"].items()))
    assert torch.allclose(env.transform.biases()["x"], kn.bias("x").float(), atol=1e-6)


@pytest.mark.slow
def test_fit_resumes_from_params_and_any_method(fitted, tmp_path):
    out, _ = fitted
    r = fit(tiny_fit("method=bias_combine", "fit.learn.knowledge=false", "fit.max_epochs=1"), out=tmp_path / "a")
    assert set(r["fitted"]) == {"beta", "r"}
    env = make_env(make_cfg("method=bias_combine", f"method.params={tmp_path / 'a' / 'params.pt'}"), 2)
    assert abs(env.transform.revision.beta.item() - r["fitted"]["beta"]) < 1e-6
    # a params file fitted for another revision is refused
    with pytest.raises(ParamsError, match="fitted for dbelief.core.revision.JeffreyNormalization"):
        make_env(make_cfg("method=bias_combine", f"method.params={out / 'params.pt'}"), 2)


@pytest.mark.slow
def test_fit_transitions_and_counts(tmp_path):
    r = fit(tiny_fit("fit.learn.transitions=true", "fit.learn.knowledge=false", "fit.knowledge=counts",
                     "fit.max_epochs=1"), out=tmp_path)
    data = torch.load(tmp_path / "params.pt", weights_only=True)
    assert data["transitions"].shape == (96, 13, 13) and r["learn"]["transitions"]
    env = make_env(make_cfg("method=learned", f"method.params={tmp_path / 'params.pt'}"), 2)
    assert torch.allclose(env.transform.filter.T_stack.double(), data["transitions"], atol=1e-7)  # in the beliefs' dtype
    # no gradient at all: knowledge from counts only
    r = fit(tiny_fit("fit.learn.revision=false", "fit.learn.knowledge=false", "fit.knowledge=counts"),
            out=tmp_path / "counts")
    assert r["epochs"] == 0 and (tmp_path / "counts" / "params.pt").is_file()


def test_shortest_path_behaviour_succeeds():
    cfg = tiny_fit("fit.behaviour.epsilon=0.0")
    data = record(cfg, 6, 80, seed=1)
    # every stream finished at least one episode (by reaching the target: no random crashes)
    assert (data["first"][:, 1:].sum(1) >= 1).all()


@pytest.mark.slow
def test_checkpoint_behaviour(tmp_path):
    train(tiny("method=normal", tmp_path=tmp_path / "run"))
    cfg = tiny_fit("fit.behaviour.policy=checkpoint", f"fit.behaviour.checkpoint={tmp_path / 'run' / 'checkpoint.pt'}")
    data = record(cfg, 4, 10, seed=0)
    assert data.batch_size == (4, 10)


def test_knowledge_from_counts_hand_and_uniform(fetch_map):
    # joint counts [[2, 1], [0, 1]] over (a, b)
    v = torch.tensor([[0, 0], [0, 0], [0, 1], [1, 1]])
    k = knowledge_from_counts(v, {"a": 2, "b": 2})
    assert torch.allclose(k.conditional("a", "b"), torch.tensor([[2 / 3, 1 / 3], [0.0, 1.0]], dtype=torch.float64))
    assert torch.allclose(k.conditional("b", "a"), torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=torch.float64))
    d = knowledge_from_counts(v, {"a": 2, "b": 2}, weighting="distinct")
    assert torch.allclose(d.conditional("a", "b"), torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64))
    # 100,000 uniform draws over the free cells: within TV 0.05 of the map's, on every row
    cells = torch.tensor([(x, y, fetch_map.area_of(x, y)) for x, y in fetch_map.free_cells])
    draws = cells[torch.randint(len(cells), (100_000,), generator=torch.Generator().manual_seed(0))]
    rep = compare_knowledge(draws, fetch_map)
    assert rep["visits"]["max_tv"] < 0.05 and rep["distinct"]["max_tv"] == 0.0
    est, ref = knowledge_from_counts(draws, dict(zip("xyl", fetch_map.sizes))), Knowledge.from_model(fetch_map.model())
    assert row_total_variation(est.conditional("x", "y"), ref.conditional("x", "y")).max() < 0.05


@pytest.mark.slow
def test_knowledge_from_visited_states_of_an_exploring_policy():
    # 100,000 states visited by uniformly random actions from any start, crashes not ending
    # episodes: every free cell is visited, so the distinct-state estimate is the map's.
    cfg = tiny_fit("fit.behaviour.epsilon=1.0", "env.collision_ends_episode=false")
    data = record(cfg, 500, 200, seed=0, start="any")
    rep = compare_knowledge(data["state"], fetch_map(cfg.env))
    assert rep["states"] == 100_000 and rep["distinct"]["max_tv"] <= 0.05


def _snapshot(path):
    return {p.name: p.read_bytes() for p in path.iterdir()}


@pytest.mark.parametrize("overrides, match", [
    (["fit.num_envs=1"], "too few trajectories"),
    (["fit.val_fraction=0.01"], "too few trajectories"),
    (["method=normal", "fit.learn.knowledge=false"], "nothing to fit"),
    (["filter=exact", "method=normal"], "nothing to fit"),
    (["filter=projected", "fit.learn.transitions=true"], "fit.learn.transitions is for the factored filter"),
    (["fit.lr=-1"], "fit.lr"),
])
def test_bad_config_writes_nothing(overrides, match, tmp_path):
    (tmp_path / "params.pt").write_bytes(b"earlier run")
    before = _snapshot(tmp_path)
    with pytest.raises(ValueError, match=match):
        fit(tiny_fit(*overrides), out=tmp_path)
    assert _snapshot(tmp_path) == before


def test_nan_in_data(fitted, tmp_path):
    out, _ = fitted
    data = torch.load(out / "trajectories.pt", weights_only=True)
    data["obs"] = data["obs"].double()
    data["obs"][0, 3, 1] = float("nan")
    torch.save(data, tmp_path / "bad.pt")
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ValueError, match="obs contains NaN"):
        fit(tiny_fit(f"fit.data={tmp_path / 'bad.pt'}"), out=run)
    assert list(run.iterdir()) == []
    # the good recording fits
    r = fit(tiny_fit(f"fit.data={out / 'trajectories.pt'}", "fit.max_epochs=1"), out=run)
    assert r["train_streams"] == 6


@pytest.mark.slow
def test_bad_params_files(fitted, tmp_path):
    out, _ = fitted
    (tmp_path / "notes.txt").write_text("not a params file")
    with pytest.raises(ParamsError, match="not a readable params file"):
        make_env(make_cfg("method=learned", f"method.params={tmp_path / 'notes.txt'}"), 1)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ParamsError, match="not a dbelief params file"):
        make_env(make_cfg("method=learned", f"method.params={tmp_path / 'other.pt'}"), 1)
    with pytest.raises(ParamsError, match="no params file"):
        make_env(make_cfg("method=learned", f"method.params={tmp_path / 'missing.pt'}"), 1)
    small = '["hhhh","hhhh","hhhh","hhhh"]'
    with pytest.raises(ParamsError, match="attribute sizes"):
        make_env(make_cfg("method=learned", f"method.params={out / 'params.pt'}", f"env.map={small}",
                          "env.areas=h", "env.object=[3,3]"), 1)
    data = torch.load(out / "params.pt", weights_only=True)
    data["knowledge"]["y|x"] = torch.full((13, 12), 1 / 12, dtype=torch.float64)
    torch.save(data, tmp_path / "shape.pt")
    with pytest.raises(ParamsError, match=r"P\(y \| x\) has shape \(13, 12\)"):
        make_env(make_cfg("method=learned", f"method.params={tmp_path / 'shape.pt'}"), 1)
