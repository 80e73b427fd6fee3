"""Build envs, belief transforms and learners from a composed Hydra config."""

from __future__ import annotations

import torch
from hydra.errors import InstantiationException
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs import Compose, RewardSum, Transform, TransformedEnv

from dbelief.core.factored import FactoredFilter
from dbelief.core.knowledge import Knowledge
from dbelief.core.model import FactoredPOMDP
from dbelief.core.update import BeliefUpdate
from dbelief.domains.fetch.grid import FetchMap
from dbelief.domains.fetch.projected import GridProjectedFilter, knowledge_support
from dbelief.rl.params import ParamsError, apply_revision_params, load_params
from dbelief.rl.belief_env import BeliefEnv
from dbelief.rl.exact_transform import ExactBeliefTransform
from dbelief.rl.transforms import INIT_KEY, BeliefTransform, obs_key

__all__ = ["make_env", "make_belief_transform", "make_filter", "make_learner", "resolve_device",
           "filter_name", "FILTERS", "NO_FILTER", "ObservationTransform", "OBSERVATION_KEY",
           "add_env_transforms", "check_no_filter", "observation_transform", "belief_transform"]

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


def model_of(domain, start="hall") -> FactoredPOMDP:
    """The :class:`~dbelief.core.model.FactoredPOMDP` of ``domain``: a model as it is, an env's
    ``.model``, or a fetch map's (:meth:`~dbelief.domains.fetch.grid.FetchMap.model`)."""
    if isinstance(domain, FactoredPOMDP):
        return domain
    if isinstance(domain, FetchMap):
        return domain.model(start)
    model = getattr(domain, "model", None)
    if isinstance(model, FactoredPOMDP):
        return model
    raise TypeError(f"expected a FactoredPOMDP, an env with .model or a FetchMap, got {type(domain).__name__}")


def _fetch_map_of(domain) -> FetchMap | None:
    if isinstance(domain, FetchMap):
        return domain
    m = getattr(domain, "map", None)
    return m if isinstance(m, FetchMap) else None


def make_knowledge(spec, model: FactoredPOMDP) -> Knowledge:
    """The domain knowledge (model §4): ``None`` or ``"map"`` takes the model's (by default a
    uniform draw over its hidden states); a mapping ``{"P_<of>_given_<given>": matrix, ...}``
    supplies matrices (every ordered pair of the model's attributes)."""
    if spec is None or spec == "map":
        return Knowledge.from_model(model)
    if isinstance(spec, str):
        raise ValueError(f"knowledge must be 'map' or a mapping of matrices, got {spec!r}")
    spec = OmegaConf.to_container(spec, resolve=True) if OmegaConf.is_config(spec) else dict(spec)
    sizes = model.sizes
    names = ", ".join(model.attributes)
    matrices = {}
    for name, value in spec.items():
        of, sep, given = str(name).removeprefix("P_").partition("_given_")
        if not sep or of not in sizes or given not in sizes or of == given:
            raise ValueError(f"knowledge key {name!r} must be P_<of>_given_<given> with of, given in {names}")
        P = torch.as_tensor(value, dtype=torch.float64)
        if P.shape != (sizes[given], sizes[of]):
            raise ValueError(
                f"knowledge {name} has shape {tuple(P.shape)}; the model needs "
                f"({sizes[given]}, {sizes[of]})"
            )
        matrices[(given, of)] = P
    return Knowledge(matrices, model.attributes)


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
#: ``filter=none`` (model §7c): no belief; the learner reads the raw observations.
NO_FILTER = "none"
#: Where :class:`ObservationTransform` writes the raw observation's features.
OBSERVATION_KEY = "observation"


def filter_name(cfg: DictConfig) -> str:
    """``cfg.filter.name`` (``factored`` where a config has no ``filter`` group), checked."""
    node = cfg.get("filter")
    name = "factored" if node is None else node.get("name")
    if name not in (*FILTERS, NO_FILTER):
        raise ValueError(f"filter.name must be one of {', '.join((*FILTERS, NO_FILTER))}, got {name!r}")
    return name


