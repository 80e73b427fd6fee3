"""Throughput benchmark: ``python -m dbelief.bench`` (``bench.quick=true`` for a small subset).

Measures, in one run and side by side (warm-up, then the median of ``bench.repeats`` timed
repeats):

- ``make_env``: env + belief filter + revision steps/s through the TorchRL env and transform;
- ``bare``: the same filter and revision modules on plain tensors (no env, no TorchRL), so the
  framework's overhead shows as the ratio of the two;
- ``numpy_loop``: the per-env numpy loop of :mod:`dbelief.domains.fetch.reference` (env, observation, filter,
  proposed revision, quantized key), checked first to produce the same beliefs as the torch
  code on the same observations;
- ``tabular_train``: the training loop's step (policy, env step, Q-update) and the table's memory;
- ``dqn_train``: DQN's training step (env steps/s and gradient updates/s); at
  ``bench.dqn_update_envs`` timed in the interleaved repeats of the two update rows;
- ``dqn_plain`` / ``dqn_update``: a plain-torch double-DQN update (:class:`PlainDoubleDQN`)
  beside the learner's own update, with the share of each of its parts;
- ``make_env_compiled``: ``make_env`` with ``compile=true``, timed in interleaved repeats with
  an eager env of the same size (the row keeps that figure and the ratio);
- ``fast_path``: each remaining fast path beside the general path it stands in for, on the
  same inputs, timed in interleaved repeats at ``bench.fast_path_envs`` (what each one buys,
  docs/design.md "Fast paths");
- ``train_job``: ``python -m dbelief.train`` end to end in a subprocess (wall time, env steps/s).

Prints a markdown table and writes ``bench.json`` (one record per row: what, method, B,
steps_per_s, peak_rss_mb, ...) into its run dir, and prints that path.
"""

from __future__ import annotations

import copy
import json
import logging
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import hydra
import torch
from hydra import compose
from omegaconf import DictConfig, OmegaConf

from dbelief.runtime.budget import positive_int
from dbelief.runtime.errors import job, run_command
from dbelief.runtime.paths import CONF_DIR
from dbelief.domains.fetch.reference import NumpyFetchBelief
from dbelief.rl.builders import make_env, make_learner, resolve_device
from dbelief.domains.fetch.grid import ATTRIBUTES
from dbelief.rl.rollout import RandomPolicy, Rollout
from dbelief.rl.transforms import belief_key

log = logging.getLogger("dbelief.cli.bench")


