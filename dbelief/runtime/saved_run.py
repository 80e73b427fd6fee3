"""A saved run (a run dir of ``python -m dbelief.train``) opened again: its config and the
learner of its checkpoint, for ``python -m dbelief.evaluate`` and ``python -m dbelief.render``;
and the config that resumes it (``train.resume=RUN_DIR``: the run's own, with the command line's
overrides on top where they may change).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dbelief.rl.builders import make_learner
from dbelief.runtime.budget import Budget
from dbelief.runtime.checkpoint import CheckpointError, config_differences, load_checkpoint
from dbelief.runtime.rundir import CHECKPOINT
from dbelief.runtime.trust import check_saved_config

__all__ = ["SavedRun", "RESUMABLE_KEYS", "saved_config", "resumed_config"]


class SavedRun:
    """The run in ``path``: :attr:`cfg` (its ``config.yaml``, with ``overrides`` applied) and
    :attr:`checkpoint` (its ``checkpoint.pt``, loaded).

    Args:
        path: the run dir (or its ``checkpoint.pt``).
        overrides: dotted ``key=value`` strings, each key one the run's config has; or
            ``+key=value``, a key it lacks (an option added after the run was made).

    Raises:
        CheckpointError: no ``config.yaml`` or no readable checkpoint in ``path``.
        UntrustedTarget: its config names a callable that is not dbelief's own
            (:mod:`dbelief.runtime.trust`), checked before anything is loaded or built.
        ValueError: an override that is not ``key=value`` or names an unknown key.
    """

    def __init__(self, path, overrides: Sequence[str] = ()):
        path = Path(path).expanduser()
        self.path = path.parent if path.suffix == ".pt" else path
        config = self.path / "config.yaml"
        if not config.is_file():
            raise CheckpointError(f"{self.path} is not a run dir of dbelief.train: no config.yaml")
        cfg = OmegaConf.load(config)
        check_saved_config(OmegaConf.to_container(cfg, resolve=False), config)
        bad = [o for o in overrides if "=" not in o or o.startswith(("++", "=", "+="))]
        if bad:
            raise ValueError(f"overrides must be key=value (or +key=value), got {bad}")
        missing = object()
        for o in overrides:
            key = o.split("=", 1)[0]
            # Hydra's convention: `+key=value` adds a key the run's config lacks (an option
            # newer than the run, such as learner.self_loop_backup), `key=value` changes one it has.
            if key.startswith("+"):
                if OmegaConf.select(cfg, key[1:], default=missing) is not missing:
                    raise ValueError(f"override {o!r}: the run's config has {key[1:]!r} already; "
                                     f"write {o[1:]!r}")
            elif OmegaConf.select(cfg, key, default=missing) is missing:
                raise ValueError(f"override {o!r}: the run's config has no key {key!r} "
                                 f"(+{o} adds one)")
        self.cfg: DictConfig = OmegaConf.merge(
            cfg, OmegaConf.from_dotlist([o.removeprefix("+") for o in overrides]))
        self.overrides = list(overrides)
        self.checkpoint = load_checkpoint(self.path / CHECKPOINT)

    def learner(self, env):
        """The run's learner for ``env`` (any env of the run's map and belief keys), restored
        from the checkpoint: trained Q-table or networks, counters and generators; with
        ``train.select``, acting with the policy the validations kept (the one a finished
        run's ``eval.json`` evaluated; the best so far in an unfinished run), unless the
        overrides set ``train.select.every=null`` (then the last policy).

        Raises:
            CheckpointError: where the checkpoint holds another learner or does not load.
        """
        learner = make_learner(self.cfg, env, Budget.from_cfg(self.cfg).episodes)
        saved = self.checkpoint.get("learner_class")
        built = f"{type(learner).__module__}.{type(learner).__qualname__}"
        if saved != built:
            raise CheckpointError(f"{self.path / CHECKPOINT} holds a {saved} learner; the config builds {built}")
        try:
            learner.load_state_dict(self.checkpoint["learner"])
            kept = (self.checkpoint.get("select") or {}).get("best_policy")
            # train.select: the run's eval.json is the kept policy's; the override
            # train.select.every=null reads the last one instead.
            if kept is not None and (self.cfg.train.get("select") or {}).get("every") is not None:
                learner.load_policy_state(kept)
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise CheckpointError(f"{self.path / CHECKPOINT} does not fit the run's learner "
                                  f"({type(e).__name__}: {e})") from None
        return learner


#: Config keys that may change when a run is resumed: they steer where output goes, how often it
#: is written and how the final evaluation is run, never what the training computes. (Not
#: ``train.episodes``: the learners lay their ε and α schedules out over it.)
RESUMABLE_KEYS = (
    "output_dir", "num_threads", "eval", "train.resume", "train.episodes_per_session",
    "train.progress", "train.log_interval", "train.checkpoint_interval", "logger",
    "checkpoint.replay",
)

# Where the run is, not what it is: always the resuming command's (a run dir may have been moved).
_LOCATION_KEYS = ("output_dir", "train.resume")

# Why a key that a resuming command may not change is refused, where the diff alone does not say.
_WHY_FIXED = {
    "train.episodes": "the learner's ε and α schedules are laid out over train.episodes, so a "
                      "longer run is a new run",
}


def saved_config(path) -> dict:
    """The resolved config of the run in ``path`` (a run dir holding a checkpoint): its
    ``config.yaml``, else (a run killed before it wrote one) its checkpoint's."""
    path = Path(path)
    if (path / "config.yaml").is_file():
        data = OmegaConf.to_container(OmegaConf.load(path / "config.yaml"), resolve=False)
    else:
        data = load_checkpoint(path / CHECKPOINT).get("config")
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: its config.yaml (or checkpoint) holds no config")
    return data


def _allowed(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in RESUMABLE_KEYS)


def _select(node, key: str, missing):
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return missing
        node = node[part]
    return node


def _assign(node: dict, key: str, value, missing) -> None:
    *parents, last = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    if value is missing:
        node.pop(last, None)
    else:
        node[last] = copy.deepcopy(value)


def _leaves(node, prefix: str = "") -> list[str]:
    if not isinstance(node, dict) or not node:
        return [prefix] if prefix else []
    return [leaf for k, v in node.items() for leaf in _leaves(v, f"{prefix}.{k}" if prefix else str(k))]


def _option_file(conf_dir: Path, group: str, option) -> Path | None:
    path = conf_dir / group / f"{option}.yaml"
    return path if path.is_file() else None


def _package(path: Path, group: str) -> str:
    """The package an option file writes into: its ``# @package`` header, else its group's
    path (Hydra's default); ``""`` for ``_global_``."""
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("# @package"):
            pkg = line.removeprefix("# @package").strip()
            return "" if pkg == "_global_" else pkg.removeprefix("_global_.")
        if line and not line.startswith("#"):
            break
    return group.replace("/", ".")


def _group_touches(conf_dir: Path, group: str, option, package: str | None):
    """What choosing ``option`` of ``group`` sets: ``("option", package, file)`` for a group
    with a package of its own (``learner=dqn``: the learner node is that option's), and
    ``("keys", [dotted leaves])`` for a ``_global_`` option (``+alpha=constant``: the keys it
    writes), following its defaults list's group choices."""
    path = _option_file(conf_dir, group, option)
    if path is None:
        return []
    pkg = package if package is not None else _package(path, group)
    content = OmegaConf.to_container(OmegaConf.load(path), resolve=False) or {}
    out = []
    for entry in content.pop("defaults", None) or []:
        if isinstance(entry, dict):
            for name, choice in entry.items():
                name = name.removeprefix("override").strip()
                sub = name[1:] if name.startswith("/") else f"{group}/{name}"
                out += _group_touches(conf_dir, sub, choice, None)
    content.pop("hydra", None)
    if pkg:
        out.append(("option", pkg, {k: v for k, v in content.items()}))
    else:
        out.append(("keys", _leaves(content)))
    return out


def resumed_config(cfg: DictConfig, path, overrides: Sequence[str], conf_dir: Path) -> DictConfig:
    """The config that resumes the run in ``path``: the run's own saved config
    (:func:`saved_config`), with the command line's ``overrides`` (Hydra's, as typed) applied on
    top where they may change (:data:`RESUMABLE_KEYS`: ``train.episodes_per_session``,
    ``eval.*``, ...). An override elsewhere must agree with the run's config: ``learner=dqn``
    on a DQN run is satisfied (the option is the one the run has, with the run's own values of
    its keys), ``learner.lr=0.1`` on a run with another ``lr`` is refused. Keys that the
    command line does not name keep the run's values, whatever the defaults are now.

    Args:
        cfg: the config that Hydra composed for the resuming command.
        path: the run dir (holding a checkpoint).
        overrides: the command's overrides (``HydraConfig.get().overrides.task``).
        conf_dir: the config folder the groups are read from.

    Raises:
        CheckpointError: listing each override that would change what the run trains, with
            the run's value and the new one.
        UntrustedTarget: the saved config names a callable that is not dbelief's own
            (:mod:`dbelief.runtime.trust`).
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    saved = saved_config(path)
    current = OmegaConf.to_container(cfg, resolve=True)
    check_saved_config(saved, Path(path) / "config.yaml", typed=current)
    merged = copy.deepcopy(saved)
    missing = object()
    diff: list[str] = []

    def leaf(key: str) -> None:
        new = _select(current, key, missing)
        if _allowed(key):
            _assign(merged, key, new, missing)
            return
        old = _select(saved, key, missing)
        parent, _, last = key.rpartition(".")
        lines = config_differences({} if old is missing else {last: old},
                                   {} if new is missing else {last: new}, prefix=parent)
        why = _WHY_FIXED.get(key)
        diff.extend(f"{line} ({why})" if why else line for line in lines)

    for o in OverridesParser.create().parse_overrides(list(overrides)):
        key = o.key_or_group
        if key == "hydra" or key.startswith(("hydra.", "hydra/")):
            continue
        if not (conf_dir / key).is_dir():
            leaf(key)
            continue
        for touch in _group_touches(conf_dir, key, o.value(), o.package):
            if touch[0] == "keys":
                for k in touch[1]:
                    leaf(k)
                continue
            _, pkg, content = touch
            old, new = _select(saved, pkg, {}), _select(current, pkg, {})
            # The option is named by its _target_ and name (fetch's env has neither).
            same = all((content.get(k) if isinstance(content, dict) else None)
                       == (old.get(k) if isinstance(old, dict) else None) for k in ("_target_", "name"))
            if not same:
                diff.extend(config_differences(old, new, prefix=pkg))
    for key in _LOCATION_KEYS:
        _assign(merged, key, _select(current, key, None), missing)
    if diff:
        raise CheckpointError(
            f"{path} cannot be resumed with these overrides: a resumed run takes its own config "
            "(config.yaml), and these change what it trains:\n  " + "\n  ".join(diff)
            + "\nresume with train.resume=RUN_DIR alone (plus any of "
            + ", ".join(k for k in RESUMABLE_KEYS if k != "train.resume")
            + "), or start a new run"
        )
    return OmegaConf.create(merged)
