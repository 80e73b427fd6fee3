"""The fetch MDP table (model §1) and its consumers: the env step, the exact filter, the factored
transition tensors (model §3) and the planner all follow the one table."""

import dataclasses

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from dbelief.core.exact import ExactFilter
from dbelief.domains.fetch import FetchEnv
from dbelief.domains.fetch.grid import fetch_map as fetch_map_of_env
from dbelief.domains.fetch.mdp import GRAB, MOVE, TURN_LEFT, TURN_RIGHT
from dbelief.domains.fetch.planning import value_iteration

from conftest import make_cfg

N, E, S, W = range(4)
D = torch.float64


def test_hand_computed_rows(fetch_map):
    mdp = fetch_map.mdp()

    def row(x, y, d, h, a):
        i = (x, y, d, h, a)
        return ((mdp.next_x[i].item(), mdp.next_y[i].item(), mdp.next_d[i].item(), mdp.next_h[i].item()),
                mdp.reward[i].item(), mdp.terminated[i].item(), mdp.goal[i].item(), mdp.collides[i].item())

    # up the corridor from the hall; turns; a grab with nothing in front
    assert row(6, 6, N, 0, MOVE) == ((5, 6, N, False), -1.0, False, False, False)
    assert row(6, 6, N, 0, TURN_LEFT) == ((6, 6, W, False), -1.0, False, False, False)
    assert row(6, 6, W, 1, TURN_RIGHT) == ((6, 6, N, True), -1.0, False, False, False)
    assert row(6, 6, N, 0, GRAB) == ((6, 6, N, False), -1.0, False, False, False)
    # into the wall west of (6, 0), and off the grid north of (0, 0): a collision, staying
    assert row(6, 0, W, 0, MOVE) == ((6, 0, W, False), -10.0, True, False, True)
    assert row(0, 0, N, 1, MOVE) == ((0, 0, N, True), -10.0, True, False, True)
    # the object at (0, 12) blocks until held; the grab that takes it
    assert row(1, 12, N, 0, MOVE) == ((1, 12, N, False), -10.0, True, False, True)
    assert row(1, 12, N, 0, GRAB) == ((1, 12, N, True), 20.0, False, False, False)
    assert row(1, 12, N, 1, GRAB) == ((1, 12, N, True), -1.0, False, False, False)
    assert row(1, 12, N, 1, MOVE) == ((0, 12, N, True), -1.0, False, False, False)
    # the target (0, 0): +100 and the end only while holding
    assert row(1, 0, N, 1, MOVE) == ((0, 0, N, True), 100.0, True, True, False)
    assert row(1, 0, N, 0, MOVE) == ((0, 0, N, False), -1.0, False, False, False)
    # a wall cell is not a state: every action is a self-loop
    assert row(5, 0, E, 0, TURN_LEFT) == ((5, 0, E, False), -1.0, False, False, False)
    assert not mdp.open[5, 0].any() and not mdp.collides[5, 0].any()
    # only the object's two free neighbours, facing it, differ between holding and not
    assert (mdp.open[..., 1] & ~mdp.open[..., 0]).nonzero().tolist() == [[0, 11, E], [1, 12, N]]
    assert (mdp.open[..., 0] & ~mdp.open[..., 1]).sum() == 0
    # front cells: off the grid at the top edge, else one step ahead
    assert not mdp.on_grid[0, 3, N] and mdp.front_cell[0, 3, N] == 3
    assert mdp.on_grid[6, 6, N] and mdp.front_cell[6, 6, N] == 5 * 13 + 6
    assert mdp.object_blocks[1, 12, N].tolist() == [True, False]


def test_collision_rule_and_move_success(fetch_map):
    free = dataclasses.replace(fetch_map, collision_ends_episode=False, move_success=0.6).mdp()
    assert free.collides[6, 0, W, 0, MOVE] and not free.terminated[6, 0, W, 0, MOVE]
    assert free.terminated[1, 0, N, 1, MOVE]  # the goal still ends the episode
    assert free.p_success[6, 6, N, 0, MOVE].item() == 0.6  # a Move that would succeed
    for i in [(6, 0, W, 0, MOVE), (6, 6, N, 0, TURN_LEFT), (1, 12, N, 0, GRAB)]:
        assert free.p_success[i].item() == 1.0  # collisions, turns and grabs never fail
    assert torch.equal(free.reward, fetch_map.mdp().reward)
    with pytest.raises(ValueError, match="collision_ends_episode"):
        dataclasses.replace(fetch_map, collision_ends_episode="no")


