"""Output files written atomically: to a temporary file beside the target, then renamed, so a
crash mid-write never leaves a half-written file in place (issue 7). They get the permissions
that ``open()`` would give them (``0o666`` less the umask), so colleagues can read a run dir on
a shared disk just as they read its ``metrics.csv``."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write", "write_json", "file_mode"]


def file_mode() -> int:
    """The mode a newly created file gets from ``open()``: ``0o666`` less the process umask.

    ``tempfile.mkstemp`` creates its file ``0o600`` whatever the umask, so the renamed file must
    be given this mode explicitly. The umask can only be read by setting it, so it is set back
    at once.
    """
    umask = os.umask(0o077)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data) -> None:
    """``data`` as indented JSON with a final newline, written atomically."""
    atomic_write(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))