def _rss_mb(field: str = "VmRSS") -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _reset_peak() -> None:
    """Reset the kernel's peak-RSS mark (Linux), so each row reports its own peak."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _calls_per_repeat(step, cfg: DictConfig, device) -> int:
    """Warm ``step`` up, then the number of calls that takes at least ``bench.min_time_s``."""
    for _ in range(cfg.bench.warmup):
        step()
    _sync(device)
    n = 1
    while True:
        t = time.perf_counter()
        for _ in range(n):
            step()
        _sync(device)
        if time.perf_counter() - t >= cfg.bench.min_time_s or n >= 1 << 16:
            return n
        n *= 2


def timed(step, steps_per_call: int, cfg: DictConfig, device="cpu") -> float:
    """Median steps/s of ``step()`` over repeats of at least ``bench.min_time_s`` each."""
    return timed_alternating({"step": step}, cfg, device)["step"] * steps_per_call


def timed_alternating(steps: dict, cfg: DictConfig, device="cpu") -> dict[str, float]:
    """Median calls/s of each of ``steps`` (name → callable) over ``bench.repeats`` repeats
    of at least ``bench.min_time_s`` each, the repeats of the steps interleaved, so that the
    load of a shared machine weighs on all of them alike."""
    calls = {name: _calls_per_repeat(step, cfg, device) for name, step in steps.items()}
    rates = {name: [] for name in steps}
    for _ in range(cfg.bench.repeats):
        for name, step in steps.items():
            t = time.perf_counter()
            for _ in range(calls[name]):
                step()
            _sync(device)
            rates[name].append(calls[name] / (time.perf_counter() - t))
    return {name: statistics.median(r) for name, r in rates.items()}


def _method_cfg(method: str, device, compile: bool = False, *extra: str) -> DictConfig:
    return compose("config", overrides=[f"method={method}", f"device={device}",
                                        f"compile={bool(compile)}", *extra])


def _make_env_step(method, B, device, filter="factored", compile: bool = False, *overrides: str):
    """One rollout step of ``make_env`` under a random policy (``overrides``: more config
    overrides, e.g. the env's)."""
    env = make_env(_method_cfg(method, device, compile, f"filter={filter}", *overrides), B)
    n_actions = int(env.action_spec.space.n)
    return Rollout(env, RandomPolicy(n_actions, torch.Generator(device=env.device).manual_seed(0))).step


def bench_make_env(cfg, method, B, device, filter="factored", compile: bool | None = None):
    compile = cfg.get("compile", False) if compile is None else compile
    return timed(_make_env_step(method, B, device, filter, compile), B, cfg, device)


def bench_generated(cfg, size: int, rooms: int, B: int, device, method: str = "proposed",
                    filter: str = "factored") -> float:
    """Env steps/s of ``make_env`` on a generated ``size x size`` map with ``rooms`` rooms
    (docs/model.md §1b, map_seed 0) under a random policy: how the step's cost grows with the map."""
    step = _make_env_step(method, B, device, filter, False, "env=generated", f"env.size={int(size)}",
                          f"env.rooms={int(rooms)}")
    return timed(step, B, cfg, device)


def bench_rocksample(cfg, instance: str, B: int, device, method: str = "proposed",
                     filter: str = "factored") -> float:
    """Env steps/s of ``make_env`` on RockSample (docs/model.md §9) under a random policy; the
    exact filter from the model's start distribution (``method.init=start``)."""
    extra = ["method.init=start"] if filter == "exact" else []
    step = _make_env_step(method, B, device, filter, False, "env=rocksample", f"env.instance={instance}", *extra)
    return timed(step, B, cfg, device)


def bench_bare(cfg, method, B, device, filter="factored"):
    """Filter step + revision on stacked tensors: the operator pipeline with no framework."""
    env = make_env(_method_cfg(method, device, False, f"filter={filter}"), 1)
    update = env.transform.update
    dev = env.device
    gen = torch.Generator(device=dev).manual_seed(0)
    sizes = torch.tensor([update.filter.sizes()[a] for a in ATTRIBUTES], device=dev)
    prior = update.prior()
    state = {"b": prior.expand(B, *prior.shape).clone()}

    def step():
        obs = (torch.rand(B, len(sizes), generator=gen, device=dev) * sizes).long()
        a = torch.randint(4, (B,), generator=gen, device=dev)
        d = torch.randint(4, (B,), generator=gen, device=dev)
        h = torch.randint(2, (B,), generator=gen, device=dev)
        state["b"] = update.step(state["b"], a, obs, d * 2 + h)  # context: heading * 2 + holding

    return timed(step, B, cfg, device)


def _numpy_model(cfg) -> NumpyFetchBelief:
    mcfg = _method_cfg("proposed", "cpu")
    env = make_env(mcfg, 1)
    rev = mcfg.method.revision
    return NumpyFetchBelief(
        env.base_env.map, {a: b.double().numpy() for a, b in env.transform.biases().items()},
        beta=rev.beta, r=rev.r, threshold=rev.threshold, max_steps=mcfg.env.max_steps,
    ), env


def check_numpy_matches(cfg, steps: int = 300) -> float:
    """Run the numpy loop's belief on the torch env's own observations and actions; return the
    largest difference between the two beliefs (both in float64)."""
    model, _ = _numpy_model(cfg)
    env = make_env(compose("config", overrides=["method=proposed", "dtype=float64"]), 1)
    rollout = Rollout(env, RandomPolicy(4, torch.Generator().manual_seed(1)))
    obs = lambda t: {a: int(t[f"obs_{a}"].item()) for a in ATTRIBUTES}  # noqa: E731
    b = model.belief_reset(obs(rollout.td))
    worst = 0.0
    for _ in range(steps):
        td = rollout.td
        worst = max(worst, max(float(abs(td[belief_key(a)][0].numpy() - b[a]).max()) for a in ATTRIBUTES))
        stepped = rollout.step()
        if stepped["next", "done"].item():
            b = model.belief_reset(obs(rollout.td))
        else:
            b = model.belief_step(b, obs(stepped["next"]), int(stepped["action"].item()),
                                  int(stepped["heading"].item()), bool(stepped["holding"].item()))
    return worst


def bench_numpy(cfg):
    model, _ = _numpy_model(cfg)
    rng = model.rng
    model.reset()

    def step():
        _, _, done = model.step(int(rng.integers(4)))
        if done:
            model.reset()

    return timed(step, 1, cfg)


def _training_step(mcfg: DictConfig, B: int):
    """The training loop's step (policy, env step, update) on a fresh env and learner."""
    env = make_env(mcfg, B)
    learner = make_learner(mcfg, env, total_episodes=10**9)
    rollout = Rollout(env, learner.policy)

    def step():
        learner.update(rollout.step())

    return step, learner


def bench_tabular(cfg, B, device):
    step, learner = _training_step(_method_cfg("proposed", device, cfg.get("compile", False)), B)
    return timed(step, B, cfg, device), learner


def bench_dqn(cfg, B, device) -> tuple[float, float]:
    """DQN's training step (policy, env step, replay write, gradient updates): env steps/s and
    gradient updates/s, after the replay buffer holds ``learning_starts`` transitions.
    Demonstrations are off, so every step is the learner's own."""
    mcfg = _method_cfg("normal", device, cfg.get("compile", False), "learner=dqn",
                       "learner.demo_episodes=0", *cfg.bench.get("dqn_overrides", []))
    step, learner = _training_step(mcfg, B)
    while learner.updates == 0:  # fill the buffer up to learning_starts
        step()
    u0, t0 = learner.updates, time.perf_counter()
    rate = timed(step, B, cfg, device)
    return rate, (learner.updates - u0) / (time.perf_counter() - t0)


def _dqn_learner(cfg, device):
    """The bench's DQN learner (demonstrations off) on a fresh env, its replay buffer filled
    up to ``learning_starts`` by the training step."""
    return _dqn_learner_and_step(cfg, device)[0]


def _dqn_learner_and_step(cfg, device):
    """:func:`_dqn_learner` and its training step (policy, env step, replay write, updates)."""
    mcfg = _method_cfg("normal", device, cfg.get("compile", False), "learner=dqn",
                       "learner.demo_episodes=0", *cfg.bench.get("dqn_overrides", []))
    step, learner = _training_step(mcfg, int(cfg.bench.dqn_update_envs))
    while learner.updates == 0:
        step()
    return learner, step


def dqn_update_shares(cfg, learner, device) -> dict[str, float]:
    """The share of each part of the learner's gradient update (sample both buffers, loss,
    backward + clipping + optimizer step, target update) in the sum of the parts, each part
    timed on its own."""
    batch = learner._sample()

    def backward_step():
        loss = learner.loss_of(batch)
        learner.optim.zero_grad(set_to_none=True)
        loss.backward()
        if learner.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(learner._params, learner.grad_clip, foreach=True)
        learner.optim.step()

    seconds = {part: 1 / timed(f, 1, cfg, device) for part, f in (
        ("sample", learner._sample), ("loss", lambda: learner.loss_of(batch)),
        ("loss_backward_step", backward_step), ("target", learner.target.step))}
    seconds["backward_step"] = max(0.0, seconds.pop("loss_backward_step") - seconds["loss"])
    total = sum(seconds.values())
    return {f"share_{k}": round(v / total, 3) for k, v in seconds.items()}


class PlainDoubleDQN:
    """The reference for the DQN rows: a double-DQN update in plain torch (no TorchRL, no
    tensordict) of the same network (``BeliefQNet``'s input, layer widths and ReLUs as an
    ``nn.Sequential``), batch, Adam, gradient-norm clipping and soft target update, on
    transitions held as plain ``(N, ...)`` tensors: ``y = r + γ (1 − terminated)
    Q_target(s', argmax_a Q(s', a))``, ``smooth_l1(Q(s, a), y)``.

    Args:
        learner: a :class:`~dbelief.rl.learners.dqn.DQNLearner` whose sizes, hyperparameters
            and stored transitions (its agent buffer) are used.
    """

    def __init__(self, learner):
        n = len(learner.buffer)
        stored = learner.buffer[:n]
        self.leaves = [stored.get(k).clone() for k in learner.stored_keys]
        self.n, self.n_in, self.batch = n, len(learner.in_keys), learner.batch_size
        widths = [learner.net.n_in, *learner.hidden]
        layers = []
        for a, b in zip(widths, widths[1:]):
            layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
        self.net = torch.nn.Sequential(*layers, torch.nn.Linear(widths[-1], learner.n_actions))
        self.net.to(learner.device)
        self.target_net = copy.deepcopy(self.net).requires_grad_(False)
        self.target = list(self.target_net.parameters())
        self.params = list(self.net.parameters())
        opt = learner.optim.defaults
        self.optim = torch.optim.Adam(self.params, lr=opt["lr"], foreach=opt["foreach"],
                                      fused=opt["fused"])
        self.gamma, self.tau = float(learner.loss.value_estimator.gamma), 1 - learner.target.eps
        self.clip, self.device = learner.grad_clip, learner.device
        # The learner's own input (beliefs, their outer product or logs where asked, the
        # context's features): the two updates differ in the loss and the optimizer step only.
        self.features = learner.net.features

    def loss(self, rows: list[torch.Tensor]) -> torch.Tensor:
        """The TD loss on ``rows`` (one tensor per key of the learner's ``stored_keys``)."""
        k = self.n_in
        s, a, s2 = self.features(*rows[:k]), rows[k], self.features(*rows[k + 2: 2 * k + 2])
        reward, terminated = rows[2 * k + 2].squeeze(-1), rows[2 * k + 4].squeeze(-1)
        q = self.net(s).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            a2 = self.net(s2).argmax(-1, keepdim=True)
            v2 = self.target_net(s2).gather(-1, a2).squeeze(-1)
            y = reward + self.gamma * (~terminated) * v2
        return torch.nn.functional.smooth_l1_loss(q, y)

    def update(self) -> None:
        index = torch.randint(0, self.n, (self.batch,), device=self.device)
        loss = self.loss([leaf.index_select(0, index) for leaf in self.leaves])
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        if self.clip is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.clip, foreach=True)
        self.optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.target, self.params, self.tau)