def _all_free_states(fetch_map, repeats=1):
    combos = [(x, y, d, h, a) for x, y in fetch_map.free_cells for d in range(4) for h in (0, 1) for a in range(4)]
    return torch.tensor(combos).repeat(repeats, 1).unbind(-1)


@pytest.mark.parametrize("collision_ends_episode", [True, False])
@pytest.mark.parametrize("move_success", [1.0, 0.6])
def test_env_step_is_the_table(env_kwargs, collision_ends_episode, move_success):
    """One env step from every free (x, y, d, h, a) gives the table's successor, reward,
    termination and success; a Move that would succeed fails (stay, -1) at rate 1 - p."""
    kw = {**env_kwargs, "collision_ends_episode": collision_ends_episode, "move_success": move_success}
    env = FetchEnv(**kw, batch_size=[1], seed=0)
    repeats = 1 if move_success == 1.0 else 8
    x, y, d, h, a = _all_free_states(env.map, repeats)
    B = x.numel()
    env = FetchEnv(**kw, batch_size=[B], seed=0)
    env.reset()
    env.load_state({**env.state(), "x": x, "y": y, "d": d, "h": h.bool(), "t": torch.zeros(B, dtype=torch.long)})
    out = env.step(TensorDict({"action": a}, [B]))["next"]
    after = env.state()
    mdp = env.map.mdp()
    i = (x, y, d, h, a)
    took = ((after["x"] == mdp.next_x[i]) & (after["y"] == mdp.next_y[i])
            & (after["d"] == mdp.next_d[i]) & (after["h"] == mdp.next_h[i]))
    stayed = (after["x"] == x) & (after["y"] == y) & (after["d"] == d) & (after["h"] == h.bool())
    can_fail = mdp.p_success[i] < 1
    assert (took | (stayed & can_fail)).all()
    assert torch.equal(out["reward"].squeeze(-1), torch.where(took, mdp.reward[i], -1.0).float())
    assert torch.equal(out["terminated"].squeeze(-1), took & mdp.terminated[i])
    assert torch.equal(out["success"].squeeze(-1), took & mdp.goal[i])
    assert torch.equal(out["done"], out["terminated"]) and not out["truncated"].any()
    assert torch.equal(out["heading"], after["d"]) and torch.equal(out["holding"], after["h"])
    if move_success == 1.0:
        assert took.all()
    else:
        assert can_fail.sum() > 5000
        assert abs(took[can_fail].double().mean().item() - move_success) < 0.03
    # the collision rule: a Move into a wall ends the episode or not
    wall = (x == 6) & (y == 0) & (d == W) & (a == MOVE)
    assert out["terminated"].squeeze(-1)[wall].all() == collision_ends_episode
    assert (out["reward"].squeeze(-1)[wall] == -10).all()


def test_observation_sampler_is_the_inverse_cdf(env_kwargs):
    """The env's compact sampler equals the plain inverse CDF of Eq. 8, ``#{j: F_v(j) <= u}``
    (the first j with u < F_v(j)) clamped to M - 1 on float32 rows, for every state and at the
    edges u = 0 and u = F."""
    env = FetchEnv(**env_kwargs, batch_size=[1], seed=0)
    m = env.map
    cdfs = [m.observation_matrix(a).cumsum(-1).float() for a in "xyl"]
    edges = torch.cat([c.reshape(-1) for c in cdfs] + [torch.tensor([0.0, 0.5])]).unique()
    edges = edges[edges < 1]
    us = torch.cat([edges, torch.nextafter(edges, torch.ones(())), torch.rand(50, generator=torch.Generator().manual_seed(0))])
    cells = torch.tensor(m.free_cells)
    c, j = torch.cartesian_prod(torch.arange(len(cells)), torch.arange(len(us))).unbind(-1)
    x, y = cells[c].unbind(-1)
    values = (x, y, m.tensors()["area"][x, y])
    u = us[j].unsqueeze(-1).expand(-1, 3)
    got = env.sample_observation(m.mdp().state_index(x, y, 0, 0), u)
    for k, (cdf, v) in enumerate(zip(cdfs, values)):
        expected = (cdf[v] <= u[:, k : k + 1]).sum(-1).clamp_max(cdf.shape[-1] - 1)
        assert torch.equal(got[k], expected), "xyl"[k]
    assert got.dtype == torch.long


