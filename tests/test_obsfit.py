"""Knowledge learned from observations alone (model §3d): the factored filter's
log normalizers, `fit.loss=observation` never reading the true state, the projected filter's
K fitted from uniform knowledge, its outputs, and the bad-input errors."""

import json
import math

import numpy as np
import pytest
import torch

from dbelief.core.factored import BayesFilter, FactoredFilter, bayes_update
from dbelief.domains.fetch.projected import GridProjectedFilter, map_knowledge
from dbelief.domains.fetch.grid import FetchMap, fetch_map as make_map
from dbelief.cli.fit import fit, record
from dbelief.rl.fitting import projected_rollout
from dbelief.rl.trajectories import check_recording
from dbelief.domains.fetch.viz import area_tints, knowledge_rgb

from conftest import make_cfg

TINY = ["fit.num_envs=8", "fit.steps=30", "fit.window=10", "fit.max_epochs=3", "fit.progress=false",
        "fit.heldout.num_envs=4", "fit.heldout.steps=20", "fit.heldout.references=false"]
OBS = ["fit.loss=observation", "filter=projected", "fit.knowledge_init=uniform"]


def tiny_fit(*overrides):
    return make_cfg(*TINY, *overrides, config="fit")


def small_map():
    return FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])


# ---------------------------------------------------------------- the factored filter's normalizers
def test_bayes_log_normalizer_by_hand():
    T = torch.eye(2).expand(1, 1, 2, 2)
    f = BayesFilter(T, torch.tensor([[0.8, 0.2], [0.0, 1.0]]))
    prior = torch.tensor([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]])
    got = f.log_normalizer(prior, torch.tensor([0, 1, 0]))
    # 0.5 * 0.8 + 0.5 * 0 ; 1 * 0.2 ; ruled out (floored at the dtype's smallest normal)
    want = torch.tensor([math.log(0.4), math.log(0.2), math.log(torch.finfo(torch.float32).tiny)])
    assert torch.allclose(got, want)


def test_factored_log_normalizers_sum_to_the_predictive_likelihood():
    m = small_map()
    f = FactoredFilter.from_model(m.model()).double()
    g = torch.Generator().manual_seed(0)
    sizes = f.sizes()
    b = f.stack({a: torch.softmax(torch.randn(5, n, generator=g, dtype=torch.float64), -1) for a, n in sizes.items()})
    action, heading = torch.tensor([2, 2, 0, 1, 2]), torch.tensor([0, 1, 2, 3, 1])
    holding = torch.tensor([False, True, False, False, True])
    context = heading * 2 + holding.long()
    obs = torch.tensor([[0, 1, 2], [1, 2, 0], [1, 0, 1], [0, 0, 0], [1, 1, 2]])
    prior = f.predict(b, action, context)
    # step is the update of this prediction, and each normalizer is that attribute's
    assert torch.equal(f.step(b, action, obs, context), bayes_update(prior, f.likelihood(obs, prior.dtype)))
    ll = f.log_normalizers(prior, obs)
    for k, (a, n) in enumerate(sizes.items()):
        assert torch.allclose(ll[:, k], f.filters[a].log_normalizer(prior[:, k, :n], obs[:, k]))
    # the product belief's joint: P(o) = sum_c Z_x Z_y Z_l q'_x q'_y q'_l = prod of the sums
    pri = f.unstack(prior)
    lik = {a: f.filters[a].likelihood(obs[:, k]).double() for k, a in enumerate(sizes)}
    joint = torch.einsum("bi,bj,bk->b", pri["x"] * lik["x"], pri["y"] * lik["y"], pri["l"] * lik["l"])
    assert torch.allclose(ll.sum(-1), joint.log())
    # the posterior times the normalizer gives back likelihood x prior
    post = f.unstack(f.step(b, action, obs, context))
    for k, a in enumerate(sizes):
        assert torch.allclose(post[a] * ll[:, k].exp().unsqueeze(-1), pri[a] * lik[a])


