"""FetchEnv: dynamics (model §1), observations (Eq. 8, model §2), specs, seeding, gymnasium."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dbelief.domains.fetch import FetchEnv

L, R, M, G = 0, 1, 2, 3
# From (6, 6) facing North: up the corridor, east along row 2, north to (1, 12), grab the
# object at (0, 12); then west along row 1, down to row 2, west to (2, 0), north to the target.
SHORTEST = [M] * 4 + [R] + [M] * 6 + [L, M, G] + [L] + [M] * 4 + [L, M, R] + [M] * 8 + [R, M, M]


def run_script(env, actions):
    td = env.reset()
    rewards = []
    for a in actions:
        td["action"] = torch.tensor([a])
        nxt = env.step(td)["next"]
        rewards.append(nxt["reward"].item())
        td = nxt
    return rewards, td


def test_scripted_shortest_path(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [6, 6, 0]}, batch_size=[1], seed=0)
    rewards, last = run_script(env, SHORTEST)
    assert len(SHORTEST) == 33
    assert rewards[13] == 20.0 and rewards[-1] == 100.0
    assert sum(rewards) == 89.0
    assert last["terminated"].item() and last["success"].item() and not last["truncated"].item()


def test_shortest_path_planner_agrees(fetch_map):
    from dbelief.domains.fetch.planning import shortest_path_lengths

    assert shortest_path_lengths(fetch_map)[6, 6, 0, 0] == 33


def test_action_indices(env_kwargs):
    """0 turns left, 1 right, 2 moves ahead, 3 grabs (model §1), from (1, 12) facing North."""
    outcomes = {}
    for a in (L, R, M, G):
        for holding in (False, True):
            env = FetchEnv(**{**env_kwargs, "start": [1, 12, 0]}, batch_size=[1], seed=0)
            env.reset()
            env.load_state({**env.state(), "h": torch.tensor([holding])})
            nxt = env.step(TensorDict({"action": torch.tensor([a])}, [1]))["next"]
            s = env.state()
            outcomes[a, holding] = (s["x"].item(), s["y"].item(), s["d"].item(), s["h"].item(), nxt["reward"].item())
    assert outcomes[L, False] == (1, 12, 3, False, -1.0)  # North -> West
    assert outcomes[R, False] == (1, 12, 1, False, -1.0)  # North -> East
    assert outcomes[M, True] == (0, 12, 0, True, -1.0)    # onto the (held) object's cell
    assert outcomes[G, False] == (1, 12, 0, True, 20.0)


def test_collision_ends_episode(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [6, 0, 3]}, batch_size=[1], seed=0)  # facing West
    rewards, last = run_script(env, [M])
    assert rewards == [-10.0] and last["terminated"].item() and not last["success"].item()


def test_collision_can_continue(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [6, 0, 3], "collision_ends_episode": False}, batch_size=[1], seed=0)
    rewards, last = run_script(env, [M, R])
    assert rewards == [-10.0, -1.0] and not last["done"].item()


def test_object_blocks_until_held(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [1, 12, 0]}, batch_size=[1], seed=0)  # under the object
    rewards, last = run_script(env, [G, G, M])  # second grab is a plain step; then move onto it
    assert rewards == [20.0, -1.0, -1.0] and last["holding"].item()
    env = FetchEnv(**{**env_kwargs, "start": [1, 12, 0]}, batch_size=[1], seed=0)
    rewards, last = run_script(env, [M])
    assert rewards == [-10.0] and last["terminated"].item()


def test_truncation(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "max_steps": 3}, batch_size=[2], seed=0)
    td = env.reset()
    for i in range(3):
        td["action"] = torch.full((2,), L)
        nxt = env.step(td)["next"]
        td = nxt
    assert nxt["truncated"].all() and not nxt["terminated"].any()


def test_goal_on_last_step_is_terminated(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [6, 6, 0], "max_steps": 33}, batch_size=[1], seed=0)
    _, last = run_script(env, SHORTEST)
    assert last["terminated"].item() and not last["truncated"].item() and last["success"].item()


def test_move_success(env_kwargs):
    env = FetchEnv(**{**env_kwargs, "start": [10, 6, 0], "move_success": 0.25}, batch_size=[4000], seed=1)
    env.reset()
    nxt = env.step(TensorDict({"action": torch.full((4000,), M)}, [4000]))["next"]
    moved = (env.state()["x"] == 9).float().mean().item()
    assert abs(moved - 0.25) < 0.03
    assert (nxt["reward"] == -1).all()


def test_transition_tensors_match_env_step(fetch_map, env_kwargs):
    """T (model §3) equals the average over free cells of one real env step, from every free
    cell, heading, holding flag and action."""
    cells = fetch_map.free_cells
    combos = [(x, y, d, h, a) for (x, y) in cells for d in range(4) for h in (0, 1) for a in range(4)]
    B = len(combos)
    env = FetchEnv(**env_kwargs, batch_size=[B], seed=0)
    env.reset()
    c = torch.tensor(combos)
    env.load_state({**env.state(), "x": c[:, 0], "y": c[:, 1], "d": c[:, 2], "h": c[:, 3].bool()})
    env.step(TensorDict({"action": c[:, 4]}, [B]))
    s = env.state()
    nxt = {"x": s["x"], "y": s["y"], "l": env.map.tensors()["area"][s["x"], s["y"]]}
    cur = {"x": c[:, 0], "y": c[:, 1], "l": env.map.tensors()["area"][c[:, 0], c[:, 1]]}
    for attr in ("x", "y", "l"):
        T = fetch_map.transition_tensor(attr)
        Msz = T.shape[-1]
        emp = torch.zeros_like(T)
        cnt = torch.zeros(T.shape[:-1], dtype=torch.float64)
        for i in range(B):
            a, d, h = combos[i][4], combos[i][2], combos[i][3]
            emp[a, d, h, cur[attr][i], nxt[attr][i]] += 1
            cnt[a, d, h, cur[attr][i]] += 1
        seen = cnt > 0
        emp[seen] /= cnt[seen].unsqueeze(-1)
        assert torch.allclose(emp[seen], T[seen], atol=1e-12), attr
        # values no free cell has get identity rows
        assert torch.equal(T[~seen], torch.eye(Msz, dtype=torch.float64).expand(*T.shape[:3], Msz, Msz)[~seen])


def test_observation_likelihood_edges(fetch_map):
    Zx = fetch_map.observation_matrix("x")
    assert torch.allclose(Zx[0, :3], torch.tensor([0.3, 0.35, 0.35], dtype=torch.float64))  # K = 3
    assert Zx[0, 3:].sum() == 0
    assert torch.allclose(Zx[1, :4], torch.tensor([0.7 / 3, 0.3, 0.7 / 3, 0.7 / 3], dtype=torch.float64))  # K = 4
    assert torch.allclose(Zx[6, 4:9], torch.tensor([0.175, 0.175, 0.3, 0.175, 0.175], dtype=torch.float64))  # K = 5
    assert torch.allclose(Zx[12, 10:], torch.tensor([0.35, 0.35, 0.3], dtype=torch.float64))
    Zl = fetch_map.observation_matrix("l")
    # l window [l - 2, l + 2] ∩ [0, 3]: K = 3 at l = 0 and 3, K = 4 at l = 1, 2
    assert torch.allclose(Zl[0], torch.tensor([0.3, 0.35, 0.35, 0.0], dtype=torch.float64))
    assert torch.allclose(Zl[1], torch.tensor([0.7 / 3, 0.3, 0.7 / 3, 0.7 / 3], dtype=torch.float64))
    assert torch.allclose(Zl[3], torch.tensor([0.0, 0.35, 0.35, 0.3], dtype=torch.float64))
    assert torch.allclose(Zx.sum(-1), torch.ones(13, dtype=torch.float64))


def test_sampled_observations_follow_eq8(env_kwargs):
    B = 20000
    env = FetchEnv(**{**env_kwargs, "start": [6, 0, 0]}, batch_size=[B], seed=3)
    td = env.reset()
    freq_x = torch.bincount(td["obs_x"], minlength=13).double() / B
    freq_y = torch.bincount(td["obs_y"], minlength=13).double() / B
    freq_l = torch.bincount(td["obs_l"], minlength=4).double() / B
    m = env.map
    assert (freq_x - m.observation_matrix("x")[6]).abs().max() < 0.015
    assert (freq_y - m.observation_matrix("y")[0]).abs().max() < 0.015
    assert (freq_l - m.observation_matrix("l")[3]).abs().max() < 0.015


@pytest.mark.parametrize("B", [1, 64])
def test_check_env_specs(env_kwargs, B):
    check_env_specs(FetchEnv(**env_kwargs, batch_size=[B], seed=0, return_state=True))


def test_start_distributions(env_kwargs):
    env = FetchEnv(**env_kwargs, batch_size=[5000], seed=0, return_state=True)
    td = env.reset()
    assert (td["state", "x"] >= 6).all() and (td["state", "l"] == 3).all()
    assert set(td["heading"].tolist()) == {0, 1, 2, 3}
    env = FetchEnv(**{**env_kwargs, "start": "any"}, batch_size=[5000], seed=0, return_state=True)
    td = env.reset()
    assert set(td["state", "l"].tolist()) == {0, 1, 2, 3}
    assert not ((td["state", "x"] == 0) & (td["state", "y"] == 12)).any()


def test_seeded_and_partial_reset(env_kwargs):
    a = FetchEnv(**env_kwargs, batch_size=[8], seed=5).reset()
    b = FetchEnv(**env_kwargs, batch_size=[8], seed=5).reset()
    assert (a == b).all()
    env = FetchEnv(**env_kwargs, batch_size=[8], seed=5, return_state=True)
    td = env.reset()
    before = td["state"].clone()
    mask = torch.zeros(8, 1, dtype=torch.bool)
    mask[2] = True
    td["_reset"] = mask
    out = env.reset(td)
    keep = ~mask.squeeze(-1)
    assert (out["state", "x"][keep] == before["x"][keep]).all()
    assert (out["obs_x"][keep] == td["obs_x"][keep]).all()


@pytest.mark.parametrize(
    "override, match",
    [
        ({"map": ["11#", "hh"]}, "same non-zero length"),
        ({"map": ["11x", "hhh"]}, "unknown character"),
        ({"target": [5, 0]}, "on a wall"),
        ({"object": [20, 0]}, "outside"),
        ({"p": 0.0}, "p must be in"),
        ({"p": 1.5}, "p must be in"),
        ({"max_steps": 0}, "max_steps"),
        ({"move_success": 0.0}, "move_success"),
        ({"start": [5, 0, 0]}, "start"),
        ({"start": "room"}, "start"),
    ],
)
def test_bad_env_config(env_kwargs, override, match):
    with pytest.raises(ValueError, match=match):
        FetchEnv(**{**env_kwargs, **override}, batch_size=[1])


def test_no_hall(env_kwargs):
    no_hall = [r.replace("h", "2") for r in env_kwargs["map"]]
    with pytest.raises(ValueError, match="no free hall cell"):
        FetchEnv(**{**env_kwargs, "map": no_hall}, batch_size=[1])


def test_unreachable_object(env_kwargs):
    walled = list(env_kwargs["map"])
    walled[5] = "#############"  # close the corridor
    with pytest.raises(ValueError, match="unreachable"):
        FetchEnv(**{**env_kwargs, "map": walled}, batch_size=[1])


def test_gymnasium_registration_and_checker():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import dbelief  # noqa: F401  (registers the id)

    env = gym.make("dbelief/Fetch-v0")
    check_env(env.unwrapped)
    o1, _ = env.reset(seed=3)
    o2, _ = env.reset(seed=3)
    assert o1 == o2
    obs, reward, terminated, truncated, info = env.step(0)
    assert reward == -1.0 and not terminated and "success" in info