def bench_train_job(cfg) -> dict:
    """The default training job end to end (``python -m dbelief.train``, with
    ``bench.job_overrides``) in a subprocess: its wall time (interpreter start, build,
    training, evaluation, writing the run dir) and its env steps/s over that wall time."""
    with tempfile.TemporaryDirectory() as out:
        args = ["train.progress=false", f"device={cfg.device}", *cfg.bench.get("job_overrides", [])]
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dbelief.train", *args, f"output_dir={out}"],
                       check=True, capture_output=True)
        wall = time.perf_counter() - t
        record = json.loads((Path(out) / "eval.json").read_text())
        timing = json.loads((Path(out) / "timing.json").read_text())
    return {"wall_s": round(wall, 1), "env_steps": record["train_env_steps"],
            "steps_per_s": record["train_env_steps"] / wall,
            "train_env_steps_per_s": timing["train_env_steps_per_s"],
            "command": " ".join(["python -m dbelief.train", *args])}


def run(cfg: DictConfig) -> dict:
    device = resolve_device(cfg.device)
    if cfg.bench.get("num_threads"):
        torch.set_num_threads(positive_int("bench.num_threads", cfg.bench.num_threads))
    quick = bool(cfg.bench.quick)
    sizes = list(cfg.bench.quick_sizes if quick else cfg.bench.sizes)
    if device.type == "cuda" and not quick:
        sizes = sorted(set(sizes) | set(cfg.bench.cuda_sizes))
    methods = list(cfg.bench.methods)
    records = []

    def add(what, method, B, rate, filter="factored", **extra):
        rec = {"what": what, "filter": filter, "method": method, "B": B, "steps_per_s": round(rate, 1),
               "peak_rss_mb": round(_rss_mb("VmHWM"), 1), "device": str(device), **extra}
        records.append(rec)
        log.info("%-14s %-9s %-12s B=%-8d %12.0f steps/s  peak RSS %.0f MB", what, filter, method, B, rate,
                 rec["peak_rss_mb"])

    worst = check_numpy_matches(cfg, steps=100 if quick else 300)
    log.info("numpy loop vs torch beliefs on the same observations: max |diff| = %.2e", worst)
    if worst > 1e-6:
        raise RuntimeError(f"the numpy baseline does not reproduce the torch beliefs (max diff {worst:.3g})")
    if device.type == "cpu":
        _reset_peak()
        add("numpy_loop", "proposed", 1, bench_numpy(cfg))
    for method in methods:
        for B in sizes:
            _reset_peak()
            add("make_env", method, B, bench_make_env(cfg, method, B, device))
            _reset_peak()
            add("bare", method, B, bench_bare(cfg, method, B, device))
    # The projected filter (model §3b) beside the factored rows, at the sizes that training uses.
    for method in list(cfg.bench.projected_methods):
        for B in list(cfg.bench.quick_projected_sizes if quick else cfg.bench.projected_sizes):
            for what, fn in (("make_env", bench_make_env), ("bare", bench_bare)):
                _reset_peak()
                add(what, method, B, fn(cfg, method, B, device, filter="projected"), filter="projected")
    # The factored filter + proposed on generated maps (docs/model.md §1b), one row per map.
    for size, rooms in ([] if quick else [tuple(v) for v in cfg.bench.get("generated", [])]):
        B = int(cfg.bench.generated_envs)
        _reset_peak()
        add("make_env_generated", f"proposed, N={size} R={rooms}", B,
            bench_generated(cfg, size, rooms, B, device), size=int(size), rooms=int(rooms))
    # RockSample (docs/model.md §9): the factored filter + proposed per instance, and the exact
    # filter, whose joint over 2^k rock configurations is what grows with k.
    for instance in ([] if quick else [str(v) for v in cfg.bench.get("rocksample", [])]):
        B = int(cfg.bench.rocksample_envs)
        _reset_peak()
        add("make_env_rocksample", f"proposed, RS({instance.replace('_', ',')})", B,
            bench_rocksample(cfg, instance, B, device), instance=instance)
    for instance, B in ([] if quick else [(str(i), int(b)) for i, b in cfg.bench.get("rocksample_exact", [])]):
        _reset_peak()
        add("make_env_rocksample", f"normal, RS({instance.replace('_', ',')})", B,
            bench_rocksample(cfg, instance, B, device, method="normal", filter="exact"), filter="exact",
            instance=instance)
    for B in list(cfg.bench.quick_train_sizes if quick else cfg.bench.train_sizes):
        _reset_peak()
        rate, learner = bench_tabular(cfg, B, device)
        add("tabular_train", "proposed", B, rate, table_keys=learner.table_size,
            table_mb=round(learner.table_bytes() / 2**20, 2))
    dqn_sizes = [int(B) for B in (cfg.bench.quick_dqn_sizes if quick else cfg.bench.dqn_sizes)]
    for B in dqn_sizes:
        if B == int(cfg.bench.dqn_update_envs):
            continue  # timed beside the plain update (add_dqn_update_rows)
        _reset_peak()
        rate, updates = bench_dqn(cfg, B, device)
        add("dqn_train", "normal", B, rate, updates_per_s=round(updates, 1))
    add_dqn_update_rows(cfg, device, add,
                        train_row=int(cfg.bench.dqn_update_envs) in dqn_sizes)
    add_compile_rows(cfg, device, add, quick)
    add_fast_path_rows(cfg, device, add, quick)
    if cfg.bench.job and not quick:
        _reset_peak()
        job = bench_train_job(cfg)
        add("train_job", "default", int(compose("config").train.num_envs), job.pop("steps_per_s"), **job)
    return {"records": records, "numpy_max_abs_diff": worst}