# ---------------------------------------------------------------- the projected filter's K from uniform
def test_uniform_knowledge_init_is_all_ones_K():
    m = make_map(make_cfg().env)
    fixed = GridProjectedFilter.from_map(m, knowledge="uniform")
    assert torch.equal(fixed.knowledge(), torch.ones(13, 13, 4, dtype=torch.float64))
    learn = GridProjectedFilter.from_map(m, knowledge="uniform", learnable_knowledge=True, smoothing=0.0)
    K = learn.knowledge()
    assert torch.allclose(K, torch.full_like(K, 0.25))  # every area alike, P(wall) = 0
    # ... so it filters as the all-ones K does (K's scale cancels in step 1)
    data = record(tiny_fit(*OBS, "env.collision_ends_episode=false"), 4, 12, seed=3, start="any")
    with torch.no_grad():
        a, lla, _ = projected_rollout(fixed, data, dtype=torch.float64)
        b, llb, _ = projected_rollout(learn, data, dtype=torch.float64)
    assert all(torch.allclose(a[k], b[k]) for k in a) and torch.allclose(lla, llb)


@pytest.mark.slow
def test_fit_starts_from_uniform_and_the_loss_decreases(tmp_path):
    r = fit(tiny_fit(*OBS, "fit.projected.smoothing=0.0", "fit.max_epochs=4", "fit.patience=4",
                     "fit.min_delta=0.0"), out=tmp_path)
    # epoch 0 is the all-ones K's observation NLL on the validation streams
    data = torch.load(tmp_path / "trajectories.pt", weights_only=True)
    assert "state" not in data
    from tensordict import TensorDict
    val = TensorDict(data, batch_size=data["obs"].shape[:2])[6:]
    with torch.no_grad():
        _, ll, _ = projected_rollout(GridProjectedFilter.from_map(make_map(make_cfg().env), knowledge="uniform"), val)
    assert abs(r["initial_val_nll"] - float(-ll.double().mean())) < 1e-5
    train = [h["train_nll"] for h in r["history"][1:]]
    assert train[-1] < train[0] and r["val_nll"] < r["initial_val_nll"]
    assert r["loss"] == "observation" and r["filter"] == "projected" and r["knowledge_init"] == "uniform"


