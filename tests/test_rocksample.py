"""RockSample(n, k) (docs/model.md, "RockSample"): the rules against hand-computed steps, the env
against the model it samples, factored == exact under the independent prior, the correlated
prior, its knowledge and lift, the discounted return, and clear errors naming the key."""

import math
from pathlib import Path

import pytest
import torch

from conftest import make_cfg, tiny
from dbelief.cli.train import train
from dbelief.core.exact import ExactFilter
from dbelief.core.knowledge import Knowledge, pairwise_lift
from dbelief.core.projected import ProjectedFilter
from dbelief.domains.rocksample import INSTANCES, RockSample, RockSampleEnv, default_groups
from dbelief.rl.builders import make_env
from dbelief.rl.evaluate import evaluate
from dbelief.rl.rollout import RandomPolicy

NORTH, EAST, SOUTH, WEST, SAMPLE = range(5)


def test_published_layouts():
    rs = RockSample.instance("7_8")
    assert (rs.n, rs.k, rs.start, rs.n_actions) == (7, 8, (0, 3), 13)
    assert rs.rocks[0] == (2, 0) and rs.rocks[7] == (1, 6)
    rs = RockSample.instance("11_11")
    assert (rs.n, rs.k, rs.start) == (11, 11, (0, 5)) and rs.rocks[-1] == (9, 9)
    assert set(INSTANCES) == {"7_8", "11_11"}


def test_rules_step_by_step():
    """Each rule of docs/model.md once, by hand: off the grid -100 and stay, Sample on a good
    rock +10 (then bad: -10), Sample on an empty cell -100, the exit East +10 and the end."""
    env = RockSampleEnv(instance=None, n=3, rocks=[[1, 0]], start_cell=[0, 0], batch_size=1, seed=0,
                        return_state=True)
    td = env.reset()
    env._rocks[:] = 1                                      # rock 0 good
    td["action"] = torch.tensor([WEST])
    nxt = env.step(td)["next"]
    assert nxt["reward"].item() == -100.0 and (nxt["x"].item(), nxt["y"].item()) == (0, 0)
    nxt["action"] = torch.tensor([SOUTH])
    nxt = env.step(nxt)["next"]
    assert nxt["reward"].item() == -100.0
    nxt["action"] = torch.tensor([SAMPLE])                   # no rock at (0, 0)
    nxt = env.step(nxt)["next"]
    assert nxt["reward"].item() == -100.0
    nxt["action"] = torch.tensor([EAST])
    nxt = env.step(nxt)["next"]
    assert (nxt["x"].item(), nxt["y"].item(), nxt["reward"].item()) == (1, 0, 0.0)
    nxt["action"] = torch.tensor([SAMPLE])
    nxt = env.step(nxt)["next"]
    assert nxt["reward"].item() == 10.0 and nxt["state", "r0"].item() == 0   # now bad
    nxt["action"] = torch.tensor([SAMPLE])
    nxt = env.step(nxt)["next"]
    assert nxt["reward"].item() == -10.0
    nxt["action"] = torch.tensor([NORTH])
    nxt = env.step(nxt)["next"]
    assert (nxt["x"].item(), nxt["y"].item()) == (1, 1) and not nxt["done"].item()
    for a, done in ((EAST, False), (EAST, True)):
        nxt["action"] = torch.tensor([a])
        nxt = env.step(nxt)["next"]
    assert nxt["reward"].item() == 10.0 and nxt["terminated"].item()


