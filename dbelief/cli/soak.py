"""Soak run: ``python -m dbelief.soak [overrides ...]``.

Trains through the real loop (``dbelief.cli.train.train``: checkpoints, metrics, evaluation) for
``train.max_env_steps`` env steps (default 2,000,000) on ``train.num_envs`` envs (default
4,096), and samples the process's memory at every metrics row. It prints, and writes to
``soak.json`` in the run dir, the peak RSS at the first row ("start") and at the last training
row ("end") next to the growth of the tensors the learner holds (Q-table with its spare
capacity and key index, or networks and replay buffer) over the same span, so that a leak
shows as growth beyond it. Linux only (it reads ``/proc/self/status``).

``train.episodes`` is set far beyond what 2M steps complete, so ``train.max_env_steps`` ends
training; ε then stays near its start value, which keeps the agent exploring and the table
growing: the harshest case for memory. Any config override can be added, e.g.
``python -m dbelief.soak method=normal train.max_env_steps=500000``.

Reading the figures: the Q-table and key index grow by re-allocation (capacity doubling; the
key index is rebuilt at twice its size), and glibc's dynamic mmap threshold keeps some freed
blocks in the heap, so RSS can grow in steps beyond the learner's tensors while staying flat
between re-allocations. With ``MALLOC_MMAP_THRESHOLD_=65536`` in the environment the threshold
is fixed, and RSS minus the learner's tensors stays constant if nothing leaks.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from dbelief.cli.train import train
from dbelief.runtime.paths import CONF_DIR

CONF = CONF_DIR
DEFAULTS = [
    "train.num_envs=4096", "train.max_env_steps=2000000", "train.episodes=100000000",
    "train.log_interval=2000", "train.checkpoint_interval=10000", "train.progress=false",
]


def memory_mb() -> dict[str, float]:
    """Current (``VmRSS``) and peak (``VmHWM``) resident set size of this process, in MiB."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0]) / 1024  # kB
    return {"rss_mb": round(fields["VmRSS"], 1), "peak_rss_mb": round(fields["VmHWM"], 1)}


def held_bytes(obj, depth: int = 6) -> int:
    """Bytes of the tensor storages reachable from ``obj`` (a learner: its Q-table with its
    spare capacity and key index, or its networks, optimizer and replay buffer), each storage
    counted once."""
    seen: dict[int, int] = {}
    visited: set[int] = set()

    def visit(o, d):
        if isinstance(o, torch.Tensor):
            # Keyed by address within this one call, to count a storage that several tensors
            # view once; nothing is kept between calls, so no other object can stale it.
            storage = o.untyped_storage()
            seen[storage.data_ptr()] = storage.nbytes()
            return
        if d == 0 or id(o) in visited or isinstance(o, (str, bytes, int, float, bool, type(None))):
            return
        visited.add(id(o))
        if isinstance(o, torch.nn.Module):
            items = list(o.state_dict(keep_vars=True).values())
        elif isinstance(o, dict):
            items = list(o.values())
        elif isinstance(o, (list, tuple, set)):
            items = list(o)
        elif hasattr(o, "__dict__"):
            items = list(vars(o).values())
        else:
            return
        for item in items:
            visit(item, d - 1)

    visit(obj, depth)
    return sum(seen.values())


def soak(overrides: list[str]) -> dict:
    """Run the soak with ``overrides`` after :data:`DEFAULTS`; return the summary."""
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[*DEFAULTS, f"output_dir=outputs/soak/{stamp}",
                                           *overrides])
    samples = []

    def sample(row, learner):
        samples.append({"env_steps": row["env_steps"], "episodes": row["episodes"],
                        "learner_mb": round(held_bytes(learner) / 2**20, 1), **memory_mb()})
        print(json.dumps(samples[-1]), flush=True)

    t0 = time.perf_counter()
    record = train(cfg, on_log=sample)
    wall = time.perf_counter() - t0
    if len(samples) < 2:
        raise ValueError("the soak logged fewer than 2 metrics rows: lower train.log_interval")
    first, last = samples[0], samples[-1]
    summary = {
        "config": {k: cfg.train[k] for k in ("num_envs", "max_env_steps", "episodes")}
        | {"method": cfg.method.name, "learner": cfg.learner.name},
        "env_steps": last["env_steps"],
        "episodes": last["episodes"],
        "wall_time_s": round(wall, 1),
        "peak_rss_start_mb": first["peak_rss_mb"],
        "peak_rss_end_mb": last["peak_rss_mb"],
        "peak_rss_after_eval_mb": memory_mb()["peak_rss_mb"],
        "peak_rss_growth_mb": round(last["peak_rss_mb"] - first["peak_rss_mb"], 1),
        "rss_growth_mb": round(last["rss_mb"] - first["rss_mb"], 1),
        "learner_growth_mb": round(last["learner_mb"] - first["learner_mb"], 1),
        "learner_mb_end": last["learner_mb"],
        "eval_success_rate": None if record is None else record["success_rate"],
        "samples": samples,
    }
    out = Path(cfg.output_dir)
    (out / "soak.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> None:
    """``python -m dbelief.soak [overrides]``: prints the summary; a user's mistake is one line
    on stderr and exit status 1."""
    from dbelief.runtime.errors import run_command

    run_command(lambda: _main(argv), "dbelief.soak")


def _main(argv) -> None:
    summary = soak(list(sys.argv[1:] if argv is None else argv))
    print(json.dumps({k: v for k, v in summary.items() if k != "samples"}, indent=2))


if __name__ == "__main__":
    main()
