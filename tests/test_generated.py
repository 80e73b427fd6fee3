"""Generated fetch maps (docs/model.md, "Generated maps"): the layout's required properties,
the same map from the same keys, clear errors, and every filter, learner and the renderer on
one."""

from collections import deque

import pytest
import torch

from conftest import make_cfg, tiny
from dbelief.cli.render import render
from dbelief.cli.train import train
from dbelief.domains.fetch import FetchMap, GeneratedFetchEnv, fetch_map, generate_map
from dbelief.domains.fetch.grid import ROOM_AREAS, WALL, default_max_steps
from dbelief.rl.builders import make_env

# The sizes the scale study measures, and a few in between.
LAYOUTS = [(13, 2), (13, 4), (25, 4), (25, 8), (49, 8), (49, 16), (97, 16), (9, 2), (23, 8)]


def free_cells(grid):
    return {(x, y) for x, row in enumerate(grid) for y, c in enumerate(row) if c != WALL}


def component(grid, start):
    """The free cells reachable from ``start`` by moves N, E, S, W."""
    free, seen, todo = free_cells(grid), {start}, deque([start])
    while todo:
        x, y = todo.popleft()
        for nxt in ((x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)):
            if nxt in free and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def cells_of(grid, area):
    return [(x, y) for x, row in enumerate(grid) for y, c in enumerate(row) if c == area]


@pytest.mark.parametrize("size, rooms", LAYOUTS)
@pytest.mark.parametrize("map_seed", [0, 1, 7])
def test_layout_properties(size, rooms, map_seed):
    m = generate_map(size, rooms, map_seed)
    grid = m["map"]
    assert len(grid) == size and all(len(row) == size for row in grid)
    assert m["areas"] == ROOM_AREAS[:rooms] + "ch"
    # Every free cell reaches every other (one component holds them all).
    free = free_cells(grid)
    assert component(grid, next(iter(free))) == free
    # The bottom row is hall, and the hall's cells are whole rows at the bottom.
    hall = cells_of(grid, "h")
    assert all(c == "h" for c in grid[-1])
    first_hall_row = min(x for x, _ in hall)
    assert set(hall) == {(x, y) for x in range(first_hall_row, size) for y in range(size)}
    sizes = []
    for i, area in enumerate(ROOM_AREAS[:rooms]):
        cells = cells_of(grid, area)
        xs, ys = [x for x, _ in cells], [y for _, y in cells]
        # a rectangle above the hall, walled off from the next room
        assert len(cells) == (max(xs) - min(xs) + 1) * (max(ys) - min(ys) + 1)
        assert max(xs) < first_hall_row
        sizes.append(len(cells))
        # its door: a corridor cell next to one of its cells that also touches the hall
        doors = [(x + 1, y) for x, y in cells if x + 1 < size and grid[x + 1][y] == "c"]
        assert any(grid[x + 1][y] == "h" for x, y in doors), (area, doors)
        # no room cell touches another room's cell (1-cell walls between rooms)
        for x, y in cells:
            for nx, ny in ((x, y - 1), (x, y + 1), (x - 1, y), (x + 1, y)):
                if 0 <= nx < size and 0 <= ny < size:
                    assert grid[nx][ny] in (area, WALL, "c"), (area, grid[nx][ny])
    assert max(sizes) <= 2 * min(sizes)
    # Target and object: corners of two different rooms, the leftmost and the rightmost.
    (tx, ty), (ox, oy) = m["target"], m["object"]
    assert grid[tx][ty] == ROOM_AREAS[0] and grid[ox][oy] == ROOM_AREAS[rooms - 1]
    for x, y in ((tx, ty), (ox, oy)):
        walls = [not (0 <= nx < size and 0 <= ny < size) or grid[nx][ny] == WALL
                 for nx, ny in ((x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1))]
        assert (walls[0] or walls[1]) and (walls[2] or walls[3]), "not a corner"
    FetchMap(**m)  # the fetch map's own checks pass


def test_same_keys_same_map_and_seeds_differ():
    assert generate_map(49, 8, 3) == generate_map(49, 8, 3)
    maps = {tuple(generate_map(49, 8, s)["map"]) for s in range(5)}
    assert len(maps) == 5
    # The layout is written in this repository's terms, so the map of a given seed is fixed:
    # these rows are the map that docs/model.md draws.
    assert generate_map(13, 2, 0)["map"][5] == "#c#########c#"


