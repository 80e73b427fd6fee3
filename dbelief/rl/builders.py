"""Build envs, belief transforms and learners from a composed Hydra config."""

from __future__ import annotations

import torch
from hydra.errors import InstantiationException
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import TransformedEnv

from dbelief.envs.fetch import FetchEnv
from dbelief.envs.grid import FetchMap
from dbelief.core.factored import FactoredFilter
from dbelief.core.knowledge import Knowledge
from dbelief.core.projected import ProjectedFilter, knowledge_support
from dbelief.core.update import BeliefUpdate
from dbelief.runtime.params import ParamsError, apply_revision_params, load_params
from dbelief.rl.env import BeliefEnv
from dbelief.rl.exact_transform import ExactBeliefTransform
from dbelief.rl.transforms import BeliefTransform

__all__ = ["make_env", "make_belief_transform", "make_filter", "make_learner", "resolve_device",
           "filter_name", "FILTERS"]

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


def make_knowledge(spec, fetch_map: FetchMap) -> Knowledge:
    """The domain knowledge (model §4): ``None`` or ``"map"`` derives it from the map; a mapping
    ``{"P_<of>_given_<given>": matrix, ...}`` supplies matrices (every ordered pair of x, y, l)."""
    if spec is None or spec == "map":
        return Knowledge.from_map(fetch_map)
    if isinstance(spec, str):
        raise ValueError(f"knowledge must be 'map' or a mapping of matrices, got {spec!r}")
    spec = OmegaConf.to_container(spec, resolve=True) if OmegaConf.is_config(spec) else dict(spec)
    sizes = dict(zip(("x", "y", "l"), fetch_map.sizes))
    matrices = {}
    for name, value in spec.items():
        of, sep, given = str(name).removeprefix("P_").partition("_given_")
        if not sep or of not in sizes or given not in sizes or of == given:
            raise ValueError(f"knowledge key {name!r} must be P_<of>_given_<given> with of, given in x, y, l")
        P = torch.as_tensor(value, dtype=torch.float64)
        if P.shape != (sizes[given], sizes[of]):
            raise ValueError(
                f"knowledge {name} has shape {tuple(P.shape)}; the map needs "
                f"({sizes[given]}, {sizes[of]})"
            )
        matrices[(given, of)] = P
    return Knowledge(matrices)


def _accepts(node, name: str) -> bool:
    """Whether the class or function named by ``node._target_`` takes the argument ``name``."""
    import inspect

    try:
        sig = inspect.signature(get_object(node._target_))
    except (ValueError, TypeError):
        return False
    return name in sig.parameters


#: The filters of the ``filter`` config group (conf/filter/<name>.yaml; model §3, §3b, §3c).
FILTERS = ("factored", "projected", "exact")


def filter_name(cfg: DictConfig) -> str:
    """``cfg.filter.name`` (``factored`` where a config has no ``filter`` group), checked."""
    node = cfg.get("filter")
    name = "factored" if node is None else node.get("name")
    if name not in FILTERS:
        raise ValueError(f"filter.name must be one of {', '.join(FILTERS)}, got {name!r}")
    return name