def add_dqn_update_rows(cfg, device, add, train_row: bool = True) -> None:
    """``dqn_plain`` (:class:`PlainDoubleDQN`), ``dqn_update`` (the learner's update, with the
    share of each part) and, with ``train_row`` (``bench.dqn_update_envs`` is one of the DQN
    sizes), ``dqn_train`` at that size (the whole training step): all on the same learner and
    timed in interleaved repeats, so that the goal's ratio (training ÷ plain update) compares
    figures taken under the same load. The update rows' steps/s are updates/s times
    ``transitions_per_update``: the env steps/s that the updates alone would keep up with; the
    training step's updates/s are its steps/s over ``transitions_per_update`` (the learner's
    schedule: one update per that many stored transitions)."""
    _reset_peak()
    learner, step = _dqn_learner_and_step(cfg, device)
    B, per = int(cfg.bench.dqn_update_envs), learner.transitions_per_update
    steps = {"train": step} if train_row else {}
    rates = timed_alternating({
        **steps,
        "plain": PlainDoubleDQN(learner).update,
        "update": lambda: learner._gradient_step(learner._sample())}, cfg, device)
    if train_row:
        add("dqn_train", "normal", B, rates["train"] * B, updates_per_s=round(rates["train"] * B / per, 1))
    add("dqn_plain", "normal", B, rates["plain"] * per, updates_per_s=round(rates["plain"], 1))
    add("dqn_update", "normal", B, rates["update"] * per, updates_per_s=round(rates["update"], 1),
        **dqn_update_shares(cfg, learner, device))


