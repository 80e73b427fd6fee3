"""The generic model (dbelief.core.model.FactoredPOMDP): validation, the fetch task as a model,
the generic env that samples any model, and the filters on a model no code here was written for."""

import sys
from pathlib import Path

import pytest
import torch

from dbelief.core.exact import ExactFilter
from dbelief.core.factored import FactoredFilter
from dbelief.core.knowledge import Knowledge
from dbelief.core.model import FactoredPOMDP, ModelError
from dbelief.core.projected import ProjectedFilter
from dbelief.domains.fetch import FetchEnv, FetchMap
from dbelief.domains.model_env import ModelEnv, resolve_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples.corridor_model import corridor  # noqa: E402


def two_state(**change):
    """A two-state model: action 0 stays, action 1 flips; a 0.9-accurate sensor."""
    kw = dict(
        attributes={"x": 2}, actions=["stay", "flip"], states=torch.tensor([[0], [1]]),
        successor=torch.tensor([[[[0], [1]]], [[[1], [0]]]]), prob=torch.ones(2, 1, 2, 1),
        reward=torch.zeros(2, 1, 2, 1), terminated=torch.zeros(2, 1, 2, 1, dtype=torch.bool),
        observation={"x": torch.tensor([[0.9, 0.1], [0.1, 0.9]])}, start=torch.tensor([[0.5], [0.5]]),
    )
    kw.update(change)
    return FactoredPOMDP(**kw)


@pytest.mark.parametrize("change, message", [
    ({"prob": torch.full((2, 1, 2, 1), 0.5)}, r"prob row \[0, 0, 0\] sums to 0.5, not 1"),
    ({"successor": torch.tensor([[[[0], [2]]], [[[1], [0]]]])}, r"successor has indices outside 0..1"),
    ({"successor": torch.zeros(3, 1, 2, 1, dtype=torch.long)}, r"successor must have shape \(2\|1, 1\|1, 2, \*\)"),
    ({"observation": {"x": torch.tensor([[0.9, 0.2], [0.1, 0.9]])}}, r"observation\[x\] row \[0, 0, 0\] sums to 1.1"),
    ({"observation": {"y": torch.eye(2)}}, r"observation names unknown attribute\(s\) \['y'\]"),
    ({"observation": {"x": torch.eye(3)}}, r"observation\[x\] must have shape"),
    ({"start": torch.tensor([[0.5], [0.6]])}, r"start must be non-negative and sum to 1"),
    ({"states": torch.tensor([[0], [2]])}, r"states\[:, 0\] \(x\) has values outside 0..1"),
    ({"states": torch.tensor([[0], [0]])}, r"states has a repeated row"),
    ({"attributes": {"x": 0}}, r"attributes\['x'\] must be an integer >= 1"),
    ({"knowledge": {}}, None),  # one attribute: no pairs needed
    ({"discount": 1.5}, r"discount must be in \(0, 1\]"),
    ({"reward": torch.full((2, 1, 2, 1), float("nan"))}, r"reward has non-finite entries"),
    ({"terminated": torch.zeros(2, 1, 2, 1)}, r"terminated must be a bool tensor"),
])
def test_model_validation_names_the_part(change, message):
    if message is None:
        two_state(**change)
        return
    with pytest.raises(ModelError, match=message):
        two_state(**change)


def test_an_action_dependent_observation_needs_a_first_observation_model():
    Z = torch.stack([torch.full((2, 2), 0.5), torch.tensor([[0.9, 0.1], [0.1, 0.9]])]).unsqueeze(1)
    with pytest.raises(ModelError, match=r"observation0\[x\] is needed"):
        two_state(observation={"x": Z})
    m = two_state(observation={"x": Z}, observation0={"x": torch.full((2, 2), 0.5)})
    assert m.observation0["x"].shape == (1, 2, 2)


def test_fetch_model_derives_what_the_map_derives(fetch_map):
    """The derived per-attribute transitions (model §3's rule) and the pairwise knowledge
    (model §4) of the fetch model are the map's own tables."""
    model = fetch_map.model()
    assert model.n_states == 149 and model.context_names == ("heading", "holding")
    T = model.factored_transition()
    for a in ("x", "y", "l"):
        ref = fetch_map.transition_tensor(a).reshape(4, 8, *T[a].shape[-2:])
        assert torch.allclose(T[a], ref, atol=1e-12), a
    K = model.pairwise_knowledge()
    for (given, of), P in K.items():
        assert torch.allclose(P, fetch_map.conditional(given, of), atol=1e-12)
    # The start distribution: a free hall cell and a heading, uniformly, not holding.
    start = model.start
    assert torch.isclose(start.sum(), torch.tensor(1.0, dtype=torch.float64))
    assert (start[:, 1::2] == 0).all()  # holding is never set at the start
    assert (start.sum(-1) > 0).sum() == 91  # the hall cells
    # Features a network sees for the context: the heading one-hot, then the holding flag.
    assert torch.equal(model.context_features[5], torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0], dtype=torch.float64))


