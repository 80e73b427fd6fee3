"""Where the Hydra config lives, installed or not.

The config stays at the repository's top level (``conf/``) and ships inside the wheel as the
package ``dbelief.conf`` (pyproject's ``package-dir`` maps one onto the other), so an installed
run and a run from a checkout read the same files.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

__all__ = ["CONF_DIR", "find_conf_dir", "help_if_asked", "refuse_removed_options", "REMOVED_OPTIONS"]

#: Command-line options that are gone, with what replaces them: refused with that line for one
#: release (0.2), and listed nowhere (not in ``--help``, not as a config file).
REMOVED_OPTIONS = {
    "method=exact": "method=exact is gone: the exact joint filter is the filter group's now, "
                    "use filter=exact method=normal",
}


def refuse_removed_options(argv) -> None:
    """Exit with status 1 and the one line of :data:`REMOVED_OPTIONS` where ``argv`` (the
    command's overrides) names a removed option; do nothing otherwise."""
    for arg in argv:
        message = REMOVED_OPTIONS.get(str(arg).strip())
        if message is not None:
            import sys

            print(f"error: {message}", file=sys.stderr)
            raise SystemExit(1)


def find_conf_dir() -> Path:
    """The config folder: ``conf/`` of the checkout this code runs from, else ``dbelief.conf``.

    A checkout (an editable install, or the repository root on ``sys.path``) is looked at first:
    with the repository root merely on ``sys.path`` ``dbelief.conf`` does not import at all, and
    when several checkouts share one interpreter an editable install of another one would map
    ``dbelief.conf`` to *its* ``conf/``, not to the one beside the code that runs. Otherwise
    (an installed wheel) it is read with :mod:`importlib.resources`.

    Raises:
        FileNotFoundError: if neither exists, or the package sits in an archive (Hydra needs a
            folder on disk).
    """
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").is_file() and (checkout / "conf" / "config.yaml").is_file():
        return checkout / "conf"
    try:
        packaged = importlib.resources.files("dbelief.conf")
    except ModuleNotFoundError:
        packaged = None
    if not isinstance(packaged, Path) or not (packaged / "config.yaml").is_file():
        raise FileNotFoundError(
            f"dbelief's Hydra config not found: no conf/ in a checkout at {checkout} and no "
            f"package dbelief.conf on disk (got {packaged!r}); reinstall dbelief"
        )
    return packaged


#: The Hydra config folder, an absolute path (as Hydra's ``config_path`` wants it).
CONF_DIR = find_conf_dir()


def _register_help() -> None:
    from dbelief.runtime.confhelp import register

    register(CONF_DIR)


_register_help()  # for the --help template of conf/hydra/help/dbelief.yaml

#: The OmegaConf resolver behind the run dir names of conf/config.yaml (``${dbelief_run_tag:}``).
RUN_TAG_RESOLVER = "dbelief_run_tag"


def run_tag(learner) -> str:
    """The part of a run dir's name that tells a tabular run's learner apart where it differs
    from ``conf/learner/tabular.yaml``: ``_<key>`` (``_true_state``), ``_q<q_init>``
    (``_q100``) and the α schedule (``_alpha-constant``, ``_alpha-decay40`` for
    ``alpha_decay_count``, else ``_alpha<α>x<decay>per<every>``); ``""`` for the defaults and
    for other learners."""
    if learner is None or learner.get("name") != "tabular":
        return ""
    from omegaconf import OmegaConf

    default = OmegaConf.load(CONF_DIR / "learner" / "tabular.yaml")
    parts = []
    if learner.get("key", default.key) != default.key:
        parts.append(str(learner.get("key")))
    if learner.get("q_init") is not None:
        parts.append(f"q{learner.q_init:g}" if isinstance(learner.q_init, (int, float)) else f"q{learner.q_init}")
    schedule = [learner.get(k, default.get(k)) for k in ("alpha", "alpha_decay", "alpha_decay_every", "alpha_decay_count")]
    if schedule != [default.get(k) for k in ("alpha", "alpha_decay", "alpha_decay_every", "alpha_decay_count")]:
        alpha, decay, every, count = schedule
        if decay == 1.0:
            parts.append("alpha-constant" if alpha == default.alpha else f"alpha{alpha:g}-constant")
        elif count is not None:
            parts.append(f"alpha-decay{count}")
        else:
            parts.append(f"alpha{alpha:g}x{decay:g}per{every}")
    return "".join(f"_{p}" for p in parts)


def _register_run_tag() -> None:
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver(RUN_TAG_RESOLVER):
        OmegaConf.register_new_resolver(RUN_TAG_RESOLVER, lambda *, _root_: run_tag(_root_.get("learner")))


_register_run_tag()  # before Hydra composes: conf/config.yaml's run dir names call it


def help_if_asked(argv, config_name: str, command: str) -> None:
    """Where ``argv`` asks for Hydra's help (``--help``, ``-h``, ``--hydra-help``), print it
    from the config ``config_name`` for the command module ``command`` (``dbelief.cli.train``:
    Hydra names the job after it) and exit, having imported Hydra and nothing of torch (a
    command's own module imports torch and TorchRL, seconds before the help could print)."""
    from dbelief.runtime.confhelp import HELP_FLAGS

    if not any(a in HELP_FLAGS for a in argv):
        return
    import hydra

    def _help(cfg) -> None:  # never runs: Hydra prints the help and returns before the job
        raise AssertionError("help_if_asked ran a job")

    _help.__module__ = command  # Hydra names the job (hydra.job.name) after this module
    hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=config_name)(_help)()
    raise SystemExit(0)
