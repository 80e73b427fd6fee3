"""Results report over sweep dirs: ``python -m dbelief.report PATH [PATH ...]``.

Collects every run's ``eval.json`` and ``metrics.csv`` under the given dirs and writes, into the
first one: ``report.md`` and ``report.csv`` (filter × method × learner: mean return ± SEM over seeds,
success rate ± SEM, episodes to reach half of the final training success rate) and
``learning_curves.png`` (success rate and return against training episodes, mean and a ±SEM
band over seeds, one line per row, each with a marker of its own at staggered points; none
where no row trained, a planner sweep: ``report.md`` names the planners instead). With ``--against KEY`` (a dotted config key such as
``method.revision.beta``) it also writes ``against_<KEY>.csv`` and ``.png``: the final success
rate and return (training runs) or the belief NLL of each ``belief_eval.json`` entry
(``python -m dbelief.belief_eval`` sweeps) against the key's value, one line per setting of the
other keys, mean ± SEM over seeds. Each distinct config is a row of its own, labelled with the
keys where it differs from the others of its method and learner; a seed run twice with one
config counts once and is named; runs that failed or are missing are named, never silently
averaged in. The training curves and "episodes to half final success" count the learner's own
episodes only: a learner's demonstration episodes (DQN's ``demo_*`` columns) are left out.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from dbelief.runtime.errors import ArgumentParser, UsageError, run_command

__all__ = ["Run", "collect_runs", "summarize_groups", "write_report", "write_against", "main"]


@dataclass
class Run:
    """One run dir: its resolved config, evaluation and training curve."""

    path: Path
    config: dict
    eval: dict | None = None
    curve: dict[str, np.ndarray] = field(default_factory=dict)
    problem: str | None = None

    @property
    def filter(self) -> str:
        """The run's filter (model §3-§3c); the default, ``factored``, where its config names
        none (a hand-written run config)."""
        return str((self.config.get("filter") or {}).get("name", "factored"))

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.filter, str(self.config.get("method", {}).get("name", "?")),
                str(self.config.get("learner", {}).get("name", "?")))

    @property
    def seed(self):
        return self.config.get("seed")

    def setting(self) -> str:
        """The run's config without what may differ between the seeds of one experiment
        (:data:`PER_RUN_KEYS`), canonical: runs with equal settings and different seeds are
        averaged together. A key set to null counts as absent (configs gain optional keys over
        versions)."""
        return _canonical(_drop(self.config, PER_RUN_KEYS))


#: Dotted config keys that do not enter a run's result (where it writes, how often it logs and
#: checkpoints, how it is split into sessions) or that tell the runs of one experiment apart
#: (the seed); runs that differ elsewhere are different experiments, reported apart.
PER_RUN_KEYS = (
    "seed", "output_dir", "num_threads", "logger", "train.resume", "train.episodes_per_session",
    "train.progress", "train.log_interval", "train.checkpoint_interval",
)


def _drop(node, keys, prefix: str = ""):
    if not isinstance(node, dict):
        return node
    out = {}
    for k, v in node.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if key not in keys:
            out[k] = _drop(v, keys, key)
    return out


def _flat(node, prefix: str = "") -> dict[str, str]:
    """``{dotted key: JSON value}`` of the leaves of a (canonical) config."""
    if isinstance(node, dict) and node:
        out = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: json.dumps(node, sort_keys=True)}


def _canonical(node) -> str:
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if v is not None}
        return x

    return json.dumps(strip(node), sort_keys=True)


def _read_curve(path: Path) -> dict[str, np.ndarray]:
    """The training curve of ``metrics.csv``: ``episodes`` (the learner's own: a learner that
    plays demonstrations logs ``demo_episodes``, which are not counted), ``mean_return`` and
    ``success_rate`` of its own episodes; rows without any of its own episodes are left out."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for k in ("episodes", "mean_return", "success_rate"):
        try:
            out[k] = np.array([float(r[k]) for r in rows])
        except (KeyError, ValueError):
            return {}
    try:
        out["episodes"] = out["episodes"] - np.array([float(r.get("demo_episodes") or 0) for r in rows])
    except ValueError:
        return {}
    keep = np.isfinite(out["success_rate"]) & np.isfinite(out["mean_return"])
    return {k: v[keep] for k, v in out.items()}