def test_fetch_env_steps_are_the_model_transitions(env_kwargs):
    """Every transition the fast fetch env samples is one of the model's outcomes, with the
    model's reward and termination (so the env and the filters read one set of rules)."""
    env = FetchEnv(**{**env_kwargs, "move_success": 0.75}, batch_size=[512], seed=1, return_state=True)
    model = env.model
    index = env.map.cell_index()
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(40):
        td["action"] = torch.randint(4, (512,), generator=g)
        out = env.step(td)
        s, nxt = td["state"], out["next"]
        n = index[s["x"], s["y"]]
        c = td["heading"] * 2 + td["holding"].long()
        n2 = index[nxt["state", "x"], nxt["state", "y"]]
        c2 = nxt["heading"] * 2 + nxt["holding"].long()
        a = td["action"]
        succ, prob = model.successor[a, c, n], model.prob[a, c, n]        # (B, S)
        match = (succ == n2.unsqueeze(-1)) & (model.next_context[a, c, n] == c2.unsqueeze(-1)) & (prob > 0)
        assert match.any(-1).all()
        hit = match.long().argmax(-1, keepdim=True)
        reward = model.reward[a, c, n].gather(-1, hit).squeeze(-1)
        term = model.terminated[a, c, n].gather(-1, hit).squeeze(-1)
        assert torch.equal(reward.float(), nxt["reward"].squeeze(-1))
        assert torch.equal(term, nxt["terminated"].squeeze(-1))
        from torchrl.envs.utils import step_mdp
        td = env.reset(step_mdp(out)) if out["next", "done"].any() else step_mdp(out)


def test_model_env_samples_the_model(fetch_map):
    """The generic env's draws follow the model: a Move that would succeed succeeds with
    probability ``move_success``, and each observation follows its ``Z``."""
    m = FetchMap(map=list(fetch_map.map), move_success=0.75)
    model = m.model(start=[10, 6, 0])  # a hall cell, facing North
    env = ModelEnv(model, batch_size=20000, seed=0, return_state=True)
    td = env.reset()
    assert (td["state", "x"] == 10).all() and (td["heading"] == 0).all() and (td["context"] == 0).all()
    Z = m.observation_matrix("x")[10]
    freq = torch.bincount(td["obs_x"], minlength=13).double() / 20000
    assert torch.allclose(freq, Z, atol=0.015)
    td["action"] = torch.full((20000,), 2)
    out = env.step(td)["next"]
    moved = (out["state", "x"] == 9).double().mean()
    assert abs(moved.item() - 0.75) < 0.015
    assert torch.equal(out["reward"], torch.full((20000, 1), -1.0))


def test_exact_filter_on_a_model_is_bayes_rule_by_hand():
    m = two_state()
    f = ExactFilter(m)
    b = f.init(torch.tensor([[0]]), f.uniform_prior(torch.float64))
    assert torch.allclose(b, torch.tensor([[0.9, 0.1]], dtype=torch.float64))
    # flip -> (0.1, 0.9); observe 0 -> (0.1 * 0.9, 0.9 * 0.1) / 0.18 = (0.5, 0.5)
    b = f.step(b, torch.tensor([1]), torch.tensor([[0]]), torch.tensor([0]))
    assert torch.allclose(b, torch.tensor([[0.5, 0.5]], dtype=torch.float64))


def test_every_filter_runs_on_a_users_model_and_projected_reaches_exact():
    """The corridor (examples/corridor_model.py): the zone is a function of the cell, so the
    projected filter's joint (with one IPF sweep) is the exact belief, while the factored
    filter, which forgets that, is not."""
    model = corridor()
    fa, pr, ex = FactoredFilter.from_model(model), ProjectedFilter(model), ExactFilter(model)
    D = torch.float64
    g = torch.Generator().manual_seed(0)
    env = ModelEnv(model, batch_size=64, seed=0, return_state=True)
    td = env.reset()
    obs = torch.stack([td["obs_x"], td["obs_z"]], -1)
    bf = fa.init(obs, fa.uniform_prior(D))
    bp = pr.init(obs, pr.uniform_prior(D))
    be = ex.init(obs, ex.uniform_prior(D))
    gap = 0.0
    for _ in range(15):
        a = torch.randint(2, (64,), generator=g)
        c = td["context"]
        td["action"] = a
        td = env.step(td)["next"]
        obs = torch.stack([td["obs_x"], td["obs_z"]], -1)
        bf, bp, be = fa.step(bf, a, obs, c), pr.step(bp, a, obs, c), ex.step(be, a, obs, c)
        exact = ex.marginals(be)
        for k, attr in enumerate(model.attributes):
            assert torch.allclose(pr.marginals(bp)[attr], exact[attr], atol=1e-9), attr
        gap = max(gap, (fa.marginals(bf)["x"] - exact["x"]).abs().max().item())
    assert gap > 0.05
    # the model's knowledge gives the bias beliefs of the paper's methods
    bias = Knowledge.from_model(model).biases()
    assert torch.allclose(bias["z"], torch.full((3,), 1 / 3, dtype=D))


def test_resolve_model_errors_name_env_model():
    with pytest.raises(ValueError, match="env.model: cannot import 'no.such.thing'"):
        resolve_model("no.such.thing")
    with pytest.raises(ValueError, match="env.model must give a FactoredPOMDP, got int"):
        resolve_model(lambda: 3)
    assert resolve_model("examples.corridor_model.corridor", {"n": 6}).n_states == 6


@pytest.mark.slow
@pytest.mark.parametrize("learner", ["qmdp", "tabular"])
def test_train_command_on_a_users_model(learner, tmp_path):
    """``python -m dbelief.train env=model env.model=examples.corridor_model.corridor`` (the
    command docs/extending.md gives) trains and evaluates on a model no dbelief code knows."""
    import json
    import subprocess

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-m", "dbelief.train", "env=model", "env.model=examples.corridor_model.corridor",
         f"learner={learner}", "method=normal", "train.episodes=400", "train.num_envs=16",
         "train.progress=false", "eval.episodes=100", "eval.num_envs=50", f"hydra.run.dir={tmp_path}"],
        cwd=root, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["episodes"] == 100 and record["success_rate"] > 0.9