class ObservationTransform(Transform):
    """``filter=none`` (model §7c): no belief, the observation passed through as features.

    Writes ``observation`` ``(B, Σ_i M_i + A)`` float: the one-hot observation of each
    attribute (``obs_<attribute>``, ``M_i`` values) and the one-hot action taken before it
    (zeros at an episode's first step), so that a learner with memory (a recurrent network,
    ``learner=drqn``) sees the whole stream of observations and actions; the context (fetch:
    heading and holding) stays under ``context``, as for every filter.

    Args:
        sizes: number of values of each observed attribute, e.g. ``{"x": 13, "y": 13, "l": 4}``.
        n_actions: size of the action space.
        dtype: dtype of the features.
    """

    def __init__(self, sizes: dict[str, int], n_actions: int, dtype=torch.float32):
        self.sizes, self.n_actions, self.dtype = dict(sizes), int(n_actions), dtype
        super().__init__(in_keys=[obs_key(a) for a in self.sizes] + ["action"],
                         out_keys=[OBSERVATION_KEY])

    @classmethod
    def from_env(cls, env, dtype=torch.float32) -> "ObservationTransform":
        """The transform of a domain's env: its observed attributes (``env.model.attributes``)
        with the sizes of their observation specs, and its action space."""
        attributes = model_of(env).attributes
        sizes = {a: int(env.observation_spec[obs_key(a)].space.n) for a in attributes}
        return cls(sizes, int(env.action_spec.space.n), dtype)

    @property
    def size(self) -> int:
        """The width of the features, ``Σ_i M_i + A``."""
        return sum(self.sizes.values()) + self.n_actions

    def features(self, td: TensorDictBase, prev_action: torch.Tensor | None) -> torch.Tensor:
        """The features ``(*batch, size)`` of ``td``'s observations after ``prev_action``
        (``(*batch,)`` int; ``None``: an episode's first step)."""
        parts = [torch.nn.functional.one_hot(td.get(obs_key(a)).long(), n).to(self.dtype)
                 for a, n in self.sizes.items()]
        if prev_action is None:
            parts.append(torch.zeros(*parts[0].shape[:-1], self.n_actions, dtype=self.dtype,
                                     device=parts[0].device))
        else:
            parts.append(torch.nn.functional.one_hot(prev_action.long(), self.n_actions).to(self.dtype))
        return torch.cat(parts, -1)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Every row: TorchRL keeps the rows of the envs that are not reset from the running one.
        return tensordict_reset.set(OBSERVATION_KEY, self.features(tensordict_reset, None))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(OBSERVATION_KEY, self.features(next_tensordict, tensordict.get("action")))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The features at every step of a tensordict whose last batch dim is time (a
        recording), the previous action zeroed where ``is_init`` marks an episode's start."""
        action = tensordict.get("action").long()
        prev = torch.cat([torch.zeros_like(action[..., :1]), action[..., :-1]], -1)
        feats = self.features(tensordict, prev)
        first = tensordict.get(INIT_KEY, None)
        first = (torch.zeros_like(action, dtype=torch.bool) if first is None
                 else first.reshape(action.shape).clone())
        first[..., 0] = True
        feats[..., -self.n_actions:] *= (~first).unsqueeze(-1).to(self.dtype)
        return tensordict.set(OBSERVATION_KEY, feats)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[OBSERVATION_KEY] = Bounded(0.0, 1.0, shape=(*observation_spec.shape, self.size),
                                                    dtype=self.dtype, device=observation_spec.device)
        return observation_spec


