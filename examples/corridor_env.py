"""An env of your own: a gymnasium env whose observation is a belief revised with domain
knowledge by dbelief's operators.

A robot on a corridor of ``n`` cells, in ``zones`` zones of equal length, does not know its cell
``x`` or its zone ``z``: each step it sees a noisy cell (Eq. 8's window: the true cell with
probability ``p``, else one of the cells within ``radius``) and a noisy zone (the true one with
probability ``p_zone``). Its belief is factored (one Bayes filter per attribute, paper Eq. 1);
the knowledge "zone ``z`` is cells ``z*w .. z*w+w-1``" (``P(z | x)``, ``P(x | z)``, Eq. 5) gives
the bias beliefs (Eq. 6), and the revision is the paper's method by default,
``Normalization(JeffreyRevision(b, b*), b*)`` (Section III-D; any revision module works). The
observation an agent gets is ``{"belief_x": (n,), "belief_z": (zones,)}``, float32.

Actions: 0 left, 1 right. Reward -1 a step, +10 (and the end) on reaching the right end.

Run: ``python examples/corridor_env.py`` (a greedy "always right" episode, printed).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from dbelief import BayesFilter, BeliefUpdate, FactoredFilter, JeffreyNormalization, Knowledge


def _window(n: int, radius: int, p: float) -> torch.Tensor:
    """``Z[v, o]``: ``o = v`` with probability ``p``, else uniform over the other values within
    ``radius`` (clipped at the ends), ``(n, n)`` float64."""
    Z = torch.zeros(n, n, dtype=torch.float64)
    for v in range(n):
        near = [o for o in range(max(0, v - radius), min(n, v + radius + 1)) if o != v]
        Z[v, v] = p if near else 1.0
        for o in near:
            Z[v, o] = (1.0 - p) / len(near)
    return Z


class CorridorBeliefEnv(gym.Env):
    """The corridor, observed through its revised belief.

    Args:
        n, zones: cells and zones (``n`` a multiple of ``zones``).
        p, radius: the cell sensor (as ``p``, ``obs_radius`` of the fetch env).
        p_zone: the zone sensor's accuracy.
        revision: a revision module ``(b, b*) -> b'`` (default the proposed method's).
        max_steps: truncation.
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, n: int = 12, zones: int = 3, p: float = 0.4, radius: int = 2, p_zone: float = 0.8,
                 revision=None, max_steps: int = 50, render_mode: str | None = None):
        if n % zones:
            raise ValueError(f"n={n} must be a multiple of zones={zones}")
        self.n, self.zones, self.max_steps, self.render_mode = n, zones, max_steps, render_mode
        w = n // zones
        zone_of = torch.arange(n) // w
        # Moves: x -> x -/+ 1, clipped at the walls. T[a, c, x, x'] with one context (nothing
        # else is observed).
        Tx = torch.zeros(2, 1, n, n, dtype=torch.float64)
        for x in range(n):
            Tx[0, 0, x, max(0, x - 1)] = 1.0
            Tx[1, 0, x, min(n - 1, x + 1)] = 1.0
        P_z_given_x = torch.nn.functional.one_hot(zone_of, zones).double()  # (n, zones)
        P_x_given_z = P_z_given_x.t() / P_z_given_x.sum(0, keepdim=True).t()  # uniform within a zone
        Tz = P_x_given_z @ Tx @ P_z_given_x  # the zone's move, a cell of the zone drawn uniformly
        self.Z = {"x": _window(n, radius, p), "z": torch.full((zones, zones), (1 - p_zone) / (zones - 1),
                                                               dtype=torch.float64).fill_diagonal_(p_zone)}
        filt = FactoredFilter({"x": BayesFilter(Tx, self.Z["x"]), "z": BayesFilter(Tz, self.Z["z"])})
        knowledge = Knowledge({("x", "z"): P_z_given_x, ("z", "x"): P_x_given_z}, attributes=("x", "z"))
        revision = JeffreyNormalization(beta=0.5, r=1.0, threshold=0.1) if revision is None else revision
        self.update = BeliefUpdate(filt, revision, bias=knowledge, dtype=torch.float64)
        self.zone_of = zone_of
        self.observation_space = spaces.Dict({
            "belief_x": spaces.Box(0.0, 1.0, (n,), np.float32),
            "belief_z": spaces.Box(0.0, 1.0, (zones,), np.float32),
        })
        self.action_space = spaces.Discrete(2)
        self._state = None

    def _observe(self) -> torch.Tensor:
        x = self._x
        o_x = self.np_random.choice(self.n, p=self.Z["x"][x].numpy())
        o_z = self.np_random.choice(self.zones, p=self.Z["z"][self.zone_of[x]].numpy())
        return torch.tensor([[o_x, o_z]])

    def _obs(self) -> dict:
        m = self.update.marginals(self._state)
        return {f"belief_{a}": m[a][0].to(torch.float32).clamp(0, 1).numpy() for a in ("x", "z")}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x, self._t = int(self.np_random.integers(self.n // 2)), 0  # somewhere in the left half
        self._state = self.update.reset(self._observe())
        return self._obs(), {"x": self._x}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 or 1, got {action!r}")
        a = int(action)
        self._x = max(0, self._x - 1) if a == 0 else min(self.n - 1, self._x + 1)
        self._t += 1
        context = torch.zeros(1, dtype=torch.long)  # the one context: nothing is fully observed
        self._state = self.update.step(self._state, torch.tensor([a]), self._observe(), context)
        terminated = self._x == self.n - 1
        reward = 10.0 if terminated else -1.0
        return self._obs(), reward, terminated, self._t >= self.max_steps and not terminated, {"x": self._x}

    def render(self):
        if self.render_mode == "ansi":
            return "".join("R" if c == self._x else "." for c in range(self.n))
        return None


if __name__ == "__main__":
    env = CorridorBeliefEnv(render_mode="ansi")
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        top = int(obs["belief_x"].argmax())
        print(env.render(), f"true x={info['x']:2d}  belief's top x={top:2d} ({obs['belief_x'][top]:.2f})")
        obs, reward, terminated, truncated, info = env.step(1)
        done = terminated or truncated
    print(env.render(), "reached the end" if terminated else "truncated")
