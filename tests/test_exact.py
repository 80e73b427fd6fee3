"""The exact joint filter (filter=exact): agreement with the factored filter where the state
factorizes, RL through the same transform keys, and its oracle role on recorded data."""

import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from dbelief import FactoredFilter, make_env
from dbelief.domains.fetch import FetchMap
from dbelief.core.exact import ExactFilter
from dbelief.rl.exact_transform import CELL_KEY
from dbelief.cli.fit import record
from dbelief.domains.fetch.grid import fetch_map
from dbelief.cli.train import train
from dbelief.rl.trajectories import belief_metrics, belief_rollout

from conftest import make_cfg, tiny

D = torch.float64


def test_agrees_with_factored_filter_where_the_state_factorizes():
    # An open one-area rectangle while holding the object: Move is blocked only by the grid's
    # edges, so x and y evolve independently and the factored filter is exact.
    m = FetchMap(map=["hhhhh"] * 4, areas="h", hall="h", target=[0, 0], object=[3, 4])
    ex, fa = ExactFilter(m.model()), FactoredFilter.from_model(m.model())
    g = torch.Generator().manual_seed(0)
    B, (H, W, _) = 6, m.sizes
    x, y = torch.randint(H, (B,), generator=g), torch.randint(W, (B,), generator=g)

    def observe():
        # a value in the Eq. 8 window of the true one, so no update is ruled out
        noise = lambda: torch.randint(-2, 3, (B,), generator=g)  # noqa: E731
        return torch.stack([(x + noise()).clamp(0, H - 1), (y + noise()).clamp(0, W - 1),
                            torch.zeros(B, dtype=torch.long)], -1)

    obs = observe()
    joint = ex.init(obs, ex.uniform_prior(D))
    fact = fa.init(obs, fa.uniform_prior(D))
    hold = torch.ones(B, dtype=torch.bool)
    for _ in range(12):
        a = torch.randint(4, (B,), generator=g)
        d = torch.randint(4, (B,), generator=g)
        move = a == 2
        x = torch.where(move, (x + torch.tensor([-1, 0, 1, 0])[d]).clamp(0, H - 1), x)
        y = torch.where(move, (y + torch.tensor([0, 1, 0, -1])[d]).clamp(0, W - 1), y)
        obs = observe()
        context = d * 2 + hold.long()
        joint = ex(joint, obs, a, context)
        fact = fa(fact, obs, a, context)
        marg, fmarg = ex.marginals(joint), fa.marginals(fact)
        for k in "xyl":
            assert torch.allclose(marg[k], fmarg[k], atol=1e-10), k


def test_move_success_and_collisions(fetch_map):
    m = FetchMap(map=list(fetch_map.map), move_success=0.75)
    ex = ExactFilter(m.model())
    idx = m.cell_index()
    b = torch.zeros(1, ex.size, dtype=D)
    b[0, idx[6, 0]] = 1.0
    one = lambda v: torch.tensor([v])  # noqa: E731
    east = ex.predict(b, one(2), one(1 * 2 + 0))  # Move East, not holding
    assert torch.isclose(east[0, idx[6, 1]], torch.tensor(0.75, dtype=D))
    assert torch.isclose(east[0, idx[6, 0]], torch.tensor(0.25, dtype=D))
    west = ex.predict(b, one(2), one(3 * 2 + 0))  # the wall: stays
    assert west[0, idx[6, 0]] == 1.0


@pytest.mark.slow
def test_exact_method_in_rl(tmp_path):
    env = make_env(make_cfg("filter=exact", "method=normal"), batch_size=8)
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td["next", CELL_KEY].shape == (8, 10, 149)
    assert torch.allclose(td["next", "belief_x"].sum(-1), torch.ones(8, 10), atol=1e-5)
    train(tiny("filter=exact", "method=normal", tmp_path=tmp_path))
    record = json.loads((tmp_path / "eval.json").read_text())
    assert record["filter"] == "exact" and record["method"] == "normal"
    # init=start: the env's start distribution (hall cells) as the prior
    td = make_env(make_cfg("filter=exact", "method=normal", "method.init=start"), batch_size=4).reset()
    assert torch.equal(td["belief_l"], torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(4, 4))
    with pytest.raises(ValueError, match="filter=exact: init must be"):
        make_env(make_cfg("filter=exact", "method=normal", "method.init=bias"), batch_size=1)
    # a revision of the joint's marginals cannot be put back into it
    with pytest.raises(ValueError, match="filter=exact takes only method=normal"):
        make_env(make_cfg("filter=exact", "method=proposed"), batch_size=1)


def test_exact_is_an_oracle_on_recorded_data():
    cfg = make_cfg("method=normal")
    data = record(make_cfg("method=normal", config="fit"), 16, 60, seed=3)
    m = fetch_map(cfg.env)
    nll = {}
    for method in ("normal", "exact"):
        t = make_env(make_cfg("method=normal", f"filter={'exact' if method == 'exact' else 'factored'}"), 1).transform
        with torch.no_grad():
            marg, _ = belief_rollout(t, data)
        nll[method] = belief_metrics(marg, data["state"])["nll"]
    assert nll["exact"] < nll["normal"]
    assert m.n_free == 149