def check_no_filter(cfg: DictConfig) -> None:
    """Raise where ``filter=none`` meets a learner that needs a belief: only a learner class
    with ``reads_observations`` (``learner=drqn``) reads the raw observations."""
    node = cfg.get("learner")
    target = None if node is None else node.get("_target_")
    try:
        cls = get_object(target) if target else None
    except Exception:  # an unknown target is instantiate's error to report, later
        cls = None
    if not getattr(cls, "reads_observations", False):
        name = None if node is None else node.get("name")
        raise ValueError(f"filter=none: learner={name} reads a belief, and filter=none has none (only "
                         "the raw observations); use learner=drqn, or filter=factored|projected|exact")


def load_knowledge_K(path, shape) -> torch.Tensor:
    """The learned ``K`` of a ``knowledge.pt`` written by ``python -m dbelief.fit
    filter=projected``, of the given shape; a clear error for a missing, corrupt or foreign file."""
    from pathlib import Path

    path = Path(str(path)).expanduser()
    if not path.is_file():
        raise ValueError(f"filter.knowledge: no knowledge file at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which, not torch's internals
        raise ValueError(f"filter.knowledge: {path} is not a readable knowledge.pt ({type(e).__name__})") from None
    K = data.get("K") if isinstance(data, dict) else None
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != tuple(shape):
        raise ValueError(f"filter.knowledge: {path} holds no K of shape {tuple(shape)} for this domain")
    if not bool(torch.isfinite(K).all()) or bool((K < 0).any()):
        raise ValueError(f"filter.knowledge: {path} has negative or non-finite entries")
    return K.double()


def _filter_kwargs(node) -> dict:
    kw = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)
    kw.pop("name", None)
    return kw


def make_filter(cfg: DictConfig, domain, learn_transitions: bool = False, learn_knowledge: bool = False):
    """The factored-state filter of ``cfg.filter`` (``factored`` or ``projected``), built from
    its ``_target_`` with the domain's model (:func:`model_of`).

    The projected filter's ``K`` (``filter.knowledge``) is ``map`` (the domain's own: on fetch
    the map's cells and areas), ``support`` (the support of the pairwise ``knowledge:``
    matrices, model §4), ``uniform`` (all ones) or the path of a ``knowledge.pt`` that
    ``python -m dbelief.fit filter=projected`` learned. On a fetch map the projected filter
    is the grid form of the same step (:class:`~dbelief.domains.fetch.projected.GridProjectedFilter`:
    faster, and it holds a ``K`` with walls anywhere); this is the one place that chooses it.
    ``learn_knowledge``: the projected filter holds ``K`` as trainable logits (the factored
    filter has no ``K``: it ignores the flag)."""
    name = filter_name(cfg)
    model = model_of(domain)
    node = cfg.get("filter")
    if node is None or name == "factored":
        kw = _filter_kwargs(node) if node is not None else {}
        target = kw.pop("_target_", "dbelief.core.factored.FactoredFilter.from_model")
        return build({"_target_": target, **kw}, "filter", model=model, learnable_transitions=learn_transitions)
    if name != "projected":
        raise ValueError(f"filter={name} has no factored state")
    if learn_transitions:
        raise ValueError("fit.learn.transitions: filter=projected has no factored transition "
                         "tensors to learn (its dynamics are the model's); use filter=factored")
    kw = _filter_kwargs(node)
    source = kw.pop("knowledge", "map")
    sweeps = kw.get("sweeps", 1)
    if isinstance(sweeps, bool) or not isinstance(sweeps, int) or sweeps < 0:
        raise ValueError(f"filter.sweeps must be an integer >= 0, got {sweeps!r}")
    fetch = _fetch_map_of(domain)
    if fetch is not None:
        if source == "support":
            K = knowledge_support(make_knowledge(cfg.get("knowledge"), model))
        elif source in ("map", "uniform"):
            K = source
        elif isinstance(source, str) and source.endswith(".pt"):
            K = load_knowledge_K(source, fetch.sizes)
        else:
            raise ValueError(f"filter.knowledge must be map, support, uniform or a knowledge.pt, got {source!r}")
        return GridProjectedFilter.from_map(fetch, knowledge=K, sweeps=sweeps,
                                            learnable_knowledge=learn_knowledge)
    if source == "map":
        K = None
    elif source == "uniform":
        K = "uniform"
    elif source == "support":
        P = make_knowledge(cfg.get("knowledge"), model).conditionals()
        ok = torch.ones(model.n_states, dtype=torch.bool)
        for (given, of), m in P.items():
            g, o = model.attributes.index(given), model.attributes.index(of)
            ok &= m[model.states[:, g], model.states[:, o]] > 0
        K = ok.double()
    elif isinstance(source, str) and source.endswith(".pt"):
        K = load_knowledge_K(source, (model.n_states,))
    else:
        raise ValueError(f"filter.knowledge must be map, support, uniform or a knowledge.pt, got {source!r}")
    kw.setdefault("_target_", "dbelief.core.projected.ProjectedFilter")
    return build(kw, "filter", model=model, knowledge=K,
                 **({"learnable_knowledge": True} if learn_knowledge else {}))


