"""Which callables a saved run's config may name: ``python -m dbelief.evaluate RUN_DIR``,
``render.run=RUN_DIR`` and ``train.resume=RUN_DIR`` build parts from the run's ``config.yaml``,
whose ``_target_``s (and ``env.model``, a dotted path that the model env calls) could name any
importable callable -- ``numpy.savetxt`` with ``_args_`` writes a file. A shared run dir is
data, so before anything in it is instantiated every such path is checked here:

- dbelief's own parts: a class defined in ``dbelief.core``, ``dbelief.domains`` or
  ``dbelief.rl`` (or its classmethod, such as ``FactoredFilter.from_model``);
  not a plain function (``dbelief.rl.params.save_params`` writes files), nothing of
  ``dbelief.runtime`` or ``dbelief.cli``;
- the shipped example model ``examples.corridor_model.corridor`` (conf/env/model.yaml's
  default), and only where ``examples`` resolves to the ``examples/`` folder of dbelief's own
  checkout (found without running any of it);
- anything under a module that the user names on the command line: ``trust=[mypkg,examples]``
  (or ``trust=mypkg``), read by every command before Hydra or argparse sees its arguments, and
  no config key.

Anything else is refused, before anything is built, with one line naming the key, the target
and the ``trust=`` that allows it.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import inspect
import sys
from collections.abc import Iterable
from pathlib import Path

__all__ = ["UntrustedTarget", "check_saved_config", "take_trust", "trusted_modules",
           "OWN_PACKAGES", "SHIPPED_EXAMPLES"]

#: dbelief's packages whose classes a config may name.
OWN_PACKAGES = ("dbelief.core", "dbelief.domains", "dbelief.rl")
#: Callables of dbelief's ``examples/`` folder that a saved config may name untrusted.
SHIPPED_EXAMPLES = ("examples.corridor_model.corridor",)
#: Config keys (besides every ``_target_``) that hold the dotted path of a callable.
CALLABLE_KEYS = ("env.model",)

_CHECKOUT = Path(__file__).resolve().parents[2]
_user_trust: tuple[str, ...] = ()


class UntrustedTarget(ValueError):
    """A saved config names a callable outside dbelief's own parts and the trusted modules."""


def trusted_modules() -> tuple[str, ...]:
    """The modules the command line trusts (``trust=[...]``)."""
    return _user_trust


def take_trust(argv: Iterable[str]) -> list[str]:
    """``argv`` without its ``trust=...`` arguments (also ``+trust=``), whose modules become
    :func:`trusted_modules` (replacing any earlier ones)."""
    global _user_trust
    rest, names = [], []
    for arg in argv:
        key, eq, value = str(arg).partition("=")
        if eq and key.lstrip("+") == "trust":
            names += [n.strip().strip("'\"") for n in value.strip().strip("[]").split(",") if n.strip()]
        else:
            rest.append(arg)
    _user_trust = tuple(names)
    return rest


def _under(path: str, module: str) -> bool:
    return path == module or path.startswith(module + ".")


def _own_class(path: str) -> bool:
    """Whether ``path`` names a class of :data:`OWN_PACKAGES` or a class's constructor method.
    Importing dbelief's own modules runs only dbelief's code."""
    if not any(_under(path, p) for p in OWN_PACKAGES):
        return False
    parts = path.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for name in parts[i:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        # A class defined in dbelief (not one that a dbelief module merely imports, such as
        # subprocess.Popen), or such a class's classmethod.
        cls = obj if inspect.isclass(obj) else getattr(obj, "__self__", None) if inspect.ismethod(obj) else None
        return inspect.isclass(cls) and any(_under(cls.__module__, p) for p in OWN_PACKAGES)
    return False


def _shipped_example(path: str) -> bool:
    """Whether ``path`` is a :data:`SHIPPED_EXAMPLES` callable that Python would import from
    dbelief's own ``examples/`` folder (looked up with the path finder, which runs nothing)."""
    if path not in SHIPPED_EXAMPLES:
        return False
    module = path.split(".")[1]
    spec = importlib.machinery.PathFinder.find_spec("examples", sys.path)
    if spec is None or spec.submodule_search_locations is None:
        return False
    for location in spec.submodule_search_locations:
        if (Path(location) / f"{module}.py").is_file() or (Path(location) / module).is_dir():
            return Path(location).resolve() == _CHECKOUT / "examples"
    return False


def allowed(path: str, trusted: Iterable[str] = ()) -> bool:
    """Whether a saved config may name the callable ``path``."""
    return (any(_under(path, m) for m in trusted) or _shipped_example(path) or _own_class(path))


def _callables(node, prefix: str = ""):
    """``(key, dotted path)`` of every ``_target_`` and :data:`CALLABLE_KEYS` string in a plain
    config (dicts and lists)."""
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if (k == "_target_" or key in CALLABLE_KEYS) and isinstance(v, str):
                yield key, v
            else:
                yield from _callables(v, key)
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            yield from _callables(v, f"{prefix}[{i}]")


def check_saved_config(config: dict, source, trusted: Iterable[str] | None = None,
                       typed: dict | None = None) -> None:
    """Refuse a saved config (a plain dict, read from ``source``) that names a callable that
    :func:`allowed` does not allow, before anything is instantiated. ``typed``: the config that
    the command line composed (a resuming command's); a callable that it names at the same key
    is the user's own choice, and allowed.

    Raises:
        UntrustedTarget: naming the key, the target and the ``trust=`` that would allow it.
    """
    trusted = tuple(trusted_modules() if trusted is None else trusted)
    chosen = set(_callables(typed)) if typed is not None else set()
    for key, path in _callables(config):
        if (key, path) not in chosen and not allowed(path, trusted):
            top = path.split(".")[0]
            raise UntrustedTarget(
                f"{source}: {key}={path!r} is not one of dbelief's own parts, and a saved run's "
                f"config is built only from those; if you trust this run dir, add trust=[{top}] "
                f"to the command line"
            )