def _run_dirs(root: Path) -> list[Path]:
    """Dirs holding a run: the ``config.yaml`` that dbelief.cli.train writes, or Hydra's ``.hydra``
    (present from the start, so a run that crashed early is still found)."""
    dirs = {p.parent for p in root.rglob("config.yaml") if p.parent.name != ".hydra"}
    dirs |= {p.parent for p in root.rglob(".hydra") if p.is_dir()}
    return sorted(dirs)


def _load_config(d: Path) -> dict | None:
    for p in (d / "config.yaml", d / ".hydra" / "config.yaml"):
        if p.is_file():
            try:
                return yaml.safe_load(p.read_text()) or {}
            except yaml.YAMLError:
                return None
    return None


def collect_runs(paths, eval_file: str = "eval.json") -> tuple[list[Run], list[str]]:
    """All runs under ``paths`` and a list of problems (failed, missing, unreadable runs).
    ``eval_file``: the evaluation each run is reported by (``reeval.json``: the one
    ``python -m dbelief.evaluate`` wrote)."""
    runs, problems = [], []
    for root in map(Path, paths):
        if not root.is_dir():
            problems.append(f"{root}: not a directory")
            continue
        found = 0
        for d in _run_dirs(root):
            cfg = _load_config(d)
            if cfg is None:
                problems.append(f"{d}: unreadable config")
                continue
            found += 1
            run = Run(d, cfg)
            ev = d / eval_file
            if not ev.is_file():
                run.problem = f"no {eval_file} (failed or still running)"
            else:
                try:
                    run.eval = json.loads(ev.read_text())
                    float(run.eval["mean_return"]), float(run.eval["success_rate"])
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                    run.problem = f"{eval_file} is half-written or malformed ({type(e).__name__})"
                    run.eval = None
            if (d / "metrics.csv").is_file():
                run.curve = _read_curve(d / "metrics.csv")
            runs.append(run)
        expected = _expected_jobs(root)
        if expected is not None and found < expected:
            problems.append(f"{root}: {expected - found} of {expected} sweep runs are missing")
        if found == 0:
            problems.append(f"{root}: no runs found")
    for r in runs:
        if r.problem:
            problems.append(f"{r.path}: {r.problem}")
    return runs, problems


def _expected_jobs(root: Path) -> int | None:
    """Number of jobs of a basic Hydra grid sweep, from its ``multirun.yaml``."""
    p = root / "multirun.yaml"
    if not p.is_file():
        return None
    try:
        task = yaml.safe_load(p.read_text())["hydra"]["overrides"]["task"]
    except (yaml.YAMLError, KeyError, TypeError):
        return None
    n = 1
    for override in task:
        _, _, value = str(override).partition("=")
        if any(c in value for c in "()[]{}"):  # range/interval/choice syntax: not counted here
            return None
        n *= len(value.split(","))
    return n