def _exact_transform(cfg: DictConfig, model: FactoredPOMDP, dtype, compile: bool):
    method = cfg.method
    if method.name != "normal":
        raise ValueError(
            f"filter=exact takes only method=normal (got method={method.name}): a revision of its "
            "marginals cannot be put back into the joint over hidden states"
        )
    kw = _filter_kwargs(cfg.filter)
    kw.setdefault("_target_", "dbelief.core.exact.ExactFilter")
    exact = build(kw, "filter", model=model)
    try:
        return ExactBeliefTransform(exact, init=method.get("init", "uniform"), dtype=dtype,
                                    start=model.start_states(), compile=compile)
    except ValueError as e:
        raise ValueError(f"filter=exact: {e}") from None


def make_belief_transform(
    cfg: DictConfig,
    domain,
    learn_revision: bool = False,
    learn_knowledge: bool = False,
    learn_transitions: bool = False,
):
    """The filter of ``cfg.filter``, the knowledge and the method's revision for ``cfg.method``
    (model §3-6) on ``domain`` (a model, an env with ``.model`` or a fetch map): the revision
    acts on the marginals after the filter's step.

    ``filter=exact`` (model §3c) takes only ``method=normal``. A method with ``params: PATH``
    takes its revision values, knowledge and (if fitted, factored filter only) transitions
    from that file (written by ``python -m dbelief.fit``). The ``learn_*`` flags make those
    parts trainable (``dbelief.fit`` uses them).
    """
    method = cfg.method
    dtype = _DTYPES.get(cfg.get("dtype", "float32"))
    if dtype is None:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg.dtype!r}")
    if filter_name(cfg) == NO_FILTER:
        raise ValueError("filter=none has no belief to compute; use filter=factored, projected or exact")
    compile = bool(cfg.get("compile", False))
    start = OmegaConf.to_container(cfg.env, resolve=True).get("start", "hall") if "env" in cfg else "hall"
    model = model_of(domain, start)
    if filter_name(cfg) == "exact":
        return _exact_transform(cfg, model, dtype, compile)
    # learner.train_belief: the RL loss trains the filter's K and the revision's β, r.
    train = bool(OmegaConf.select(cfg, "learner.train_belief", default=False))
    learn_revision = learn_revision or train
    extra = {"learnable": True} if learn_revision and _accepts(method.revision, "learnable") else {}
    revision = build(method.revision, "method.revision", **extra)
    ffilter = make_filter(cfg, domain, learn_transitions=learn_transitions, learn_knowledge=train)
    knowledge = make_knowledge(cfg.get("knowledge"), model)
    path = method.get("params")
    if path:
        sizes = dict(model.sizes)
        shape = None
        if isinstance(ffilter, FactoredFilter):
            shape = tuple((ffilter.T_support if learn_transitions else ffilter.T_stack).shape)
        data = load_params(path, sizes, shape)
        apply_revision_params(revision, data, path)
        try:
            knowledge = Knowledge(data["knowledge"], model.attributes)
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
    fast_reset: bool | None = None,
) -> TransformedEnv:
    """The transformed env: the domain's env (``cfg.env._target_``; the fetch task's
    :class:`~dbelief.domains.fetch.env.FetchEnv` by default, or any model's
    :class:`~dbelief.domains.model_env.ModelEnv`) + ``BeliefTransform`` from a composed config,
    as a :class:`~dbelief.rl.belief_env.BeliefEnv`. Each episode's return so far is
    ``"episode_reward"`` ``(B, 1)`` (TorchRL's ``RewardSum`` on the domain's env, so
    ``env.base_env`` is ``TransformedEnv(domain env, RewardSum())``, which offers the domain
    env's attributes; the domain env itself is ``env.base_env.base_env``); a transition's
    ``("next", "episode_reward")`` is the return including its step, and it restarts from 0
    where an env is reset.

    Args:
        cfg: a config composed from ``conf/config.yaml``.
        batch_size: number of envs: ``B``, ``[B]`` or ``torch.Size([B])``.
        seed: seed of the env's generator (default ``cfg.seed``).
        start: override of ``cfg.env.start`` (evaluation passes ``"hall"``), for an env that
            has that option.
        return_state: also write the true state under ``"state"``.
        device: default ``cfg.device``.
        fast_reset: a :class:`~dbelief.rl.belief_env.BeliefEnv` (auto-reset on the done envs'
            rows, the env's one fast path) or TorchRL's plain ``TransformedEnv`` (the same
            rollouts); default ``cfg.fast_reset`` (true).
    """
    if fast_reset is None:
        fast_reset = bool(cfg.get("fast_reset", True))
    device = resolve_device(device or cfg.get("device", "cpu"))
    kw = OmegaConf.to_container(cfg.env, resolve=True)
    target = kw.pop("_target_", "dbelief.domains.fetch.env.FetchEnv")
    if start is not None and "start" in kw:
        # Evaluation starts from the task's evaluation start (fetch: the hall); an env whose
        # config has no start option (ModelEnv) starts from its model's start distribution.
        kw["start"] = start
    base = build({"_target_": target, **kw}, "env", batch_size=batch_size, device=device,
                 return_state=return_state, seed=cfg.seed if seed is None else seed)
    if filter_name(cfg) == NO_FILTER:
        check_no_filter(cfg)
        dtype = _DTYPES.get(cfg.get("dtype", "float32"), torch.float32)
        transform = ObservationTransform.from_env(base, dtype)
        demo = cfg.learner
        if (demo.get("demo_episodes") or 0) > 0 and (demo.get("demo_rule") in ("qmdp", "mls")
                                                     or demo.get("demo_tie_break") == "information"):
            # A demonstrator that plans on a belief (or weighs the information of a reading)
            # gets one of its own: the factored filter under the run's method (belief_<attribute>
            # keys, which the learner never reads).
            cfg_demo = cfg.copy()
            with open_dict(cfg_demo):
                cfg_demo.filter = OmegaConf.create({"name": "factored"})
            transform = Compose(transform, make_belief_transform(cfg_demo, base).to(device))
    else:
        transform = make_belief_transform(cfg, base).to(device)
    # TorchRL's RewardSum counts each episode's return, ("next", "episode_reward") (B, 1),
    # on the domain's env, below the belief: the env's transform stays the belief transform
    # alone (BeliefEnv's row path needs exactly one), and the row path's reset writes 0 into
    # the reset rows of an entry the reset rows lack, which is RewardSum's own reset. Not
    # unwrapped into one Compose, for the same reason. The domain env's attributes (map,
    # model, max_steps, reset_envs, state, ...) are read through it as TorchRL forwards them.
    base = TransformedEnv(base, RewardSum(), auto_unwrap=False)
    cls = BeliefEnv if fast_reset else TransformedEnv
    return cls(base, transform, auto_unwrap=False)