def test_check_accuracy_is_the_published_sensor():
    """``P(right) = (1 + 2^(-d / 20)) / 2``: rock 0 of RS(7,8) at (2, 0) seen from the start
    (0, 3) is ``d = sqrt(13)`` away; from its own cell the check is always right."""
    rs = RockSample.instance("7_8")
    eta = 2 ** (-math.sqrt(13) / 20)
    assert rs.accuracy[0, rs.cell(0, 3)].item() == pytest.approx((1 + eta) / 2, abs=1e-12)
    assert rs.accuracy[0, rs.cell(2, 0)].item() == 1.0
    env = RockSampleEnv("7_8", batch_size=4000, seed=1, return_state=True)
    td = env.reset()
    td["action"] = torch.full((4000,), SAMPLE + 1)            # Check_0 from the start
    nxt = env.step(td)["next"]
    truth = torch.where(nxt["state", "r0"] == 1, 1, 2)
    right = (nxt["obs_r0"] == truth).double().mean().item()
    assert right == pytest.approx((1 + eta) / 2, abs=0.02)
    assert (nxt["obs_r1"] == 0).all()                          # the others read "none"


def test_env_follows_the_model_it_samples():
    """The env's rewards, cells and ends equal the model's tables for the same (a, c, n)."""
    rs = RockSample.instance("7_8")
    m = rs.model()
    B = 2000
    env = RockSampleEnv("7_8", batch_size=B, seed=2)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    cell = torch.randint(0, rs.n_cells, (B,), generator=g)
    rocks = torch.randint(0, 2, (B, rs.k), generator=g)
    a = torch.randint(0, rs.n_actions, (B,), generator=g)
    env._cell, env._rocks = cell.clone(), rocks.clone()
    td = env._step(td.set("action", a))
    n = (rocks << torch.arange(rs.k)).sum(-1)
    full = m.full
    assert torch.equal(td["reward"].squeeze(-1).double(), full(m.reward)[a, cell, n, 0])
    assert torch.equal(td["context"], full(m.next_context)[a, cell, n, 0])
    assert torch.equal(td["terminated"].squeeze(-1), full(m.terminated)[a, cell, n, 0])
    n2 = (env._rocks << torch.arange(rs.k)).sum(-1)
    assert torch.equal(n2, full(m.successor)[a, cell, n, 0])


@pytest.mark.parametrize("instance", [["env.instance=7_8"], ["env.instance=null", "env.n=5", "env.k=6"]])
def test_factored_equals_exact_under_the_independent_prior(instance):
    """With independent rocks and a known cell the factored belief is the exact posterior."""
    beliefs = {}
    for f in ("factored", "exact"):
        cfg = make_cfg("env=rocksample", *instance, f"filter={f}", "method=normal",
                       "dtype=float64")
        env = make_env(cfg, 32, seed=5)
        policy = RandomPolicy(env.action_spec.space.n, torch.Generator().manual_seed(0))
        beliefs[f] = env.rollout(120, policy, break_when_any_done=False)
    for i in range(env.base_env.rules.k):
        key = ("next", f"belief_r{i}")
        torch.testing.assert_close(beliefs["factored"][key], beliefs["exact"][key], atol=1e-12, rtol=0)