def _sem(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def _half_final(curve: dict[str, np.ndarray]) -> float:
    """Training episodes until the interval success rate first reaches half its final value."""
    if not curve or len(curve["episodes"]) == 0:
        return float("nan")
    s, e = curve["success_rate"], curve["episodes"]
    final = s[-1]
    if final <= 0:
        return float("nan")
    return float(e[np.argmax(s >= final / 2)])


def _labels(members: list[Run]) -> dict[str, str]:
    """For the settings among ``members`` (runs of one method and learner), the keys and values
    that tell each apart from the others: ``{setting: "train.episodes=20000 ..."}``, empty
    where there is only one setting."""
    flats = {r.setting(): _flat(json.loads(r.setting())) for r in members}
    if len(flats) < 2:
        return dict.fromkeys(flats, "")
    keys = sorted(set().union(*flats.values()))
    differ = [k for k in keys if len({f.get(k) for f in flats.values()}) > 1]
    return {s: " ".join(f"{k}={f.get(k, 'absent')}" for k in differ) for s, f in flats.items()}


def summarize_groups(runs: list[Run]) -> tuple[list[dict], dict, list[str]]:
    """Rows of the table (one per method, learner and setting: runs with another config are
    another experiment, never left out nor averaged in), the runs of each row, and problems.

    A seed that occurs twice in one group (the same config run twice) is counted once, and
    named in the problems: two copies of one run are not two samples.
    """
    by_learner: dict[tuple, list[Run]] = defaultdict(list)
    for r in runs:
        if r.eval is not None:
            by_learner[r.key].append(r)
    rows, sound, problems = [], {}, []
    for key in sorted(by_learner):
        labels = _labels(by_learner[key])
        groups: dict[str, list[Run]] = defaultdict(list)
        for r in sorted(by_learner[key], key=lambda r: str(r.path)):
            groups[r.setting()].append(r)
        for setting in sorted(groups, key=lambda s: labels[s]):
            label = labels[setting]
            name = "/".join(key) + (f" [{label}]" if label else "")
            members, seen, duplicates = [], {}, []
            for r in groups[setting]:
                if r.seed in seen:
                    duplicates.append(r)
                else:
                    seen[r.seed] = r
                    members.append(r)
            for r in duplicates:
                same = "the same" if r.eval == seen[r.seed].eval else "a DIFFERENT"
                problems.append(
                    f"DUPLICATE SEED: {name}: seed {r.seed} ran twice with the same config, "
                    f"{same} eval.json; counted once ({seen[r.seed].path}), not {r.path}"
                )
            sound[(*key, label)] = members
            ret = np.array([r.eval["mean_return"] for r in members], dtype=float)
            suc = np.array([r.eval["success_rate"] for r in members], dtype=float)
            half = np.array([_half_final(r.curve) for r in members], dtype=float)
            # How the greedy episodes ended (evaluations from before these keys: n/a).
            ends = {k: np.array([r.eval.get(k, math.nan) for r in members], dtype=float)
                    for k in ("crash_rate", "timeout_rate", "mean_length")}
            config = json.loads(setting)
            rows.append({
                "filter": key[0], "method": key[1], "learner": key[2], "config": label, "seeds": len(members),
                "duplicates": len(duplicates),
                "seed_list": " ".join(str(r.seed) for r in sorted(members, key=lambda r: str(r.seed))),
                "train_episodes": config.get("train", {}).get("episodes"),
                "mean_return": float(ret.mean()), "return_sem": _sem(ret),
                "success_rate": float(suc.mean()), "success_sem": _sem(suc),
                **{k: float(v.mean()) for k, v in ends.items()},
                "episodes_to_half_final": float(np.nanmean(half)) if np.isfinite(half).any() else float("nan"),
            })
    return rows, sound, problems


def _fmt(x: float, nd: int = 2) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def markdown_table(rows: list[dict]) -> str:
    lines = [
        "| filter | method | learner | config | seeds | mean return ± SEM | success rate ± SEM | crash / time-out | mean length | episodes to half final success |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" (+{r['duplicates']} DUPLICATE)" if r["duplicates"] else "")
        config = f"`{r['config']}`" if r["config"] else ""
        lines.append(
            f"| {r['filter']} | {r['method']} | {r['learner']} | {config} | {seeds} | {_fmt(r['mean_return'])} ± {_fmt(r['return_sem'])} "
            f"| {_fmt(100 * r['success_rate'], 1)} % ± {_fmt(100 * r['success_sem'], 1)} "
            f"| {_fmt(100 * r['crash_rate'], 1)} % / {_fmt(100 * r['timeout_rate'], 1)} % | {_fmt(r['mean_length'], 1)} "
            f"| {_fmt(r['episodes_to_half_final'], 0)} |"
        )
    return "\n".join(lines)


_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def plot_curves(sound: dict, path: Path) -> dict[str, tuple[float, float]]:
    """Draw the learning curves of each row's runs into ``path``; returns the y limits of the
    two panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    rows = [(key, members) for key, members in sorted(sound.items())
            if any(r.curve and len(r.curve["episodes"]) for r in members)]
    # Past ten lines the default colour cycle repeats: one colour each from a larger map,
    # and a dash pattern per group of ten, so that no two lines look alike.
    cmap = plt.get_cmap("tab20" if len(rows) > 10 else "tab10")
    for i, ((filt, method, learner, label), members) in enumerate(rows):
        # A planner (train.episodes=0) has no training curve: it has nothing to plot.
        curves = [r.curve for r in members if r.curve and len(r.curve["episodes"])]
        # A marker of its own, at points staggered from the other lines' (markevery's start),
        # so that two rows with the same curve still show both.
        style = {"color": cmap(i % cmap.N), "linestyle": ("-", "--", ":")[(i // cmap.N) % 3],
                 "marker": _MARKERS[i % len(_MARKERS)], "ms": 4, "markevery": (i % 6 * 2, 12)}
        end = min(c["episodes"][-1] for c in curves)
        grid = np.linspace(min(c["episodes"][0] for c in curves), end, 60)
        for ax, k in zip(axes, ("success_rate", "mean_return")):
            ys = np.stack([np.interp(grid, c["episodes"], c[k]) for c in curves])
            mean = ys.mean(0)
            band = ys.std(0, ddof=1) / math.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(mean)
            name = f"{filt}/{method}/{learner}" + (f" [{label}]" if label else "")
            ax.plot(grid, mean, label=f"{name} (n={len(ys)})", **style)
            ax.fill_between(grid, mean - band, mean + band, color=style["color"], alpha=0.2)
    for ax, title in zip(axes, ("success rate", "mean return")):
        ax.set_xlabel("training episodes (the learner's own; demonstrations not counted)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    # A rate: the whole range, so that an all-zero curve reads as 0 %, not as noise around it.
    axes[0].set_ylim(-0.02, 1.02)
    handles, names = axes[0].get_legend_handles_labels()
    if handles:
        # Below the panels, one line per row, so that long config labels cover no curve.
        height = 4.5 + 0.17 * len(names)
        fig.set_size_inches(12, height)
        fig.legend(handles, names, loc="lower left", fontsize=7, frameon=False)
        fig.tight_layout(rect=(0, (0.2 + 0.17 * len(names)) / height, 1, 1))
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    limits = {"success_rate": axes[0].get_ylim(), "mean_return": axes[1].get_ylim()}
    plt.close(fig)
    return limits


def write_report(paths, out_dir=None, eval_file: str = "eval.json") -> dict:
    """Write report.md, report.csv and learning_curves.png; return paths, rows and problems."""
    paths = [Path(p) for p in paths]
    runs, problems = collect_runs(paths, eval_file)
    rows, sound, mixed = summarize_groups(runs)
    problems += mixed
    if not rows:
        raise UsageError(
            "no complete runs under " + ", ".join(map(str, paths))
            + ("\n  " + "\n  ".join(problems) if problems else "")
        )
    out = Path(out_dir) if out_dir else paths[0]
    out.mkdir(parents=True, exist_ok=True)
    fields = list(rows[0])
    with open(out / "report.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    md = ["# dbelief report", "", "Sources: " + ", ".join(f"`{p}`" for p in paths), "",
          markdown_table(rows), ""]
    if problems:
        md += ["## Problems", ""] + [f"- {p}" for p in problems] + [""]
    trained = {key for key, members in sound.items() if any(_has_curve(r) for r in members)}
    untrained = sorted("/".join(key[:3]) + (f" [{key[3]}]" if key[3] else "")
                       for key in sound if key not in trained)
    limits = None
    if trained:
        md += ["![learning curves](learning_curves.png)", ""]
        limits = plot_curves(sound, out / "learning_curves.png")
    else:
        # A picture with empty axes says nothing; the report says why there is none.
        (out / "learning_curves.png").unlink(missing_ok=True)
    if untrained:
        md += [f"No training curves: planners (no training, train.episodes=0): {', '.join(untrained)}.", ""]
    (out / "report.md").write_text("\n".join(md))
    return {"dir": out, "rows": rows, "problems": problems, "limits": limits}


def _has_curve(run: Run) -> bool:
    return bool(run.curve) and len(run.curve.get("episodes", ())) > 0


def _data_uri(path: Path, mime: str) -> str:
    import base64

    return f"data:{mime};base64,{base64.b64encode(Path(path).read_bytes()).decode()}"


def best_runs(paths, eval_file: str = "eval.json") -> dict[tuple, Run]:
    """The best run of each row (config) of the report: the highest success rate, then the
    highest mean return, then the lowest seed."""
    runs, _ = collect_runs([Path(p) for p in paths], eval_file)
    _, sound, _ = summarize_groups(runs)
    return {key: max(members, key=lambda r: (r.eval["success_rate"], r.eval["mean_return"],
                                             -(r.seed if isinstance(r.seed, int) else 0)))
            for key, members in sound.items()}


def render_gif(run: Path, out: Path, steps: int = 60) -> Path:
    """``python -m dbelief.render render.run=RUN`` (the run's own policy and belief) into
    ``out``, in a subprocess (the report imports no other command); returns its GIF."""
    import subprocess

    done = subprocess.run([sys.executable, "-m", "dbelief.render", f"render.run={run}",
                           f"render.out_dir={out}", f"render.steps={steps}", "render.dpi=70",
                           f"hydra.run.dir={out}"], capture_output=True, text=True)
    if done.returncode != 0:
        raise UsageError(f"--html: rendering {run} failed: {done.stderr.strip().splitlines()[-1:]}")
    return out / "render.gif"


def write_html(result: dict, paths, eval_file: str = "eval.json", steps: int = 60) -> Path:
    """``report.html`` beside ``report.md``: one self-contained page (no file beside it is
    read) with the table, the learning curves and, for each row, the belief GIF of its best
    run (:func:`best_runs`, rendered by :func:`render_gif`), embedded as data URIs."""
    import html
    import tempfile

    out = result["dir"]
    head = ["filter", "method", "learner", "config", "seeds", "mean return ± SEM", "success rate ± SEM",
            "crash / time-out", "mean length"]
    body = []
    for r in result["rows"]:
        cells = [r["filter"], r["method"], r["learner"], r["config"] or "", r["seeds"],
                 f"{_fmt(r['mean_return'])} ± {_fmt(r['return_sem'])}",
                 f"{_fmt(100 * r['success_rate'], 1)} % ± {_fmt(100 * r['success_sem'], 1)}",
                 f"{_fmt(100 * r['crash_rate'], 1)} % / {_fmt(100 * r['timeout_rate'], 1)} %",
                 _fmt(r["mean_length"], 1)]
        body.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>")
    parts = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>dbelief report</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:1700px}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:3px 8px;font-size:13px}img{max-width:100%}</style>",
             "</head><body>", "<h1>dbelief report</h1>",
             "<p>Sources: " + ", ".join(f"<code>{html.escape(str(p))}</code>" for p in paths) + "</p>",
             "<table id='results'><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>", *body, "</table>"]
    if result["problems"]:
        parts += ["<h2>Problems</h2><ul>"] + [f"<li>{html.escape(p)}</li>" for p in result["problems"]] + ["</ul>"]
    curves = out / "learning_curves.png"
    parts.append("<h2>Learning curves</h2>")
    if curves.is_file():
        parts.append(f"<img id='curves' alt='learning curves' src='{_data_uri(curves, 'image/png')}'>")
    else:
        parts.append("<p>No training curves: planners (no training).</p>")
    parts.append("<h2>Beliefs along an episode: the best run of each row</h2>")
    with tempfile.TemporaryDirectory() as tmp:
        for i, (key, run) in enumerate(sorted(best_runs(paths, eval_file).items())):
            name = "/".join(key[:3]) + (f" [{key[3]}]" if key[3] else "")
            if not (run.path / "checkpoint.pt").is_file():
                parts.append(f"<p>{html.escape(name)}: {html.escape(str(run.path))} has no checkpoint to render</p>")
                continue
            gif = render_gif(run.path, Path(tmp) / str(i), steps)
            parts += [f"<h3>{html.escape(name)}: <code>{html.escape(run.path.name)}</code> "
                      f"(seed {run.seed}, success {100 * run.eval['success_rate']:.1f} %)</h3>",
                      f"<img class='belief' alt='beliefs of {html.escape(name)}' src='{_data_uri(gif, 'image/gif')}'>"]
    # Lets a headless browser report how many pictures decoded (the tests read it back).
    parts.append("<script>window.addEventListener('load',()=>{document.body.dataset.imagesLoaded="
                 "[...document.images].filter(i=>i.complete&&i.naturalWidth>0).length;});</script>")
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts))
    return path


def _value(flat: dict[str, str], key: str):
    raw = flat.get(key)
    return None if raw is None else json.loads(raw)


def _against_points(runs: list[Run], key: str, measures) -> list[dict]:
    """One point per (line, value of ``key``): ``measures(run)`` gives ``{name: value}`` per run;
    the runs of one point share every setting but the seed. A line is the filter, method,
    learner and the other keys whose values differ between the runs."""
    flats = {id(r): _flat(json.loads(r.setting())) for r in runs}
    keys = sorted(set().union(*flats.values())) if flats else []
    differ = [k for k in keys if k != key and len({f.get(k) for f in flats.values()}) > 1
              and not k.startswith(("method.", "filter.", "learner."))]
    # A method's/filter's/learner's own keys differ with its name, which the line names already;
    # of those only the ones that vary within one name are kept.
    for k in keys:
        if k != key and k.startswith(("method.", "filter.", "learner.")) and k not in differ:
            group = k.split(".")[0]
            by_name: dict[str, set] = defaultdict(set)
            for f in flats.values():
                by_name[f.get(f"{group}.name")].add(f.get(k))
            if any(len(v) > 1 for v in by_name.values()):
                differ.append(k)
    cells: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    seeds: dict[tuple, set] = defaultdict(set)
    for r in runs:
        f = flats[id(r)]
        x = _value(f, key)
        if x is None:
            continue
        rest = " ".join(f"{k}={f.get(k, 'absent')}" for k in sorted(differ))
        for name, v in measures(r).items():
            cell = (name, rest, x)
            if r.seed in seeds[cell]:
                continue   # a seed run twice counts once (write_report names it)
            seeds[cell].add(r.seed)
            cells[cell]["v"].append(v)
    points = []
    for (name, rest, x), d in sorted(cells.items(), key=lambda t: (t[0][0], t[0][1], t[0][2])):
        v = np.array(d["v"], dtype=float)
        points.append({"line": name + (f" [{rest}]" if rest else ""), key: x, "seeds": len(v),
                       "mean": float(v.mean()), "sem": _sem(v)})
    return points


def write_against(paths, key: str, out_dir=None, eval_file: str = "eval.json") -> dict:
    """Write ``against_<key>.csv`` and ``.png``: each measure against the config value ``key``
    (see the module docstring). Training runs give ``success_rate`` and ``mean_return``, belief
    evaluations (dirs with ``belief_eval.json``) the NLL of each ``filter/method``."""
    paths = [Path(p) for p in paths]
    runs, problems = collect_runs(paths, eval_file)
    train = [r for r in runs if r.eval is not None]
    beliefs = []
    for root in paths:
        for p in sorted(root.rglob("belief_eval.json")):
            cfg = _load_config(p.parent)
            if cfg is None:
                problems.append(f"{p.parent}: unreadable config")
                continue
            try:
                run = Run(p.parent, cfg, eval=json.loads(p.read_text()))
                {k: float(v["nll"]) for k, v in run.eval.items()}
            except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
                problems.append(f"{p}: half-written or malformed ({type(e).__name__})")
                continue
            beliefs.append(run)
    panels = {}
    if train:
        prefix = lambda r: "/".join(r.key)
        panels["success rate"] = _against_points(train, key, lambda r: {prefix(r): r.eval["success_rate"]})
        panels["mean return"] = _against_points(train, key, lambda r: {prefix(r): r.eval["mean_return"]})
    if beliefs:
        panels["belief NLL (nats/step)"] = _against_points(
            beliefs, key, lambda r: {k: float(v["nll"]) for k, v in r.eval.items()})
    panels = {k: v for k, v in panels.items() if v}
    if not panels:
        raise UsageError(f"no complete run under {', '.join(map(str, paths))} "
                         f"has the config key {key!r}")
    out = Path(out_dir) if out_dir else paths[0]
    out.mkdir(parents=True, exist_ok=True)
    stem = "against_" + key.replace("/", "_")
    with open(out / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["measure", "line", key, "seeds", "mean", "sem"])
        w.writeheader()
        for measure, points in panels.items():
            w.writerows({"measure": measure, **p} for p in points)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.8), squeeze=False)
    for ax, (measure, points) in zip(axes[0], panels.items()):
        lines: dict[str, list[dict]] = defaultdict(list)
        for p in points:
            lines[p["line"]].append(p)
        # Lines of one filter/method that are the same curve (a key that method does not read,
        # e.g. r for `normal`) are drawn once, under the bare name.
        same: dict[tuple, list[str]] = defaultdict(list)
        for name, pts in lines.items():
            same[(name.split(" [")[0], tuple((p[key], p["mean"]) for p in pts))].append(name)
        lines = {(names[0] if len(names) == 1 else base): lines[names[0]]
                 for (base, _), names in same.items()}
        from matplotlib.transforms import offset_copy

        for j, (name, pts) in enumerate(lines.items()):
            xs = [p[key] for p in pts]
            numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
            pos = xs if numeric else [str(x) for x in xs]
            # Lines at the same values would hide each other: each is shifted a few points
            # sideways (whatever the axis scale) and has a marker of its own.
            shift = offset_copy(ax.transData, fig=fig, x=3.0 * (j - (len(lines) - 1) / 2), units="points")
            ax.errorbar(pos, [p["mean"] for p in pts], yerr=[0 if math.isnan(p["sem"]) else p["sem"] for p in pts],
                        marker=_MARKERS[j % len(_MARKERS)], ms=4, capsize=3, label=name, transform=shift)
        ax.set_xlabel(key)
        ax.set_title(measure)
        ax.grid(alpha=0.3)
        if measure == "success rate":
            ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"{stem}.png", dpi=110)
    plt.close(fig)
    return {"dir": out, "csv": out / f"{stem}.csv", "png": out / f"{stem}.png", "panels": panels,
            "problems": problems}


def main(argv=None) -> int:
    """``python -m dbelief.report PATH ...``: returns 0; a user's mistake is one line on stderr
    and exit status 1."""
    return run_command(lambda: _main(argv), "dbelief.report")


def _main(argv) -> int:
    parser = ArgumentParser(prog="python -m dbelief.report", description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", help="sweep or run dirs (searched recursively)")
    parser.add_argument("--out", default=None, help="where to write the report (default: the first path)")
    parser.add_argument("--against", default=None, metavar="KEY",
                        help="also plot the results against this dotted config key (e.g. method.revision.beta)")
    parser.add_argument("--eval-file", default="eval.json", metavar="NAME",
                        help="the evaluation file of each run (reeval.json: from python -m dbelief.evaluate)")
    parser.add_argument("--html", action="store_true",
                        help="also write report.html: one self-contained page with the table, the curves "
                             "and the belief GIF of each row's best run (rendered, embedded)")
    args = parser.parse_args(argv)
    if "/" in args.eval_file or not args.eval_file.endswith(".json"):
        parser.error(f"--eval-file must be a .json file name in each run dir, got {args.eval_file!r}")
    if args.against:
        against = write_against(args.paths, args.against, args.out, args.eval_file)
        print(f"{args.against}: wrote {against['csv']} and {against['png']}")
        if not any(_run_dirs(Path(p)) and list(Path(p).rglob(args.eval_file)) for p in args.paths):
            return 0   # a belief_eval sweep: no training report to write
    result = write_report(args.paths, args.out, args.eval_file)
    print(markdown_table(result["rows"]))
    for p in result["problems"]:
        print(f"warning: {p}", file=sys.stderr)
    print(f"report written to {result['dir'] / 'report.md'}")
    if args.html:
        print(f"html report written to {write_html(result, args.paths, args.eval_file)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