def make_learner(cfg: DictConfig, env: TransformedEnv, total_episodes: int):
    """Instantiate ``cfg.learner`` for ``env`` (a :func:`make_env` env).

    Every learner gets the belief ``sizes``, ``n_actions``, ``total_episodes``, ``seed`` and
    ``device``; and where its constructor takes them: ``model``, the base env's
    :class:`~dbelief.core.model.FactoredPOMDP` (``env.base_env.model``); ``horizon``, the
    env's ``max_steps`` (unless the learner config sets it); ``joint_key``, the key of the
    filter's joint belief where it carries one (``filter=exact``: ``belief_cell``), else
    ``None``; ``observation_key`` and ``observation_size`` with ``filter=none``
    (:class:`ObservationTransform`'s). Then the learner's
    :meth:`~dbelief.rl.learners.base.Learner.env_transforms` are appended to ``env``
    (:func:`add_env_transforms`).
    """
    node = cfg.learner
    kw = OmegaConf.to_container(node, resolve=True)
    # Keys the loop reads, not constructor arguments: the name, and the learner's default
    # training budget (conf/config.yaml takes train.episodes from it).
    kw.pop("name", None)
    kw.pop("train_episodes", None)
    sizes = env.transform.filter.sizes() if hasattr(env.transform, "filter") else None
    base = getattr(env, "base_env", env)
    extra = {}
    if _accepts(node, "model"):
        model = getattr(base, "model", None)
        if not isinstance(model, FactoredPOMDP):
            raise ValueError(f"learner: {type(base).__name__} has no .model (a FactoredPOMDP) "
                             "for the learner to read")
        extra["model"] = model
    if _accepts(node, "horizon") and kw.get("horizon") is None:
        max_steps = getattr(base, "max_steps", None)
        if max_steps is None:
            raise ValueError(f"learner.horizon: {type(base).__name__} has no max_steps; set "
                             "learner.horizon")
        kw["horizon"] = int(max_steps)
    if _accepts(node, "joint_key"):
        extra["joint_key"] = getattr(env.transform, "state_key", None)
    if kw.get("train_belief"):
        if not _accepts(node, "belief"):
            raise ValueError(f"learner.train_belief: learner={cfg.learner.get('name')} cannot train the belief")
        extra["belief"] = belief_transform(env)
    raw = observation_transform(env)
    if raw is not None and _accepts(node, "observation_size"):
        extra.update(observation_key=OBSERVATION_KEY, observation_size=raw.size)
        sizes = None  # a demonstrator's belief (filter=none) is not the learner's input
    learner = build(
        kw, "learner", sizes=sizes, n_actions=int(env.action_spec.space.n),
        total_episodes=total_episodes, seed=int(cfg.seed), device=env.device, **extra,
    )
    add_env_transforms(env, learner)
    return learner


def observation_transform(env) -> ObservationTransform | None:
    """The env's :class:`ObservationTransform` (``filter=none``), alone or first in a
    ``Compose``; ``None`` for a filter's env."""
    t = getattr(env, "transform", None)
    if isinstance(t, Compose):
        t = t[0] if len(t) else None
    return t if isinstance(t, ObservationTransform) else None


def belief_transform(env) -> BeliefTransform | None:
    """The env's :class:`~dbelief.rl.transforms.BeliefTransform` (alone, or in the ``Compose``
    that a learner's own transforms extend); ``None`` where it has none."""
    t = getattr(env, "transform", None)
    parts = list(t) if isinstance(t, Compose) else [t]
    return next((p for p in parts if isinstance(p, BeliefTransform)), None)


def add_env_transforms(env: TransformedEnv, learner) -> TransformedEnv:
    """Append the transforms that ``learner`` needs on its envs (its ``env_transforms()``: for
    a recurrent learner ``InitTracker`` and its hidden state's primer) to ``env`` and return
    it: the training env gets them from :func:`make_learner`, another env of the same run
    (the evaluation's) from here."""
    extra = getattr(learner, "env_transforms", None)
    for t in (extra() if extra is not None else []):
        env.append_transform(t)
    return env