def test_exact_filter_follows_the_table(fetch_map):
    m = dataclasses.replace(fetch_map, move_success=0.75)
    ex, idx = ExactFilter(m.model()), m.cell_index()
    one = lambda v: torch.tensor([v])  # noqa: E731
    b = torch.zeros(1, ex.size, dtype=D)
    b[0, idx[1, 12]] = 1.0  # just south of the object, facing it
    # the context is heading * 2 + holding
    stay = ex.predict(b, one(MOVE), one(N * 2 + 0))
    assert stay[0, idx[1, 12]] == 1.0
    held = ex.predict(b, one(MOVE), one(N * 2 + 1))
    assert held[0, idx[0, 12]].item() == 0.75 and held[0, idx[1, 12]].item() == 0.25
    assert torch.equal(ex.predict(b, one(GRAB), one(N * 2 + 0)), b)
    assert torch.equal(ex.predict(b, one(TURN_LEFT), one(N * 2 + 1)), b)


def test_transition_tensor_rows_hand_computed(fetch_map):
    Tx = fetch_map.transition_tensor("x")
    # row 6 (13 hall cells), Move North: only (6, 6) enters the corridor
    assert Tx[MOVE, N, 0, 6, 5].item() == pytest.approx(1 / 13)
    assert Tx[MOVE, N, 0, 6, 6].item() == pytest.approx(12 / 13)
    # row 1 (11 free cells), Move North: all but the one under the unheld object reach row 0
    assert Tx[MOVE, N, 0, 1, 0].item() == pytest.approx(10 / 11)
    assert Tx[MOVE, N, 1, 1, 0].item() == 1.0
    # the corridor (8 cells), Move South: only (5, 6) steps into the hall
    Tl = fetch_map.transition_tensor("l")
    assert Tl[MOVE, S, 0, 1, 3].item() == pytest.approx(1 / 8)
    assert Tl[GRAB, S, 0].equal(torch.eye(4, dtype=D))
    # move_success folded in: holding, row 1 North moves with p, stays with 1 - p
    Tx = dataclasses.replace(fetch_map, move_success=0.5).transition_tensor("x")
    assert Tx[MOVE, N, 1, 1, 0].item() == 0.5 and Tx[MOVE, N, 1, 1, 1].item() == 0.5


def test_planner_follows_the_table(fetch_map):
    # move_success applies to Moves only: the grab under the object never fails
    slippery = dataclasses.replace(fetch_map, move_success=0.5)
    q = value_iteration(slippery, 200)
    v = q.max(-1).values
    assert q[1, 12, N, 0, GRAB].item() == pytest.approx(20.0 + v[1, 12, N, 1].item())
    # the map's own collision rule is the default
    free = dataclasses.replace(fetch_map, collision_ends_episode=False)
    assert torch.equal(value_iteration(free, 200), value_iteration(fetch_map, 200, collision_ends_episode=False))


def test_fetch_map_from_config(env_kwargs):
    node = make_cfg("env.move_success=0.5", "env.collision_ends_episode=false").env
    m = fetch_map_of_env(node)
    assert m == FetchEnv(**OmegaConf.to_container(node, resolve=True), batch_size=[1]).map
    assert (m.move_success, m.collision_ends_episode) == (0.5, False)
    assert fetch_map_of_env(env_kwargs) == fetch_map_of_env(make_cfg().env)
    for bad in ({"p": 0.3}, ["11", "hh"]):
        with pytest.raises(ValueError, match="env must be the env config"):
            fetch_map_of_env(bad)


def test_cell_dynamics_batched_step(fetch_map):
    """The joint-over-cells step of the FetchMDP docstring (the projected filter's step 2)."""
    mdp = dataclasses.replace(fetch_map, move_success=0.75).mdp()
    dest, p = mdp.cell_dynamics()
    assert dest.shape == p.shape == (4, 2, 4, 169)
    q = torch.zeros(3, 169, dtype=D)
    q[:, 1 * 13 + 12] = 1.0  # all on (1, 12), facing North, under the object
    d, h, a = torch.tensor([N, N, N]), torch.tensor([0, 1, 1]), torch.tensor([MOVE, MOVE, GRAB])
    nxt = torch.zeros_like(q).scatter_add(-1, dest[d, h, a], p[d, h, a] * q) + (1 - p[d, h, a]) * q
    assert nxt[0, 1 * 13 + 12] == 1.0                                          # blocked by the object
    assert (nxt[1, 12].item(), nxt[1, 1 * 13 + 12].item()) == (0.75, 0.25)     # held: moves with p
    assert torch.equal(nxt[2], q[2])                                           # a Grab never moves
