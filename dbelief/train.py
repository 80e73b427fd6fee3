"""The one training loop: ``python -m dbelief.train method=proposed learner=tabular``.

Builds the transformed env, the learner and the evaluation env from the composed config, trains
for ``train.episodes`` completed episodes over ``train.num_envs`` batched envs, then evaluates
greedily on seeds disjoint from training. Writes into the run dir: ``config.yaml`` (resolved),
``metrics.csv``, ``checkpoint.pt`` and ``eval.json``. Returns the success rate, so Hydra
sweepers can optimize it.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from dbelief.builders import make_env, make_learner
from dbelief.checkpoint import atomic_write, save_checkpoint
from dbelief.evaluate import evaluate, summarize

log = logging.getLogger("dbelief.train")

#: The loop's own columns of metrics.csv; each learner's ``metrics()`` keys follow them.
METRIC_FIELDS = [
    "episodes", "env_steps", "mean_return", "success_rate", "updates",
    "env_steps_per_s", "updates_per_s", "wall_time_s",
]


def run_dir(cfg: DictConfig) -> Path:
    """``cfg.output_dir`` if set, else Hydra's run dir (never the working directory)."""
    if cfg.get("output_dir"):
        path = Path(cfg.output_dir)
    else:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            raise ValueError("output_dir must be set when train() runs outside @hydra.main")
        path = Path(HydraConfig.get().runtime.output_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _positive_int(name: str, value, minimum: int = 1) -> int:
    if not (isinstance(value, int) and value >= minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def write_json(path: Path, data: dict) -> None:
    atomic_write(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))


class MetricsCSV:
    """One row per logging interval (SPEC: ``train/...`` metrics of the interval's episodes)."""

    def __init__(self, path: Path, fields: list[str]):
        self.path, self.fields = path, fields
        with open(path, "w", newline="") as f:
            csv.DictWriter(f, fieldnames=fields).writeheader()

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)


def train(cfg: DictConfig) -> float:
    """Train, evaluate and write the run's outputs; return the evaluation success rate."""
    # 0 episodes: a learner that needs no training (a planner) goes straight to evaluation.
    total = _positive_int("train.episodes", cfg.train.episodes, minimum=0)
    num_envs = _positive_int("train.num_envs", cfg.train.num_envs)
    log_every = _positive_int("train.log_interval", cfg.train.log_interval)
    ckpt_every = _positive_int("train.checkpoint_interval", cfg.train.checkpoint_interval)
    eval_episodes = _positive_int("eval.episodes", cfg.eval.episodes)
    eval_envs = min(_positive_int("eval.num_envs", cfg.eval.num_envs), eval_episodes)

    if cfg.get("num_threads"):
        torch.set_num_threads(_positive_int("num_threads", cfg.num_threads))
    # Seeded once here for library parts that draw from the global RNG (TorchRL's
    # EGreedyModule, network initialization); dbelief's own draws use their own generators.
    torch.manual_seed(int(cfg.seed))
    # Everything is built (and validated) before the first step.
    env = make_env(cfg, num_envs)
    eval_env = make_env(cfg, eval_envs, seed=int(cfg.seed) + int(cfg.eval.seed_offset), start="hall")
    learner = make_learner(cfg, env, total)
    out = run_dir(cfg)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    extra = [k for k in learner.metrics() if k not in METRIC_FIELDS]
    metrics = MetricsCSV(out / "metrics.csv", METRIC_FIELDS + extra)
    log.info("run dir %s: method=%s learner=%s seed=%s, %d episodes on %d envs",
             out, cfg.method.name, cfg.learner.name, cfg.seed, total, num_envs)

    B = num_envs
    device = env.device
    ep_return = torch.zeros(B, device=device)
    episodes = steps = 0
    window_returns, window_success = [], []
    recent = torch.zeros(0)
    t0 = last_t = time.perf_counter()
    last_steps, last_updates, next_log, next_ckpt = 0, 0, log_every, ckpt_every
    bar = tqdm(total=total, desc=f"{cfg.method.name}/{cfg.learner.name}", unit="ep",
               disable=not cfg.train.get("progress", True), mininterval=0.5)
    td = env.reset()
    while episodes < total:
        td.set("action", learner.act(td, explore=True))
        stepped, td = env.step_and_maybe_reset(td)
        learner.update(stepped)
        steps += B
        nxt = stepped.get("next")
        ep_return += nxt.get("reward").reshape(B)
        done = nxt.get("done").reshape(B)
        if not bool(done.any()):
            continue
        take = min(int(done.sum()), total - episodes)
        rets = ep_return[done][:take].cpu()
        succ = nxt.get("success").reshape(B)[done][:take].cpu()
        ep_return = torch.where(done, torch.zeros_like(ep_return), ep_return)
        window_returns.append(rets)
        window_success.append(succ)
        recent = torch.cat([recent, succ.float()])[-500:]
        episodes += take
        learner.set_progress(episodes)
        bar.update(take)
        bar.set_postfix(success=f"{recent.mean().item():.3f}", refresh=False)
        if episodes >= next_log or episodes >= total:
            now = time.perf_counter()
            row = summarize(torch.cat(window_returns), torch.cat(window_success))
            row.update(learner.metrics())
            dt = max(now - last_t, 1e-9)
            row.update(episodes=episodes, env_steps=steps, wall_time_s=round(now - t0, 3),
                       updates=learner.updates,
                       env_steps_per_s=round((steps - last_steps) / dt, 1),
                       updates_per_s=round((learner.updates - last_updates) / dt, 1))
            metrics.write(row)
            window_returns, window_success = [], []
            last_t, last_steps, last_updates = now, steps, learner.updates
            next_log = (episodes // log_every + 1) * log_every
        if episodes >= next_ckpt and episodes < total:
            save_checkpoint(out / "checkpoint.pt", _checkpoint(cfg, learner, episodes, steps))
            next_ckpt = (episodes // ckpt_every + 1) * ckpt_every
    bar.close()
    train_time = time.perf_counter() - t0
    save_checkpoint(out / "checkpoint.pt", _checkpoint(cfg, learner, episodes, steps))

    t1 = time.perf_counter()
    result = evaluate(eval_env, learner, eval_episodes)
    eval_time = time.perf_counter() - t1
    record = {
        "method": cfg.method.name,
        "learner": cfg.learner.name,
        "seed": int(cfg.seed),
        **result,
        "train_episodes": episodes,
        "train_env_steps": steps,
        "train_time_s": round(train_time, 3),
        "train_env_steps_per_s": round(steps / max(train_time, 1e-9), 1),
        "train_updates": learner.updates,
        "train_updates_per_s": round(learner.updates / max(train_time, 1e-9), 1),
        "eval_time_s": round(eval_time, 3),
        **{f"final_{k}": v for k, v in learner.metrics().items()},
    }
    write_json(out / "eval.json", record)
    log.info("eval over %d episodes: return %.2f ± %.2f, success %.3f "
             "(train %.1fs, %.0f env steps/s, %.1f updates/s)",
             result["episodes"], result["mean_return"], result["return_sem"],
             result["success_rate"], train_time, record["train_env_steps_per_s"],
             record["train_updates_per_s"])
    return result["success_rate"]


def _checkpoint(cfg: DictConfig, learner, episodes: int, steps: int) -> dict:
    return {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "learner": learner.state_dict(),
        "episodes": episodes,
        "env_steps": steps,
    }


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    return train(cfg)


if __name__ == "__main__":
    main()