def add_compile_rows(cfg, device, add, quick) -> None:
    """``make_env_compiled``: ``make_env`` with ``compile=true`` at ``bench.compile_sizes``,
    for every method, with ``vs_eager``, its ratio to an eager ``make_env`` of the same size
    timed in interleaved repeats with it (the goal: >= 1 for every method); ``eager_steps_per_s``
    is that eager figure. Compilation happens in the warm-up, untimed."""
    if quick or cfg.get("compile", False):
        return
    for method in cfg.bench.methods:
        for B in cfg.bench.compile_sizes:
            _reset_peak()
            rates = timed_alternating({
                "compiled": _make_env_step(method, B, device, compile=True),
                "eager": _make_env_step(method, B, device, compile=False)}, cfg, device)
            add("make_env_compiled", method, B, rates["compiled"] * B,
                vs_eager=round(rates["compiled"] / rates["eager"], 2),
                eager_steps_per_s=round(rates["eager"] * B, 1))


def fast_path_pairs(B: int, device) -> dict[str, tuple]:
    """``{name: (fast, general)}``: zero-argument calls of each fast path and of the general
    path it stands in for, on the same random fetch inputs of ``B`` envs (float32, one step
    each; the env pair steps a random policy)."""
    from dbelief.core import factored, revision
    from dbelief.core.projected import ProjectedFilter
    from dbelief.core.update import BeliefUpdate
    from dbelief.domains.fetch.projected import GridProjectedFilter

    cfg = _method_cfg("normal", device)
    env = make_env(cfg, 1)
    fetch, model = env.base_env.map, env.base_env.model
    ff = env.transform.update.filter
    gen = torch.Generator(device=env.device).manual_seed(0)
    dev = env.device
    M = ff.max_size
    sizes = torch.tensor([ff.sizes()[k] for k in ATTRIBUTES], device=dev)
    real = torch.arange(M, device=dev) < sizes.unsqueeze(-1)  # (n_attr, M): zero padding beyond M_a
    b = torch.rand(B, len(ATTRIBUTES), M, generator=gen, device=dev) * real
    b = b / b.sum(-1, keepdim=True)
    lik = torch.rand(B, len(ATTRIBUTES), M, generator=gen, device=dev) * real
    bias = torch.rand(len(ATTRIBUTES), M, generator=gen, device=dev) * real
    bias = bias / bias.sum(-1, keepdim=True)
    a = torch.randint(4, (B,), generator=gen, device=dev)
    c = torch.randint(model.n_contexts, (B,), generator=gen, device=dev)
    obs = (torch.rand(B, len(sizes), generator=gen, device=dev) * sizes).long()
    beta = torch.tensor(0.5, device=dev)

    def projected(f):
        update = BeliefUpdate(f.to(dev))
        state = update.reset(obs, context=c)
        return lambda: update.step(state, a, obs, c)

    def env_step(fast_reset: bool):
        env = make_env(cfg, B, fast_reset=fast_reset)
        return Rollout(env, RandomPolicy(4, torch.Generator(device=env.device).manual_seed(0))).step

    return {
        "bayes_update": (lambda: factored.bayes_update(b, lik),
                         lambda: factored.bayes_update_general(b, lik)),
        "predict": (lambda: ff.predict(b, a, c), lambda: ff.predict_all(b, a, c)),
        "normalize r=1": (lambda: revision._normalize_fixed(b, bias, beta, 0.5),
                          lambda: revision.normalize(b, bias, beta, 1.0)),
        "jeffrey fixed": (lambda: revision._jeffrey_fixed(b, bias, beta, 0.5, 1.0, 0.1),
                          lambda: revision.jeffrey(b, bias, beta, 1.0, 0.1)),
        "grid projected": (projected(GridProjectedFilter.from_map(fetch)), projected(ProjectedFilter(model))),
        "BeliefEnv": (env_step(True), env_step(False)),
    }


