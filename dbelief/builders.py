"""Build envs, belief transforms and learners from a composed Hydra config."""

from __future__ import annotations

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import TransformedEnv

from dbelief.envs.fetch import FetchEnv
from dbelief.envs.grid import FetchMap
from dbelief.filter import FactoredFilter
from dbelief.knowledge import Knowledge
from dbelief.transforms import BeliefTransform

__all__ = ["make_env", "make_belief_transform", "make_learner", "resolve_device"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def resolve_device(name) -> torch.device:
    """``cpu``/``cuda``/``cuda:N``, failing clearly where CUDA is asked for but absent."""
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} was asked for, but no CUDA GPU is available")
    return device


def build(node, where: str, **kwargs):
    """``hydra.utils.instantiate`` that surfaces a constructor's own ``ValueError`` (naming the
    bad argument) under the config path it came from, instead of Hydra's wrapper."""
    try:
        return instantiate(node, **kwargs, _convert_="all")
    except InstantiationException as e:
        cause = e.__cause__
        if isinstance(cause, (ValueError, TypeError)):
            raise ValueError(f"{where}: {cause}") from None
        raise


def _env_kwargs(cfg: DictConfig) -> dict:
    kw = OmegaConf.to_container(cfg.env, resolve=True)
    kw.pop("_target_", None)
    return kw


def make_belief_transform(cfg: DictConfig, fetch_map: FetchMap) -> BeliefTransform:
    """The filter, knowledge and the method's revision for ``cfg.method`` (SPEC §3-6)."""
    method = cfg.method
    dtype = _DTYPES.get(cfg.get("dtype", "float32"))
    if dtype is None:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg.dtype!r}")
    revision = build(method.revision, "method.revision")
    knowledge = Knowledge.from_map(fetch_map)
    return BeliefTransform(
        FactoredFilter.from_map(fetch_map), revision, knowledge.biases(),
        init=method.get("init", "uniform"), dtype=dtype,
    )


def make_env(
    cfg: DictConfig,
    batch_size: int,
    seed: int | None = None,
    start=None,
    return_state: bool = False,
    device=None,
) -> TransformedEnv:
    """The transformed fetch env: ``FetchEnv`` + ``BeliefTransform`` from a composed config.

    Args:
        cfg: a config composed from ``conf/config.yaml``.
        batch_size: number of envs ``B``.
        seed: seed of the env's generator (default ``cfg.seed``).
        start: override of ``cfg.env.start`` (evaluation passes ``"hall"``).
        return_state: also write the true state under ``"state"``.
        device: default ``cfg.device``.
    """
    device = resolve_device(device or cfg.get("device", "cpu"))
    kw = _env_kwargs(cfg)
    if start is not None:
        kw["start"] = start
    base = FetchEnv(
        **kw, batch_size=[int(batch_size)], device=device, return_state=return_state,
        seed=cfg.seed if seed is None else seed,
    )
    transform = make_belief_transform(cfg, base.map).to(device)
    return TransformedEnv(base, transform)


def make_learner(cfg: DictConfig, env: TransformedEnv, total_episodes: int):
    """Instantiate ``cfg.learner`` for ``env``."""
    kw = OmegaConf.to_container(cfg.learner, resolve=True)
    # Keys the loop reads, not constructor arguments: the name, and the learner's default
    # training budget (conf/config.yaml takes train.episodes from it).
    kw.pop("name", None)
    kw.pop("train_episodes", None)
    sizes = env.transform.filter.sizes() if hasattr(env.transform, "filter") else None
    return build(
        kw, "learner", sizes=sizes, n_actions=int(env.action_spec.space.n),
        total_episodes=total_episodes, seed=int(cfg.seed), device=env.device,
    )