def load_knowledge_K(path, fetch_map: FetchMap) -> torch.Tensor:
    """The learned ``K (M_x, M_y, M_l)`` of a ``knowledge.pt`` written by ``python -m dbelief.fit
    filter=projected``; a clear error for a missing, corrupt or foreign file."""
    from pathlib import Path

    path = Path(str(path)).expanduser()
    if not path.is_file():
        raise ValueError(f"filter.knowledge: no knowledge file at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which, not torch's internals
        raise ValueError(f"filter.knowledge: {path} is not a readable knowledge.pt ({type(e).__name__})") from None
    K = data.get("K") if isinstance(data, dict) else None
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != tuple(fetch_map.sizes):
        raise ValueError(f"filter.knowledge: {path} holds no K of shape {tuple(fetch_map.sizes)} for this map")
    if not bool(torch.isfinite(K).all()) or bool((K < 0).any()):
        raise ValueError(f"filter.knowledge: {path} has negative or non-finite entries")
    return K.double()


def make_filter(cfg: DictConfig, fetch_map: FetchMap, learn_transitions: bool = False):
    """The factored-state filter of ``cfg.filter`` (``factored`` or ``projected``).

    The projected filter's ``K`` (``filter.knowledge``) is ``map`` (the map's cells and
    areas), ``support`` (the support of the pairwise ``knowledge:`` matrices, model §4: a
    combination is compatible where every pair allows it; on the default map this is the map's
    ``K``), ``uniform`` (all ones: every combination compatible, no walls known) or the path
    of a ``knowledge.pt`` that ``python -m dbelief.fit filter=projected`` learned."""
    name = filter_name(cfg)
    if name == "factored":
        return FactoredFilter.from_map(fetch_map, learnable_transitions=learn_transitions)
    if name != "projected":
        raise ValueError(f"filter={name} has no factored state")
    if learn_transitions:
        raise ValueError("fit.learn.transitions: filter=projected has no factored transition "
                         "tensors to learn (its dynamics are the map's cell moves); use filter=factored")
    node = cfg.filter
    source = node.get("knowledge", "map")
    if source == "support":
        K = knowledge_support(make_knowledge(cfg.get("knowledge"), fetch_map))
    elif source in ("map", "uniform"):
        K = source
    elif isinstance(source, str) and source.endswith(".pt"):
        K = load_knowledge_K(source, fetch_map)
    else:
        raise ValueError(f"filter.knowledge must be map, support, uniform or a knowledge.pt, got {source!r}")
    sweeps = node.get("sweeps", 1)
    if isinstance(sweeps, bool) or not isinstance(sweeps, int) or sweeps < 0:
        raise ValueError(f"filter.sweeps must be an integer >= 0, got {sweeps!r}")
    return ProjectedFilter.from_map(fetch_map, knowledge=K, sweeps=sweeps)


def _exact_transform(cfg: DictConfig, fetch_map: FetchMap, dtype, compile: bool):
    method = cfg.method
    if method.name != "normal":
        raise ValueError(
            f"filter=exact takes only method=normal (got method={method.name}): a revision of its "
            "marginals cannot be put back into the joint over cells"
        )
    start = OmegaConf.to_container(cfg.env, resolve=True).get("start", "hall")
    try:
        return ExactBeliefTransform.from_map(fetch_map, init=method.get("init", "uniform"), dtype=dtype,
                                             start=start, compile=compile)
    except ValueError as e:
        raise ValueError(f"filter=exact: {e}") from None


def make_belief_transform(
    cfg: DictConfig,
    fetch_map: FetchMap,
    learn_revision: bool = False,
    learn_knowledge: bool = False,
    learn_transitions: bool = False,
):
    """The filter of ``cfg.filter``, the knowledge and the method's revision for ``cfg.method``
    (model §3-6): the revision acts on the marginals after the filter's step.

    ``filter=exact`` (model §3c) takes only ``method=normal``. A method with ``params: PATH``
    takes its revision values, knowledge and (if fitted, factored filter only) transitions
    from that file (written by ``python -m dbelief.fit``). The ``learn_*`` flags make those
    parts trainable (``dbelief.fit`` uses them).
    """
    method = cfg.method
    dtype = _DTYPES.get(cfg.get("dtype", "float32"))
    if dtype is None:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg.dtype!r}")
    compile = bool(cfg.get("compile", False))
    if method.get("removed"):
        raise ValueError(f"method={method.name} is gone: {method.removed}")
    if filter_name(cfg) == "exact":
        return _exact_transform(cfg, fetch_map, dtype, compile)
    extra = {"learnable": True} if learn_revision and _accepts(method.revision, "learnable") else {}
    revision = build(method.revision, "method.revision", **extra)
    ffilter = make_filter(cfg, fetch_map, learn_transitions=learn_transitions)
    knowledge = make_knowledge(cfg.get("knowledge"), fetch_map)
    path = method.get("params")
    if path:
        sizes = dict(zip(("x", "y", "l"), fetch_map.sizes))
        shape = None
        if isinstance(ffilter, FactoredFilter):
            shape = tuple((ffilter.T_support if learn_transitions else ffilter.T_stack).shape)
        data = load_params(path, sizes, shape)
        apply_revision_params(revision, data, path)
        try:
            knowledge = Knowledge(data["knowledge"])
        except ValueError as e:
            raise ParamsError(f"method.params: {path}: {e}") from None
        T = data.get("transitions")
        if T is not None and not isinstance(ffilter, FactoredFilter):
            raise ParamsError(f"method.params: {path} holds fitted factored transitions, which "
                              f"filter={filter_name(cfg)} cannot use; use filter=factored")
        if T is not None:
            if learn_transitions:
                with torch.no_grad():
                    ffilter.T_support.copy_(T > 0)
                    ffilter.T_logits.copy_(torch.log(torch.where(T > 0, T, torch.ones_like(T))))
            else:
                try:
                    ffilter.set_transitions(T)
                except ValueError as e:
                    raise ParamsError(f"method.params: {path}: {e}") from None
    if learn_knowledge:
        knowledge = Knowledge(knowledge.conditionals(), knowledge.attributes, learnable=True)
    if not learn_transitions:
        # Fixed tables in the beliefs' dtype once (the step would convert them every time, and
        # a compiled step would convert them inside its loops); the same values either way.
        ffilter = ffilter.to(dtype)
    try:
        update = BeliefUpdate(ffilter, revision, bias=knowledge, init=method.get("init", "uniform"), dtype=dtype)
    except ValueError as e:
        raise ValueError(f"method: {e}") from None
    return BeliefTransform(update, compile=compile)


def reads_true_state(cfg: DictConfig) -> bool:
    """Whether the learner reads the true state from the tensordict (an env made with
    ``return_state=True``): a tabular learner keyed by it (``learner.key``), a planner or a
    demonstrator acting on it (``learner.rule``, ``learner.demo_rule``)."""
    lc = cfg.learner
    return "true_state" in (lc.get("key"), lc.get("rule"), lc.get("demo_rule"))


def make_env(
    cfg: DictConfig,
    batch_size,
    seed: int | None = None,
    start=None,
    return_state: bool = False,
    device=None,
) -> BeliefEnv:
    """The transformed fetch env: ``FetchEnv`` + ``BeliefTransform`` from a composed config, as
    a :class:`~dbelief.rl.env.BeliefEnv` (a ``TransformedEnv`` whose auto-reset touches only
    the done envs' rows).

    Args:
        cfg: a config composed from ``conf/config.yaml``.
        batch_size: number of envs: ``B``, ``[B]`` or ``torch.Size([B])``.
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
        **kw, batch_size=batch_size, device=device, return_state=return_state,
        seed=cfg.seed if seed is None else seed,
    )
    transform = make_belief_transform(cfg, base.map).to(device)
    return BeliefEnv(base, transform)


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