def test_correlated_prior_and_its_knowledge():
    rs = RockSample.instance("7_8", correlation=0.9)
    assert rs.groups == ((0, 2), (1, 4), (3, 6), (5, 7))
    p = rs.prior()
    r = rs.configurations().double()
    assert torch.allclose(p @ r, torch.full((8,), 0.5, dtype=torch.float64))      # each rock 1/2
    agree = float(p @ (r[:, 0] == r[:, 2]).double())
    assert agree == pytest.approx(0.9 ** 2 + 0.1 ** 2)
    assert float(p @ (r[:, 0] == r[:, 1]).double()) == pytest.approx(0.5)          # two groups
    kn = rs.knowledge()
    assert torch.allclose(kn[("r0", "r2")], torch.tensor([[0.82, 0.18], [0.18, 0.82]], dtype=torch.float64))
    assert torch.allclose(kn[("r0", "r1")], torch.full((2, 2), 0.5, dtype=torch.float64))
    # The env draws from the same prior.
    env = RockSampleEnv("7_8", correlation=0.9, batch_size=20000, seed=3, return_state=True)
    td = env.reset()
    same = (td["state", "r0"] == td["state", "r2"]).double().mean().item()
    assert same == pytest.approx(0.82, abs=0.015)
    # With groups of two the lift of the pairwise knowledge is the prior itself.
    K = pairwise_lift(Knowledge(kn, rs.attributes), rs.configurations())
    torch.testing.assert_close(K / K.sum(), p)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_bias_init_is_the_plain_filter_bit_for_bit_on_correlated_rocks(dtype):
    """The bias belief of symmetric conditionals is 1/2 for every rock, the factored filter's
    own prior, so ``method=bias_init`` is ``method=normal`` exactly (docs/results_rocksample.md:
    one DQN row stands for both); the three revisions that mix it in each step are not."""
    def beliefs(method):
        cfg = make_cfg("env=rocksample", "env.instance=7_8", "env.correlation=0.9", "filter=factored",
                       f"method={method}", f"dtype={dtype}")
        env = make_env(cfg, 16, seed=7)
        policy = RandomPolicy(env.action_spec.space.n, torch.Generator().manual_seed(0))
        td = env.rollout(60, policy, break_when_any_done=False)
        return torch.cat([td["next", f"belief_r{i}"] for i in range(8)], -1)

    normal = beliefs("normal")
    assert torch.equal(beliefs("bias_init"), normal)
    assert not torch.allclose(beliefs("jeffrey"), normal, atol=1e-3)


def test_default_groups_rule():
    # 0 pairs with its nearest, 2; the lone 1 joins the group of its nearest rock (2: sqrt 41 < sqrt 50).
    assert default_groups([(0, 0), (5, 5), (0, 1)]) == [[0, 1, 2]]
    assert default_groups([(0, 0), (9, 9), (0, 1), (9, 8)]) == [[0, 2], [1, 3]]
    assert default_groups([(0, 0)]) == [[0]]


def test_projected_filter_with_the_lift_reaches_the_exact_mixture_filter():
    """The lift of pairwise knowledge, fitted by enough IPF sweeps, makes the projected filter
    the exact one on groups of two (docs/model.md, "The lift of pairwise knowledge")."""
    rs = RockSample.instance("7_8", correlation=0.9)
    m = rs.model()
    ex, pj = ExactFilter(m), ProjectedFilter(m, sweeps=20)
    c = torch.tensor([rs.cell(2, 0)])
    be = ex.init(torch.zeros(1, 8, dtype=torch.long), m.start_states(), c)
    bp = pj.init(torch.zeros(1, 8, dtype=torch.long), pj.uniform_prior(torch.float64), c)
    g = torch.Generator().manual_seed(4)
    rocks = rs.configurations()[torch.multinomial(rs.prior(), 1, generator=g)][0]
    for t in range(40):
        a = torch.randint(4, 13, (1,), generator=g)          # Sample and Checks from rock 0's cell
        o = torch.zeros(1, 8, dtype=torch.long)
        if a.item() == SAMPLE:
            rocks[0] = 0
        else:                                                 # a reading the sensor can give
            i = a.item() - SAMPLE - 1
            right = torch.rand(1, generator=g).item() < rs.accuracy[i, c].item()
            o[0, i] = 1 + int((rocks[i].item() == 1) != right)
        be, bp = ex.step(be, a, o, c), pj.step(bp, a, o, c)
        for r, v in ex.marginals(be).items():
            torch.testing.assert_close(pj.marginals(bp)[r], v, atol=1e-6, rtol=0)


def test_drawn_instance():
    a, b = RockSample.instance("15_15", map_seed=3), RockSample.instance("15_15", map_seed=3)
    assert a.rocks == b.rocks and a.start == (0, 7) and len(set(a.rocks)) == 15
    assert all(x < 14 for x, _ in a.rocks)
    assert RockSample.instance("15_15", map_seed=4).rocks != a.rocks