def test_env_config_and_fetch_map_agree():
    cfg = make_cfg("env=generated", "env.size=25", "env.rooms=4", "env.map_seed=2")
    env = make_env(cfg, 2)
    assert isinstance(env.base_env.base_env, GeneratedFetchEnv)  # under RewardSum (make_env)
    assert env.base_env.map == fetch_map(cfg.env)
    assert env.base_env.map.sizes == (25, 25, 6)
    assert env.base_env.max_steps == default_max_steps(25) == 200
    assert default_max_steps(49) == 392
    assert GeneratedFetchEnv(size=13, rooms=2, max_steps=30).max_steps == 30


@pytest.mark.parametrize("overrides, message", [
    (["env.size=8"], "env.size must be an integer >= 9"),
    (["env.rooms=1"], "env.rooms must be an integer in [2, 16]"),
    (["env.rooms=17"], "env.rooms must be an integer in [2, 16]"),
    (["env.map_seed=-1"], "env.map_seed must be an integer >= 0"),
    (["env.size=13.5"], "env.size must be an integer"),
    (["env.size=13", "env.rooms=8"], "env.size=13 is too small for env.rooms=8"),
    (["+env.map=[h]"], "env.map: a generated map makes its own map"),
])
def test_bad_keys_are_named(overrides, message):
    with pytest.raises(ValueError, match="^env: " + message.replace("[", r"\[").replace("]", r"\]")):
        make_env(make_cfg("env=generated", *overrides), 1)


@pytest.mark.parametrize("filter, method", [("factored", "proposed"), ("projected", "normal"),
                                            ("exact", "normal")])
def test_filters_step_on_a_generated_map(filter, method):
    cfg = make_cfg("env=generated", "env.size=13", "env.rooms=2", f"filter={filter}", f"method={method}")
    env = make_env(cfg, 4, seed=0)
    td = env.rollout(30, break_when_any_done=False)
    for a in ("x", "y", "l"):
        b = td.get(("next", f"belief_{a}"))
        assert torch.allclose(b.sum(-1), torch.ones(()), atol=1e-5)
    assert td.get(("next", "belief_l")).shape[-1] == 4  # 2 rooms, the corridor, the hall


@pytest.mark.slow
@pytest.mark.parametrize("learner, extra", [("tabular", []), ("qmdp", ["method=normal", "filter=projected"]),
                                            ("dqn", ["method=normal", "learner.demo_episodes=8",
                                                     "learner.hidden=[16]", "learner.batch_size=16"])])
def test_learners_train_on_a_generated_map(learner, extra, tmp_path):
    cfg = tiny("env=generated", "env.size=13", "env.rooms=2", f"learner={learner}",
               *extra, tmp_path=tmp_path)
    record = train(cfg)
    assert record["learner"] == learner and record["episodes"] == 20
    if learner == "qmdp":
        assert record["success_rate"] > 0.5  # the planner knows the map


@pytest.mark.slow
def test_render_draws_a_generated_map(tmp_path):
    cfg = make_cfg("env=generated", "env.size=13", "env.rooms=2", "render.steps=5",
                   "render.methods=[normal]", config="render")
    summaries = render(cfg, tmp_path)
    assert set(summaries) == {"normal"} and (tmp_path / "render.png").stat().st_size > 0


@pytest.mark.parametrize("u", [0.0, 0.5, float(torch.nextafter(torch.tensor(1.0), torch.tensor(0.0)))])
def test_observations_stay_in_the_window_at_the_ends_of_u(u):
    """A uniform of exactly 0 (``torch.rand`` can return it) or just below 1 draws an observation
    of nonzero probability (Eq. 8) in every state: it once drew value 0 at u = 0, outside the
    window, which the exact filter (rightly) found impossible."""
    env = GeneratedFetchEnv(size=25, rooms=4, batch_size=1, seed=0)
    mdp = env.map.mdp()
    cells = torch.tensor(env.map.free_cells)
    s = mdp.state_index(cells[:, 0], cells[:, 1], 1, 1)
    obs = env.sample_observation(s, torch.full((len(s), 3), u))
    for k, a in enumerate(("x", "y", "l")):
        Z = env.map.observation_matrix(a)
        truth = env.map.model().states[:, k]
        assert bool((Z[truth, obs[k]] > 0).all()), a


def test_model_env_draw_skips_values_of_probability_zero():
    from dbelief.domains.model_env import ModelEnv

    cdf = torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.0, 1.0]])
    assert ModelEnv._draw(cdf, torch.zeros(2)).tolist() == [1, 2]
    assert ModelEnv._draw(cdf, torch.tensor([0.49, 0.99])).tolist() == [1, 2]
    assert ModelEnv._draw(cdf, torch.tensor([0.5, 0.0])).tolist() == [2, 2]
