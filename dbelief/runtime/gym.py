"""One fetch env behind gymnasium's API, registered as ``dbelief/Fetch-v0``.

A thin adapter over :class:`~dbelief.domains.fetch.env.FetchEnv` with ``batch_size=[1]``, so the
dynamics are the same code. Its default map is the one in ``conf/env/fetch.yaml``. With
``belief="proposed"`` (any ``"[filter/]method"``, :mod:`dbelief.runtime.belief_specs`) the observation also
holds that method's belief ``belief_x``, ``belief_y``, ``belief_l`` (model §3, §6), computed by
the same :class:`~dbelief.rl.transforms.BeliefTransform` as in training, so other libraries can
train on the belief. ``render_mode`` is ``"ansi"`` or ``"rgb_array"``
(:meth:`~dbelief.domains.fetch.env.FetchEnv.render`).

Registered with ``max_episode_steps=200``, the default map's ``max_steps``: gymnasium's
``TimeLimit`` and the env's own truncation end an episode at the same step. An env made with
another ``max_steps`` truncates itself there (pass ``max_episode_steps`` to ``gymnasium.make``
as well where it is above 200).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from dbelief import _gym_registration
from dbelief.domains.fetch.env import RENDER_MODES, FetchEnv
from dbelief.runtime.paths import CONF_DIR

__all__ = ["FetchGymEnv", "default_env_config", "ENV_ID"]

ENV_ID = _gym_registration.ENV_ID
_CONF = CONF_DIR / "env" / "fetch.yaml"


def default_env_config() -> dict:
    """The keys of ``conf/env/fetch.yaml`` (the default map and task settings)."""
    from omegaconf import OmegaConf

    if not _CONF.is_file():
        raise FileNotFoundError(
            f"default env config {_CONF} not found; pass the env's keyword arguments "
            "(map=..., target=..., ...) to gymnasium.make explicitly"
        )
    return OmegaConf.to_container(OmegaConf.load(_CONF), resolve=True)


class FetchGymEnv(gym.Env):
    """``gymnasium.Env`` for one fetch episode at a time.

    Observations are a dict of ``obs_x, obs_y, obs_l, heading, holding`` (ints); the action is
    ``Discrete(4)``. Keyword arguments override those of ``conf/env/fetch.yaml``.

    Args:
        render_mode: ``None``, ``"ansi"`` or ``"rgb_array"``.
        belief: ``None``, or a ``"[filter/]method"`` whose beliefs join the observation as
            ``Box(0, 1, (M,), float32)`` entries ``belief_x``, ``belief_y``, ``belief_l``.
        **kwargs: the env's keys (``conf/env/fetch.yaml``); with ``map`` given, only these.

    Examples:
        >>> import gymnasium as gym, dbelief
        >>> env = gym.make("dbelief/Fetch-v0")
        >>> obs, info = env.reset(seed=0)
        >>> sorted(obs)
        ['heading', 'holding', 'obs_l', 'obs_x', 'obs_y']
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, render_mode: str | None = None, belief: str | None = None, **kwargs):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {list(RENDER_MODES)} or None, got {render_mode!r}")
        self.render_mode = render_mode
        cfg = {**default_env_config(), **kwargs} if "map" not in kwargs else dict(kwargs)
        self.base_env = FetchEnv(**cfg, batch_size=[1], seed=0)
        M_x, M_y, M_l = self.base_env.map.sizes
        space = {
            "obs_x": spaces.Discrete(M_x),
            "obs_y": spaces.Discrete(M_y),
            "obs_l": spaces.Discrete(M_l),
            "heading": spaces.Discrete(4),
            "holding": spaces.Discrete(2),
        }
        self._env, self._beliefs = self.base_env, ()
        if belief is not None:
            self._env = self._with_belief(cfg, belief)
            self._beliefs = tuple(f"belief_{a}" for a in ("x", "y", "l"))
            for key, M in zip(self._beliefs, (M_x, M_y, M_l)):
                space[key] = spaces.Box(0.0, 1.0, (M,), np.float32)
        self.belief = belief
        self.observation_space = spaces.Dict(space)
        self.action_space = spaces.Discrete(4)
        self._td = None

    def _with_belief(self, env_cfg: dict, belief: str):
        """The base env under the :class:`~dbelief.rl.transforms.BeliefTransform` of ``belief``,
        built from the default config with this env's keys."""
        from omegaconf import OmegaConf, open_dict
        from torchrl.envs import TransformedEnv

        from dbelief.rl.builders import make_belief_transform
        from dbelief.runtime.belief_specs import compose_config, variant_config

        cfg = compose_config()
        with open_dict(cfg):
            cfg.env = OmegaConf.create(env_cfg)
        cfg = variant_config(cfg, belief, where="belief")
        return TransformedEnv(self.base_env, make_belief_transform(cfg, self.base_env.map))

    def _obs(self, td) -> dict:
        out = {k: np.int64(td.get(k).reshape(()).item()) for k in self.observation_space.spaces
               if k not in self._beliefs}
        for k in self._beliefs:  # float32 rounding may leave a probability a hair above 1
            out[k] = td.get(k).reshape(-1).to(torch.float32).clamp(0.0, 1.0).numpy()
        return out

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        # The torch generator is seeded from gymnasium's np_random, so reset(seed=s) is
        # reproducible and an unseeded reset continues the seeded stream.
        self.base_env.set_seed(int(self.np_random.integers(2**62)))
        self._td = self._env.reset()
        return self._obs(self._td), {}

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in 0..3, got {action!r}")
        self._td.set("action", torch.tensor([int(action)]))
        nxt = self._env.step(self._td).get("next")
        self._td = nxt
        info = {"success": bool(nxt.get("success").item())}
        return (
            self._obs(nxt), float(nxt.get("reward").item()),
            bool(nxt.get("terminated").item()), bool(nxt.get("truncated").item()), info,
        )

    def render(self):
        """The current state as :attr:`render_mode` draws it (``None`` without one)."""
        if self.render_mode is None:
            return None
        if self._td is None:
            raise RuntimeError("call reset() before render()")
        return self.base_env.render(self.render_mode)


def register() -> None:
    """Register ``dbelief/Fetch-v0`` (``import dbelief`` already does, cheaply)."""
    _gym_registration.register(gym)
