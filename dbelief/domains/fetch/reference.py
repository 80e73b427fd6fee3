"""The per-env numpy loop a paper's author would write: the benchmark's baseline.

One env at a time: the fetch dynamics (model §1), an Eq. 8 observation, the factored filter
(model §3), the proposed revision (model §5-6) and the quantized Q-learning key (model §7), all on
numpy arrays read off the same :class:`~dbelief.domains.fetch.grid.FetchMap` as the torch code (the
dynamics from its :meth:`~dbelief.domains.fetch.grid.FetchMap.mdp` table, one lookup per step).
"""

from __future__ import annotations

import numpy as np

from dbelief.domains.fetch.grid import ATTRIBUTES, FetchMap
from dbelief.domains.fetch.mdp import REWARD_STEP

__all__ = ["NumpyFetchBelief"]


def _power_mean(u, v, beta, r):
    if r == 0:
        return u ** (1 - beta) * v**beta
    with np.errstate(divide="ignore"):
        return ((1 - beta) * u**r + beta * v**r) ** (1 / r)


def _proposed(b, bias, beta, r, threshold):
    diff = np.abs(bias - b)
    i = int(np.argmax(diff))
    if diff[i] > threshold:
        new_i = _power_mean(b[i], bias[i], beta, r)
        if b[i] < 1:
            b = b * ((1 - new_i) / (1 - b[i]))
        else:
            rest = bias.copy()
            rest[i] = 0
            b = rest / rest.sum() * (1 - new_i)
        b[i] = new_i
    m = _power_mean(b, bias, beta, r)
    s = m.sum()
    return bias.copy() if s == 0 else m / s


class NumpyFetchBelief:
    """One fetch env with the proposed method's belief, stepped in plain Python and numpy.

    Args:
        fetch_map: the map (source of T, Z, knowledge biases and the dynamics tables).
        biases: the bias belief of each attribute (``{"x": (13,), ...}``).
        beta, r, threshold: the proposed revision's parameters.
        max_steps, seed: episode length and the numpy generator's seed.
    """

    def __init__(self, fetch_map: FetchMap, biases, beta=0.5, r=1.0, threshold=0.1, max_steps=200, seed=0):
        self.m = fetch_map
        self.T = {a: fetch_map.transition_tensor(a).numpy() for a in ATTRIBUTES}
        self.Z = {a: fetch_map.observation_matrix(a).numpy() for a in ATTRIBUTES}
        self.cdf = {a: np.cumsum(z, axis=1) for a, z in self.Z.items()}
        self.bias = {a: np.asarray(biases[a], dtype=np.float64) for a in ATTRIBUTES}
        t = fetch_map.tensors()
        self.area, self.hall = t["area"].numpy(), t["hall_cells"].numpy()
        mdp = fetch_map.mdp()
        # (x, y, d, h, a) -> (x', y', d', h', reward, terminated, p_success), as Python values
        self.table = [
            v.tolist() for v in (mdp.next_x, mdp.next_y, mdp.next_d, mdp.next_h, mdp.reward,
                                 mdp.terminated, mdp.p_success)
        ]
        self.beta, self.r, self.threshold, self.max_steps = beta, r, threshold, max_steps
        self.rng = np.random.default_rng(seed)

    def _observe(self, values):
        return {a: int(np.searchsorted(self.cdf[a][v], self.rng.random(), side="right"))
                for a, v in zip(ATTRIBUTES, values)}

    def _revise(self, b):
        return {a: _proposed(b[a], self.bias[a], self.beta, self.r, self.threshold) for a in ATTRIBUTES}

    def belief_reset(self, obs):
        b = {}
        for a in ATTRIBUTES:
            lik = self.Z[a][:, obs[a]]
            b[a] = lik / lik.sum()
        return self._revise(b)

    def belief_step(self, b, obs, action, d, h):
        out = {}
        for a in ATTRIBUTES:
            prior = b[a] @ self.T[a][action, d, int(h)]
            lik = self.Z[a][:, obs[a]]
            post = lik * prior
            s = post.sum()
            out[a] = post / s if s > 0 else lik / lik.sum()
        return self._revise(out)

    def key(self, b, d, h):
        return tuple(np.floor(np.concatenate([b[a] for a in ATTRIBUTES]) * 10 + 0.5).astype(int)) + (d, int(h))

    def reset(self):
        x, y = self.hall[self.rng.integers(len(self.hall))]
        self.s = [int(x), int(y), int(self.rng.integers(4)), False, 0]
        x, y, d, h, _ = self.s
        self.b = self.belief_reset(self._observe((x, y, self.area[x, y])))
        return self.key(self.b, d, h)

    def step(self, action: int):
        """One env step, observation, filter step, revision and key; returns (key, reward, done)."""
        x, y, d, h, t = self.s
        nx, ny, nd, nh, reward, done, p = (v[x][y][d][int(h)][action] for v in self.table)
        if p < 1 and self.rng.random() >= p:  # a Move that fails (model §1): stay, -1
            nx, ny, nd, nh, reward, done = x, y, d, h, REWARD_STEP, False
        t += 1
        obs = self._observe((nx, ny, self.area[nx, ny]))
        self.b = self.belief_step(self.b, obs, action, d, h)
        self.s = [nx, ny, nd, nh, t]
        return self.key(self.b, nd, nh), reward, done or t >= self.max_steps