def add_fast_path_rows(cfg, device, add, quick) -> None:
    """``fast_path`` rows: for each pair of :func:`fast_path_pairs`, the fast path's steps/s
    (env rows per second), the general path's (``general_steps_per_s``) and ``speedup``, the
    two timed in interleaved repeats at ``bench.fast_path_envs`` (``bench.quick``: 64)."""
    B = 64 if quick else int(cfg.bench.get("fast_path_envs", 4096))
    for name, (fast, general) in fast_path_pairs(B, device).items():
        _reset_peak()
        rates = timed_alternating({"fast": fast, "general": general}, cfg, device)
        add("fast_path", name, B, rates["fast"] * B, filter="fetch",
            general_steps_per_s=round(rates["general"] * B, 1),
            speedup=round(rates["fast"] / rates["general"], 2))


def _md_table(header: list[str], rows) -> str:
    """A markdown table: ``header`` and one line per row of cells (strings)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in rows])


def fast_path_markdown(records: list[dict]) -> str:
    """Each fast path beside its general path (the ``fast_path`` rows)."""
    return _md_table(
        ["fast path", "B", "fast steps/s", "general steps/s (interleaved)", "× general"],
        ([r["method"], f"{r['B']:,}", f"{r['steps_per_s']:,.0f}", f"{r['general_steps_per_s']:,.0f}",
          f"{r['speedup']:.2f}"] for r in records if r["what"] == "fast_path"))


def markdown(records: list[dict]) -> str:
    base = {r["method"]: r["steps_per_s"] for r in records if r["what"] == "numpy_loop"}
    numpy_rate = next(iter(base.values()), None)
    bare = {(r.get("filter", "factored"), r["method"], r["B"]): r["steps_per_s"] for r in records if r["what"] == "bare"}
    plain = next((r["updates_per_s"] for r in records if r["what"] == "dqn_plain"), None)
    lines = ["| what | filter | method | B | steps/s | × numpy loop | ÷ bare pipeline | updates/s | "
             "÷ plain update | peak RSS MB |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        x_np = f"{r['steps_per_s'] / numpy_rate:.1f}" if numpy_rate else "–"
        b = bare.get((r.get("filter"), r["method"], r["B"])) if r["what"] in ("make_env", "tabular_train") else None
        ratio = f"{r['steps_per_s'] / b:.2f}" if b else "–"
        u = r.get("updates_per_s")
        ups = f"{u:,.0f}" if u else "–"
        x_plain = f"{u / plain:.2f}" if u and plain else "–"
        lines.append(f"| {r['what']} | {r.get('filter', 'factored')} | {r['method']} | {r['B']:,} | {r['steps_per_s']:,.0f} | "
                     f"{x_np} | {ratio} | {ups} | {x_plain} | {r['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def compile_markdown(records: list[dict]) -> str:
    """``compile=true`` beside eager (the ``make_env_compiled`` rows)."""
    return _md_table(
        ["method", "B", "compiled steps/s", "eager steps/s (interleaved)", "÷ eager"],
        ([r["method"], f"{r['B']:,}", f"{r['steps_per_s']:,.0f}",
          f"{r.get('eager_steps_per_s', float('nan')):,.0f}", f"{r.get('vs_eager', float('nan')):.2f}"]
         for r in records if r["what"] == "make_env_compiled"))


def dqn_markdown(records: list[dict]) -> str:
    """The share of each part of the DQN update (the ``dqn_update`` rows)."""
    return _md_table(
        ["B", "updates/s", "sample", "loss", "backward + step", "target update"],
        ([f"{r['B']:,}", f"{r['updates_per_s']:,.0f}",
          *(f"{r[f'share_{k}']:.0%}" for k in ("sample", "loss", "backward_step", "target"))]
         for r in records if r["what"] == "dqn_update"))


def main() -> None:
    """``python -m dbelief.bench``: a user's mistake is one line on stderr and exit status 1."""
    return run_command(_main, "dbelief.bench")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="bench")
@job
def _main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = Path(cfg.output_dir) if cfg.get("output_dir") else Path(HydraConfig.get().runtime.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = run(cfg)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "config": OmegaConf.to_container(cfg.bench, resolve=True),
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "numpy_max_abs_diff": result["numpy_max_abs_diff"],
    }
    (out / "bench.json").write_text(json.dumps({"meta": meta, "records": result["records"]}, indent=2) + "\n")
    print(markdown(result["records"]))
    if any(r["what"] == "dqn_update" for r in result["records"]):
        print(dqn_markdown(result["records"]))
    if any(r["what"] == "make_env_compiled" for r in result["records"]):
        print(compile_markdown(result["records"]))
    if any(r["what"] == "fast_path" for r in result["records"]):
        print(fast_path_markdown(result["records"]))
    print(f"bench.json written to {out / 'bench.json'}")


if __name__ == "__main__":
    main()