@pytest.mark.slow
def test_observation_fit_writes_knowledge_and_heldout(tmp_path):
    r = fit(tiny_fit(*OBS, "fit.heldout.references=true", "fit.observation.start=any",
                     "fit.observation.env.collision_ends_episode=false"), out=tmp_path)
    saved = json.loads((tmp_path / "fit.json").read_text())
    for key in ("heldout_state_nll", "heldout_obs_nll"):
        assert math.isfinite(saved[key]) and saved[key] == r[key]
    assert set(saved["heldout_references"]) == {"factored/normal", "projected/map"}
    assert saved["recording"]["start"] == "any"
    assert saved["recording"]["env_overrides"] == {"collision_ends_episode": False}
    assert [h["epoch"] for h in saved["history"]] == list(range(saved["epochs"] + 1))
    kn = torch.load(tmp_path / "knowledge.pt", weights_only=True)
    assert kn["K"].shape == (13, 13, 4) and kn["wall"].shape == (13, 13)
    assert torch.allclose(kn["wall"], 1 - kn["K"].sum(-1)) and torch.equal(kn["map_K"], map_knowledge(make_map(make_cfg().env)))
    assert (tmp_path / "knowledge.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "params.pt").exists()


@pytest.mark.slow
def test_observation_loss_never_reads_the_state(tmp_path):
    cfg = tiny_fit(*OBS)
    data = record(cfg, 8, 30, seed=5, start="any").to_dict()
    torch.save(data, tmp_path / "a.pt")
    g = torch.Generator().manual_seed(1)
    data["state"] = torch.stack([torch.randint(n, data["state"].shape[:2], generator=g) for n in (13, 13, 4)], -1)
    torch.save(data, tmp_path / "b.pt")
    del data["state"]
    torch.save(data, tmp_path / "c.pt")  # a robot's log: no state at all
    runs = [fit(tiny_fit(*OBS, f"fit.data={tmp_path / n}.pt"), out=tmp_path / n) for n in "abc"]
    Ks = [torch.load(tmp_path / n / "knowledge.pt", weights_only=True)["K"] for n in "abc"]
    for r, K in zip(runs[1:], Ks[1:]):
        assert r["history"] == runs[0]["history"] and torch.equal(K, Ks[0])
        assert r["heldout_state_nll"] == runs[0]["heldout_state_nll"]
    # the state loss does need it
    with pytest.raises(ValueError, match="missing entries"):
        fit(tiny_fit(f"fit.data={tmp_path / 'c.pt'}"), out=tmp_path / "d")


@pytest.mark.slow
def test_factored_observation_fit(tmp_path):
    r = fit(tiny_fit("fit.loss=observation", "fit.knowledge_init=uniform"), out=tmp_path)
    assert r["filter"] == "factored" and math.isfinite(r["val_nll"]) and r["val_nll"] <= r["initial_val_nll"]
    assert (tmp_path / "params.pt").is_file() and math.isfinite(r["heldout_state_nll"])


def test_check_recording_without_state():
    data = record(tiny_fit(), 2, 5, seed=0).to_dict()
    del data["state"]
    sizes = {"x": 13, "y": 13, "l": 4}
    assert "state" not in check_recording(data, sizes, require_state=False).keys()
    with pytest.raises(ValueError, match=r"missing entries \['state'\]"):
        check_recording(data, sizes)


def test_projected_rollout_steps_with_the_recorded_context():
    # the recording carries heading and holding; the filter's step takes context = d * 2 + h
    f = GridProjectedFilter.from_map(make_map(make_cfg().env))
    data = record(tiny_fit("env.collision_ends_episode=false"), 3, 8, seed=1, start="any")
    with torch.no_grad():
        marg, ll, _ = projected_rollout(f, data, dtype=torch.float64)
        b, _ = f.reset_step(data["obs"][:, 0], dtype=torch.float64)
        for t in range(1, 8):
            ctx = data["heading"][:, t - 1] * 2 + data["holding"][:, t - 1].long()
            b, want = f.step_with_likelihood(b, data["obs"][:, t], data["action"][:, t - 1], ctx)
            b0, ll0 = f.reset_step(data["obs"][:, t], dtype=torch.float64)
            first = data["first"][:, t]
            b = {a: torch.where(first[:, None], b0[a], b[a]) for a in b}
            want = torch.where(first, ll0, want)
            assert torch.allclose(ll[:, t], want) and all(torch.allclose(marg[a][:, t], b[a]) for a in b)


def test_knowledge_picture_of_the_map():
    m = small_map()
    tints = area_tints(m)
    wall = np.array([0.25, 0.25, 0.25])
    img = knowledge_rgb(map_knowledge(m), tints)
    assert img.shape == (2, 3, 3)
    assert np.allclose(img[0, 1], wall)  # the wall cell
    assert np.allclose(img[0, 0], tints[m.area_of(0, 0)]) and np.allclose(img[1, 1], tints[m.area_of(1, 1)])
    half = knowledge_rgb(0.5 * map_knowledge(m), tints)  # P(wall) = 1/2 on every free cell
    assert np.allclose(half[0, 2], (tints[m.area_of(0, 2)] + wall) / 2)


def test_area_tints_tell_hall_corridor_and_rooms_apart():
    from dbelief.domains.fetch import FetchMap, generate_map

    tints = area_tints(FetchMap(**generate_map(25, 8, 0)))  # areas 0..7, c, h
    assert len({tuple(t) for t in tints[:8]} & {tuple(tints[8]), tuple(tints[9])}) == 0
    assert all(not np.allclose(tints[i], tints[i + 1]) for i in range(7))  # neighbouring rooms differ


@pytest.mark.parametrize("overrides, match", [
    (["fit.loss=likelihood"], "fit.loss"),
    (["filter=exact"], "nothing to fit"),
    (["fit.knowledge_init=walls"], "fit.knowledge_init"),
    (["fit.knowledge_init=uniform", "fit.knowledge=counts"], "pick one"),
    (["filter=projected", "fit.learn.transitions=true"], "fit.learn.transitions"),
    (["filter=projected", "fit.learn.knowledge=false"], "nothing to fit"),
    (["fit.heldout.num_envs=-1"], "fit.heldout.num_envs"),
])
def test_bad_observation_config(overrides, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        fit(tiny_fit(*overrides), out=tmp_path)
    assert not any(tmp_path.iterdir())
