"""Pictures of beliefs: ``python -m dbelief.render [render.run=RUN_DIR] [render.methods=[...]]``.

Rolls out one episode per belief variant (``render.methods``: ``"method"`` or
``"filter/method"``, :mod:`dbelief.runtime.belief_specs`), all on the same env seed, under one policy:

- ``run``: the learner of a run dir of ``python -m dbelief.train``, restored from its checkpoint
  (:class:`~dbelief.runtime.saved_run.SavedRun`), acting greedily;
- ``learner``: the config's learner as built, for a planner that needs no training
  (``learner=qmdp``);
- ``shortest_path``: the shortest path on the *true* state
  (:class:`~dbelief.rl.trajectories.ShortestPathPolicy`): every variant then sees the same
  actions and observations, and only the beliefs differ.

Each step is drawn by :func:`dbelief.domains.fetch.viz.draw_frames` (the map with the true cell and heading,
the belief over cells -- ``b_x ⊗ b_y`` on free cells for factored beliefs, the joint for the
exact filter (model §3c) --, the three marginals with the true value in orange, the action and the
reward), the variants side by side under a legend, each titled ``filter/method``. Writes
``render.png`` (a grid: one row a step, ``render.strip_frames`` steps spread over the episode,
the variants side by side), ``render.gif`` (all the steps) and ``render.json`` (per variant: actions, rewards, return,
success) into the run dir, and logs their paths.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from dbelief.domains.fetch import viz
from dbelief.rl.builders import filter_name, make_env, make_learner
from dbelief.rl.exact_transform import CELL_KEY
from dbelief.runtime.saved_run import SavedRun
from dbelief.rl.trajectories import ShortestPathPolicy
from dbelief.rl.transforms import belief_key
from dbelief.runtime.belief_specs import variant_config
from dbelief.runtime.budget import positive_int
from dbelief._files import write_json
from dbelief.runtime.errors import job, run_command
from dbelief.runtime.paths import CONF_DIR

__all__ = ["render", "rollout_frames", "main", "POLICIES"]

log = logging.getLogger("dbelief.render")

POLICIES = ("auto", "run", "learner", "shortest_path")
DEFAULT_METHODS = ("normal", "proposed")


@torch.no_grad()
def rollout_frames(env, policy, steps: int, label: str) -> tuple[list[viz.Frame], dict]:
    """One episode of ``policy`` on the one-env ``env`` (made with ``return_state=True``), at
    most ``steps`` steps: its frames (the reset, then one per step) and a summary."""
    fetch_map = env.base_env.map

    def frame(td, action=None, reward=0.0):
        s = td.get("state")
        joint = viz.joint_on_grid(fetch_map, td.get(CELL_KEY)[0]) if CELL_KEY in td.keys() else None
        return viz.Frame(
            cell=(int(s.get("x")[0]), int(s.get("y")[0])), heading=int(td.get("heading")[0]),
            holding=bool(td.get("holding")[0]),
            belief={a: td.get(belief_key(a))[0] for a in ("x", "y", "l")}, joint=joint,
            action=action, reward=reward, label=label)

    td = env.reset()
    frames, actions, rewards, success = [frame(td)], [], [], False
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(steps):
            out = env.step(policy(td))
            nxt = out.get("next")
            a, r = int(out.get("action")[0]), float(nxt.get("reward")[0])
            actions.append(a)
            rewards.append(r)
            frames.append(frame(nxt, a, r))
            success = bool(nxt.get("success")[0])
            if bool(nxt.get("done")[0]):
                break
            td = step_mdp(out)
    summary = {"steps": len(actions), "return": sum(rewards), "success": success,
               "actions": actions, "rewards": rewards}
    return frames, summary


def _policy_kind(cfg: DictConfig) -> str:
    kind = cfg.render.get("policy", "auto")
    if kind not in POLICIES:
        raise ValueError(f"render.policy must be one of {list(POLICIES)}, got {kind!r}")
    if kind == "auto":
        if cfg.render.get("run"):
            return "run"
        return "learner" if cfg.train.episodes == 0 else "shortest_path"
    if kind == "run" and not cfg.render.get("run"):
        raise ValueError("render.policy=run needs render.run=RUN_DIR (a run dir of dbelief.train)")
    return kind


def render(cfg: DictConfig, out: Path) -> dict:
    """Draw the episodes that ``cfg`` (``conf/render.yaml``) asks for into ``out``; returns
    ``{variant: summary}``."""
    opts = cfg.render
    kind = _policy_kind(cfg)
    saved = SavedRun(opts.run) if opts.get("run") else None
    base = saved.cfg if saved is not None else cfg
    methods = opts.get("methods")
    if methods is None:
        methods = [base.method.name] if saved is not None else list(DEFAULT_METHODS)
    elif isinstance(methods, str) or not OmegaConf.is_list(methods) and not isinstance(methods, list):
        raise ValueError(f"render.methods must be a list such as [normal,proposed], got {methods!r}")
    if not methods:
        raise ValueError("render.methods is empty")
    steps = positive_int("render.steps", opts.steps)
    seed = int(base.seed) + int(base.eval.seed_offset) if opts.get("seed") is None else int(opts.seed)
    # A run's own method keeps its config (a fitted params file, a custom revision).
    variants = [(str(m), base if saved is not None and m == base.method.name else
                 variant_config(base, str(m), where="render.methods")) for m in methods]
    columns, summaries = [], {}
    for label, vcfg in variants:
        env = make_env(vcfg, 1, seed=seed, start="hall", return_state=True)
        if kind == "run":
            policy = saved.learner(env).policy
        elif kind == "learner":
            policy = make_learner(vcfg, env, 0).policy
        else:
            policy = ShortestPathPolicy(env.base_env.map, device=env.device)
        # The title names the filter too: "normal" alone does not say which filter it revises.
        title = f"{filter_name(vcfg)}/{vcfg.method.name}"
        frames, summary = rollout_frames(env, policy, steps, title)
        columns.append(frames)
        summaries[label] = summary
        log.info("%s: %d steps, return %.1f, success %s", label, summary["steps"], summary["return"],
                 summary["success"])
    images = viz.draw_frames(env.base_env.map, columns, dpi=positive_int("render.dpi", opts.dpi))
    out.mkdir(parents=True, exist_ok=True)
    viz.save_strip(images, out / "render.png", max_frames=positive_int("render.strip_frames", opts.strip_frames))
    viz.save_gif(images, out / "render.gif", ms_per_frame=positive_int("render.ms_per_frame", opts.ms_per_frame))
    write_json(out / "render.json", {"policy": kind, "seed": seed, "run": opts.get("run"),
                                     "frames": len(images), "variants": summaries})
    log.info("wrote %s, %s (%d frames)", out / "render.png", out / "render.gif", len(images))
    return summaries


def _out_dir(cfg: DictConfig) -> Path:
    if cfg.render.get("out_dir"):
        return Path(cfg.render.out_dir)
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        raise ValueError("render.out_dir must be set when rendering outside @hydra.main")
    return Path(HydraConfig.get().runtime.output_dir)


def main() -> None:
    """``python -m dbelief.render``: a user's mistake is one line on stderr and exit status 1."""
    return run_command(_main, "dbelief.render")


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="render")
@job
def _main(cfg: DictConfig) -> None:
    render(cfg, _out_dir(cfg))


if __name__ == "__main__":
    main()
