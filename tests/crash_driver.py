"""Forks ``python -m dbelief.train`` runs for ``test_crash.py`` and kills them with SIGKILL.

Run as ``python tests/crash_driver.py OVERRIDE ...``. It imports dbelief once (the imports take
seconds; a fork takes none), then reads one JSON trial per line from stdin, ``[delay_s,
kill_at_write]``: it forks a child that runs the training command's ``main()`` with the
overrides (exactly what ``python -m dbelief.train OVERRIDE ...`` runs) and SIGKILLs it
``delay_s`` seconds after it started training (when the run's ``train.log``, the path in
``$CRASH_RUN_LOG``, gains its next "run dir" line; ``null``: lets it finish), or, with ``kill_at_write = k``, the child kills
itself half-way through writing its ``k``-th checkpoint. One JSON line per trial comes back:
``{"killed": bool, "exit": int | null}``. The children's output goes to ``child.log`` in the
working directory.
"""

import io
import json
import os
import signal
import sys
import time

import torch

from dbelief.cli.train import main


def kill_during_save(k: int) -> None:
    """Make the ``k``-th ``torch.save`` write half its bytes, then SIGKILL this process."""
    save, calls = torch.save, [0]

    def half_then_die(obj, f, *args, **kwargs):
        calls[0] += 1
        if calls[0] < k:
            return save(obj, f, *args, **kwargs)
        buf = io.BytesIO()
        save(obj, buf, *args, **kwargs)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    torch.save = half_then_die


def child(overrides, kill_at_write) -> None:
    log = os.open("child.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    if kill_at_write:
        kill_during_save(kill_at_write)
    sys.argv = ["dbelief.train", *overrides]
    code = 0
    try:
        main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    except BaseException:
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def started(log: str) -> int:
    """How many times a run has logged that it starts training."""
    try:
        with open(log) as f:
            return f.read().count(" - run dir ")
    except FileNotFoundError:
        return 0


def trial(overrides, delay, kill_at_write) -> dict:
    log = os.environ["CRASH_RUN_LOG"]
    before = started(log)
    pid = os.fork()
    if pid == 0:
        child(overrides, kill_at_write)
    t_end = None
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if delay is not None and t_end is None and started(log) > before:
            t_end = time.monotonic() + delay
        if t_end is not None and time.monotonic() >= t_end:
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            break
        time.sleep(0.002)
    killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    return {"killed": killed, "exit": os.WEXITSTATUS(status) if os.WIFEXITED(status) else None}


if __name__ == "__main__":
    overrides = sys.argv[1:]
    for line in sys.stdin:
        delay, kill_at_write = json.loads(line)
        print(json.dumps(trial(overrides, delay, kill_at_write)), flush=True)