def test_discounted_return_of_a_fixed_policy():
    """Always East from (0, 3) on RS(7,8): seven steps, +10 at the seventh:
    ``10 · 0.95^6`` discounted, 10 undiscounted."""
    from tensordict.nn import TensorDictModule

    env = make_env(make_cfg("env=rocksample", "method=normal"), 4, seed=0)
    east = TensorDictModule(lambda c: torch.full_like(c, EAST), in_keys=["context"], out_keys=["action"])
    out = evaluate(env, east, 8)
    assert out["mean_return"] == 10.0 and out["mean_length"] == 7.0
    assert out["mean_discounted_return"] == pytest.approx(10 * 0.95 ** 6)


@pytest.mark.parametrize("overrides, message", [
    (["env.instance=9_x"], "env.instance must be one of 7_8, 11_11 or '<n>_<k>'"),
    (["env.instance=null", "env.n=3", "env.rocks=[[3,0]]"], r"env.rocks: rock 0 at \(3, 0\) is outside"),
    (["env.instance=null", "env.n=3", "env.rocks=[[1,0],[1,0]]"], "env.rocks: rocks 0 and 1 are both on cell"),
    (["env.correlation=0.4"], r"env.correlation must be in \[0.5, 1\]"),
    (["env.correlation=1.5"], r"env.correlation must be in \[0.5, 1\]"),
    (["env.groups=[[0,1],[1,2]]"], "env.groups: rock 1 is in groups 0 and 1"),
    (["env.groups=[[0,0]]"], "env.groups: rock 0 is twice in group 0"),
    (["env.groups=[[0,9]]"], "env.groups: rock 9 in group 0 does not exist"),
    (["env.rocks=[[1,1]]"], "env.rocks: an instance has its own"),
    (["env.instance=null", "env.n=4", "env.k=20"], "env.k must be an integer in 1..12"),
    (["env.instance=11_8"], "env.instance=118: the command line reads n_k as the number 118"),
])
def test_bad_input_names_the_key(overrides, message):
    with pytest.raises(ValueError, match="^env: " + message):
        make_env(make_cfg("env=rocksample", *overrides), 1)


@pytest.mark.slow
@pytest.mark.parametrize("learner, extra", [
    ("qmdp", ["filter=exact", "method=normal", "method.init=start"]),
    ("tabular", ["method=proposed", "learner.gamma=0.95"]),
    ("dqn", ["method=normal", "filter=projected", "env.correlation=0.9", "learner.demo_episodes=4",
             "learner.hidden=[16]", "learner.batch_size=16", "learner.gamma=0.95"]),
])
def test_learners_run_on_rocksample(learner, extra, tmp_path):
    cfg = tiny("env=rocksample", "env.max_steps=40", f"learner={learner}", *extra, tmp_path=tmp_path)
    record = train(cfg)
    assert record["episodes"] == 20 and "mean_discounted_return" in record
    if learner == "qmdp":
        # It samples rocks it believes good and leaves East: better than the exit alone.
        assert record["mean_discounted_return"] > 10 * 0.95 ** 6


@pytest.mark.slow
def test_greedy_action_shares_of_a_saved_run(tmp_path):
    """docs/results_rocksample/greedy_actions.py reads a saved run and splits its greedy steps
    over the actions: shares of known actions that sum to 1, episodes no longer than the limit."""
    import importlib.util

    from dbelief.domains.rocksample.rules import rocksample

    train(tiny("env=rocksample", "env.max_steps=40", "learner=qmdp", "method=normal", tmp_path=tmp_path))
    path = Path(__file__).resolve().parents[1] / "docs" / "results_rocksample" / "greedy_actions.py"
    spec = importlib.util.spec_from_file_location("greedy_actions", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    length, shares = module.action_shares(str(tmp_path), envs=20)
    assert 1 <= length <= 40
    assert set(shares) <= set(rocksample("7_8").action_names)
    assert sum(shares.values()) == pytest.approx(1.0)
    # QMDP under the uniform prior checks (its Checks tie; docs/results_rocksample.md).
    assert any(name.startswith("check") for name in shares)
