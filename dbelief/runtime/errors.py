"""How every command reports a user's mistake: one line (and a hint, where there is one) on
stderr and exit status 1, instead of Hydra's "Error executing job" and a traceback.

A user's mistake is what dbelief's validation raises (a ``ValueError`` raised in dbelief's own
code: ``CheckpointError``, ``ParamsError``, ``ModelError``, an untrusted ``_target_``, ...)
and what Hydra refuses before the job starts (a misspelt config key, an unknown option, an
override that does not parse, a missing config file). Any other exception is a bug, and keeps
its traceback; so does every exception with ``HYDRA_FULL_ERROR=1``.
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import sys
from collections.abc import Callable
from contextlib import contextmanager

__all__ = ["run_command", "job", "user_error_message", "UsageError", "ArgumentParser"]


class UsageError(ValueError):
    """A command line that a command refuses (its message says what to type instead)."""


def _hydra_errors() -> tuple[type, ...]:
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException
    from omegaconf.errors import OmegaConfBaseException

    return ConfigCompositionException, MissingConfigException, OverrideParseException, OmegaConfBaseException


def _raised_in_dbelief(exc: BaseException) -> bool:
    """Whether the innermost frame of ``exc``'s traceback is dbelief's code (a builtin such as
    ``int('abc')`` has no frame of its own, so its caller's counts). An exception that lost its
    traceback (pickled back from a launcher's worker) counts as dbelief's."""
    tb, last = exc.__traceback__, None
    while tb is not None:
        last, tb = tb, tb.tb_next
    if last is None:
        return True
    name = last.tb_frame.f_globals.get("__name__", "")
    return name == "dbelief" or name.startswith("dbelief.")


def _lines(text: str) -> list[str]:
    """Hydra's and OmegaConf's messages without their blank lines and bookkeeping lines."""
    out = []
    for line in str(text).splitlines():
        s = line.strip()
        if not s or s.startswith(("full_key:", "object_type=", "reference_type=", "provider=",
                                  "Config search path", "Set the environment variable HYDRA_FULL_ERROR")):
            continue
        out.append(s)
    return out


def _missing_key(exc) -> str | None:
    """``KEY is not a config key (did you mean ...?)`` for an override of a key that does not
    exist (Hydra's "Could not override"), else ``None``."""
    from omegaconf.errors import ConfigKeyError

    cause = exc.__cause__ if exc.__cause__ is not None else exc
    if not isinstance(cause, (ConfigKeyError, AttributeError)) or not getattr(cause, "full_key", None):
        return None
    key = str(cause.full_key)
    parent = getattr(cause, "parent_node", None)
    known = []
    try:
        known = [str(k) for k in parent.keys()] if parent is not None else []
    except Exception:  # a parent that is not a mapping: no suggestions
        known = []
    last = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(last, known, n=3)
    prefix = key.rsplit(".", 1)[0] + "." if "." in key else ""
    line = f"{key} is not a config key"
    if close:
        line += f" (did you mean {' or '.join(prefix + c for c in close)}?)"
    return line


def user_error_message(exc: BaseException) -> str | None:
    """The message for a user's mistake (one line, then its hint lines), or ``None`` for a bug."""
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    if isinstance(exc, MissingConfigException):
        missing = exc.missing_cfg_file or ""
        group, _, option = missing.rpartition("/")
        if group and exc.options:
            return (f"{group}={option}: no such option; the options of {group} are "
                    f"{', '.join(sorted(exc.options))}")
        return " ".join(_lines(str(exc))[:1]) or str(exc)
    if isinstance(exc, ConfigCompositionException):
        lines = _lines(str(exc))
        hints = [f"hint: {line[0].lower()}{line[1:]}" for line in lines if line.startswith("To append")]
        missing = _missing_key(exc)
        if missing is not None:
            return "\n".join([missing, *hints])
        cause = [] if exc.__cause__ is None else _lines(str(exc.__cause__))
        first = lines[0] if lines else type(exc).__name__
        rest = [line for line in lines[1:] + cause if not line.startswith("To append")]
        sep = " " if first.endswith((".", ":")) else ": "
        return "\n".join([first + (sep + rest[0] if rest else ""), *hints])
    if isinstance(exc, OverrideParseException):
        lines = [line for line in _lines(exc.message) if not line.startswith("See https")]
        return (f"the override {exc.override!r} does not parse ({'; '.join(lines)})\n"
                "hint: key=value, +key=value (a new key), ~key (remove it), group=option; "
                "quote lists and strings with spaces: \"key=[a,b]\"")
    if isinstance(exc, _hydra_errors()):
        lines = _lines(str(exc))
        return lines[0] if lines else str(exc)
    if isinstance(exc, ValueError) and _raised_in_dbelief(exc):
        # "env: env.map ..." (a builder's prefix on a message that names its key) reads once.
        return re.sub(r"^([\w.]+): \1\.", r"\1.", str(exc))
    return None


class _Refused(BaseException):
    """A user's mistake inside a job, carried past Hydra's job runner (which catches every
    ``Exception`` and writes "Error executing job ..." before raising it again) to
    :func:`run_command`."""

    def __init__(self, exc: BaseException):
        super().__init__(str(exc))
        self.exc = exc


def job(func: Callable) -> Callable:
    """Decorate a ``@hydra.main`` task function: a user's mistake that it raises removes the
    job's Hydra dir where that holds only Hydra's files and the log
    (:func:`~dbelief.runtime.rundir.remove_if_stray`), and reaches :func:`run_command` as it
    is, without Hydra's "Error executing job" line; in a multirun Hydra's line stays (it
    names the job's overrides). Use it under ``@hydra.main``."""
    import functools

    @functools.wraps(func)
    def wrapper(cfg):
        try:
            return func(cfg)
        except Exception as e:
            if user_error_message(e) is not None:
                # A refused job leaves nothing: its Hydra dir, if it holds only Hydra's files
                # and the log, goes.
                from dbelief.runtime.rundir import hydra_dir, remove_if_stray

                remove_if_stray(hydra_dir(), logged=True)
            if os.environ.get(_FULL_BY_USER) == "1" or user_error_message(e) is None or _multirun():
                raise
            raise _Refused(e) from None

    return wrapper


def _multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


# Set while a command runs: whether the user asked for Hydra's full errors (run_command sets
# HYDRA_FULL_ERROR itself, so that Hydra lets exceptions out).
_FULL_BY_USER = "DBELIEF_USER_HYDRA_FULL_ERROR"


@contextmanager
def _hydra_raises():
    """Let exceptions out of ``@hydra.main`` as they are (Hydra prints and exits otherwise)."""
    old = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = old


def run_command(func: Callable, prog: str, argv: list[str] | None = None):
    """Run a command's entry point: ``func()`` (a ``@hydra.main`` function, which reads
    ``sys.argv``) where ``argv`` is None, else ``func(argv)``. The ``trust=[...]`` arguments
    are taken out of ``sys.argv`` (or ``argv``) first (:func:`dbelief.runtime.trust.take_trust`).
    A user's mistake (:func:`user_error_message`) prints ``<prog>: error: <message>`` on stderr
    and exits with status 1. Other exceptions (bugs), and every exception where
    ``HYDRA_FULL_ERROR=1``, propagate with their traceback."""
    from dbelief.runtime.trust import take_trust

    full = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ[_FULL_BY_USER] = "1" if full else "0"
    try:
        with _hydra_raises():
            if argv is None:
                sys.argv[1:] = take_trust(sys.argv[1:])
                return func()
            return func(take_trust(argv))
    except _Refused as r:
        e = r.exc
        message = user_error_message(e)
        first, *hints = message.splitlines() or [""]
        print(f"{prog}: error: {first}", *hints, sep="\n", file=sys.stderr)
        raise SystemExit(1) from None
    except Exception as e:
        message = None if full else user_error_message(e)
        if message is None:
            raise
        first, *hints = message.splitlines() or [""]
        print(f"{prog}: error: {first}", *hints, sep="\n", file=sys.stderr)
        raise SystemExit(1) from None


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are :class:`UsageError` (one line and
    exit status 1 under :func:`run_command`, like every other user's mistake) instead of
    argparse's usage text and exit status 2."""

    def error(self, message: str):
        raise UsageError(f"{message}\nhint: {' '.join(self.format_usage().split())}")
