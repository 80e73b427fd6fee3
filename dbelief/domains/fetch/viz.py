"""Pictures of the fetch map and of beliefs over it (matplotlib, off-screen).

A *frame* is one step of one episode: the true cell and heading, whether the object is held, the
belief (the three marginals of §3/§3b, and the joint over free cells for the exact filter of
§3c), the action that led there and its reward. :func:`draw_frames` turns a list of frames into
RGB arrays; several lists (methods or filters run on the same seed) are drawn side by side.
:func:`save_strip` writes a PNG grid (a row a step, the methods side by side), :func:`save_gif`
an animated GIF.

The belief over cells shown for a factored belief is ``b_x ⊗ b_y`` restricted to the free cells
and renormalized, which is what a policy that trusts the factored belief would believe about
its cell.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dbelief.domains.fetch.grid import ACTIONS, ATTRIBUTES, FetchMap

__all__ = ["Frame", "cell_belief", "joint_on_grid", "draw_frames", "save_strip", "save_gif", "strip_steps", "ansi",
           "map_image", "knowledge_rgb", "save_knowledge_png", "area_tints"]

# Area tints: rooms in turn, the corridor (area "c"), the hall; then walls.
_ROOM_RGB = ((0.98, 0.85, 0.90), (0.99, 0.95, 0.75), (0.90, 0.85, 0.98), (0.99, 0.88, 0.78),
             (0.80, 0.95, 0.95))
_CORRIDOR_RGB = (0.80, 0.88, 0.98)
_HALL_RGB = (0.85, 0.95, 0.85)
_WALL_RGB = (0.25, 0.25, 0.25)


def area_tints(fetch_map: FetchMap) -> np.ndarray:
    """``(n_areas, 3)``: the tint of each area, in index order: the hall and the corridor (area
    ``c``) their own, the rooms the room tints in turn (the default map: pink room1, blue
    corridor, yellow room2, green hall)."""
    out, rooms = [], 0
    for a in fetch_map.areas:
        if a == fetch_map.hall:
            out.append(_HALL_RGB)
        elif a == "c":
            out.append(_CORRIDOR_RGB)
        else:
            out.append(_ROOM_RGB[rooms % len(_ROOM_RGB)])
            rooms += 1
    return np.asarray(out)
_ARROW = ("^", ">", "v", "<")


@dataclass
class Frame:
    """One drawn step.

    Args:
        cell: the true ``(x, y)``.
        heading: 0..3 (N, E, S, W).
        holding: whether the object is held.
        belief: ``{"x": (13,), "y": (13,), "l": (4,)}`` marginals (tensors or arrays).
        joint: optional ``(rows, cols)`` belief over cells (the exact filter's), else derived.
        action: the action that led to this step (``None`` at reset).
        reward: its reward.
        label: a title, e.g. ``"projected/normal"``.
    """

    cell: tuple[int, int]
    heading: int
    holding: bool
    belief: dict
    joint: np.ndarray | None = None
    action: int | None = None
    reward: float = 0.0
    label: str = ""


def _np(t) -> np.ndarray:
    if isinstance(t, torch.Tensor):
        return t.detach().to("cpu", torch.float64).numpy()
    return np.asarray(t, dtype=np.float64)


def cell_belief(fetch_map: FetchMap, b_x, b_y) -> np.ndarray:
    """``b_x ⊗ b_y`` on the map's free cells, renormalized; ``(rows, cols)``, 0 on walls."""
    free = np.array([[fetch_map.is_free(x, y) for y in range(fetch_map.shape[1])]
                     for x in range(fetch_map.shape[0])], dtype=np.float64)
    joint = np.outer(_np(b_x), _np(b_y)) * free
    total = joint.sum()
    return joint / total if total > 0 else free / free.sum()


def joint_on_grid(fetch_map: FetchMap, joint) -> np.ndarray:
    """A joint belief ``(N,)`` over the map's free cells (in ``fetch_map.free_cells`` order,
    the exact filter's, model §3c) as ``(rows, cols)``, 0 on walls."""
    joint = _np(joint).reshape(-1)
    cells = fetch_map.free_cells
    if joint.shape[0] != len(cells):
        raise ValueError(f"joint has {joint.shape[0]} entries; the map has {len(cells)} free cells")
    grid = np.zeros(fetch_map.shape)
    for (x, y), p in zip(cells, joint):
        grid[x, y] = p
    return grid


def _map_rgb(fetch_map: FetchMap) -> np.ndarray:
    rows, cols = fetch_map.shape
    img = np.empty((rows, cols, 3))
    tints = area_tints(fetch_map)
    for x in range(rows):
        for y in range(cols):
            img[x, y] = tints[fetch_map.area_of(x, y)] if fetch_map.is_free(x, y) else _WALL_RGB
    return img


#: The figure width per method (inches) and the width a frame may reach (inches at the
#: render's dpi): a frame of several methods side by side stays readable at 1,600 px.
PANEL_WIDTH_IN = 4.4
MAX_WIDTH_IN = 16.0


def _legend_handles(fetch_map: FetchMap):
    """The legend's entries: the belief, the marginals' true value, the target, the object, the
    robot, and the area tints by name."""
    import matplotlib.colors as mcolors
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = {fetch_map.hall: "hall", "c": "corridor"}
    handles = [
        Patch(color=mcolors.to_rgb("tab:purple"), alpha=0.7, label="belief over cells"),
        Patch(color="tab:orange", label="true value (bars)"),
        Patch(color="tab:gray", label="other values (bars)"),
        Line2D([], [], marker="s", ls="", ms=8, mfc="none", mec="red", mew=2, label="target"),
        Line2D([], [], marker="o", ls="", ms=7, color="blue", label="object"),
        Line2D([], [], marker=">", ls="", ms=8, color="black", label="robot (heading)"),
    ]
    for a, tint in zip(fetch_map.areas, area_tints(fetch_map)):
        handles.append(Patch(facecolor=tint, edgecolor="0.5", label=f"area {a}" + (
            f" ({names[a]})" if a in names else "")))
    handles.append(Patch(facecolor=_WALL_RGB, label="wall"))
    return handles


def _draw_one(fig, gs_cell, fetch_map: FetchMap, fr: Frame) -> None:
    """One method at one step: the map with the belief over cells (left), the three marginals
    as bars with labelled axes (right)."""
    import matplotlib.colors as mcolors
    from matplotlib.gridspec import GridSpecFromSubplotSpec

    cell = GridSpecFromSubplotSpec(3, 2, subplot_spec=gs_cell, width_ratios=[1.15, 1.0],
                                   wspace=0.35, hspace=0.9)
    ax = fig.add_subplot(cell[:, 0])
    ax.imshow(_map_rgb(fetch_map), interpolation="nearest")
    joint = fr.joint if fr.joint is not None else cell_belief(fetch_map, fr.belief["x"], fr.belief["y"])
    joint = _np(joint)
    peak = joint.max() if joint.max() > 0 else 1.0
    overlay = np.zeros(joint.shape + (4,))
    overlay[..., :3] = mcolors.to_rgb("tab:purple")
    overlay[..., 3] = 0.85 * joint / peak
    ax.imshow(overlay, interpolation="nearest")
    tx, ty = fetch_map.target
    ax.plot(ty, tx, marker="s", ms=8, mfc="none", mec="red", mew=2)
    if not fr.holding:
        ox, oy = fetch_map.object
        ax.plot(oy, ox, marker="o", ms=7, color="blue")
    x, y = fr.cell
    ax.plot(y, x, marker=_ARROW[fr.heading], ms=8, color="black" if not fr.holding else "blue")
    rows, cols = fetch_map.shape
    ax.set_xticks(range(0, cols, max(1, cols // 4)))
    ax.set_yticks(range(0, rows, max(1, rows // 4)))
    ax.tick_params(labelsize=6, length=2)
    ax.set_xlabel("y", fontsize=7, labelpad=1)
    ax.set_ylabel("x", fontsize=7, labelpad=1)
    act = "reset" if fr.action is None else ACTIONS[fr.action]
    ax.set_title(f"{fr.label}\n{act}, r = {fr.reward:+g}", fontsize=8)
    truth = {"x": fr.cell[0], "y": fr.cell[1], "l": fetch_map.area_of(*fr.cell)}
    for k, a in enumerate(ATTRIBUTES):
        bx = fig.add_subplot(cell[k, 1])
        b = _np(fr.belief[a])
        colors = ["tab:orange" if i == truth[a] else "tab:gray" for i in range(len(b))]
        bx.bar(range(len(b)), b, color=colors, width=0.85)
        bx.set_ylim(0, 1)
        bx.set_yticks([0, 0.5, 1])
        bx.set_yticklabels(["0", ".5", "1"])
        if a == "l":
            bx.set_xticks(range(len(b)))
            bx.set_xticklabels(list(fetch_map.areas)[:len(b)])
        else:
            bx.set_xticks(range(0, len(b), max(1, len(b) // 4)))
        bx.tick_params(labelsize=6, length=2, pad=1)
        bx.set_ylabel(f"b_{a}", fontsize=7, labelpad=1)
        bx.set_xlabel({"x": "x (row)", "y": "y (column)", "l": "l (area)"}[a], fontsize=6, labelpad=0)


def _step_figure(fetch_map: FetchMap, frames: Sequence[Frame], step: int, dpi: int):
    """The figure of one step: the methods side by side under one legend."""
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    n = len(frames)
    width = min(PANEL_WIDTH_IN * n, MAX_WIDTH_IN)
    fig = plt.figure(figsize=(width, 3.3), dpi=dpi)
    outer = GridSpec(1, n, figure=fig, left=0.05, right=0.98, top=0.72, bottom=0.12, wspace=0.25)
    for k, fr in enumerate(frames):
        _draw_one(fig, outer[k], fetch_map, fr)
    handles = _legend_handles(fetch_map)
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), max(4, int(width * 1.1))),
               fontsize=6.5, frameon=False, bbox_to_anchor=(0.5, 1.0), handlelength=1.2, columnspacing=1.0)
    fig.text(0.005, 0.02, f"step {step}", fontsize=8)
    return fig


def draw_frames(fetch_map: FetchMap, columns: Sequence[Sequence[Frame]], dpi: int = 100) -> list[np.ndarray]:
    """One RGB image ``(H, W, 3)`` uint8 per step; ``columns[k]`` is one episode (a method or a
    filter), drawn side by side, each titled with its frame's label (``filter/method``), under
    a legend (the belief, the true value, the target, the object, the robot, the area tints);
    the map and the marginals have labelled axes. The figure is :data:`PANEL_WIDTH_IN` inches
    a method, at most :data:`MAX_WIDTH_IN` (1,600 px at dpi 100). Shorter episodes repeat
    their last frame."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not columns or any(len(c) == 0 for c in columns):
        raise ValueError("draw_frames needs at least one non-empty episode")
    steps = max(len(c) for c in columns)
    images = []
    for t in range(steps):
        fig = _step_figure(fetch_map, [col[min(t, len(col) - 1)] for col in columns], t, dpi)
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    return images


def strip_steps(n_images: int, max_frames: int) -> list[int]:
    """The steps that the PNG shows: ``max_frames`` of them spread evenly over the episode,
    the first (the reset) and the last included; all of them for a shorter episode."""
    if n_images <= max_frames:
        return list(range(n_images))
    if max_frames == 1:
        return [0]
    return sorted({round(i * (n_images - 1) / (max_frames - 1)) for i in range(max_frames)})


def save_strip(images: Sequence[np.ndarray], path, max_frames: int = 12) -> Path:
    """A PNG grid: one row a step (:func:`strip_steps`: ``max_frames`` steps spread over the
    episode), the methods side by side in each row, as :func:`draw_frames` drew them (each
    row has its legend and its step number), so it is as wide as one frame."""
    from PIL import Image

    chosen = [images[i] for i in strip_steps(len(images), max_frames)]
    grid = np.concatenate(chosen, axis=0)
    path = Path(path)
    Image.fromarray(grid).save(path)
    return path


def save_gif(images: Sequence[np.ndarray], path, ms_per_frame: int = 300) -> Path:
    """An animated GIF, one image per step (with the PNG's legend and titles), looping."""
    from PIL import Image

    frames = [Image.fromarray(im) for im in images]
    path = Path(path)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=ms_per_frame, loop=0)
    return path


def knowledge_rgb(K, tints: np.ndarray) -> np.ndarray:
    """A knowledge ``K(x, y, l)`` ``(M_x, M_y, M_l)`` (model §3b) as an image ``(M_x, M_y, 3)``:
    each cell in the tint (``tints``, ``(M_l, 3)``, e.g. :func:`area_tints`) of its most likely
    area, faded toward the wall colour by ``P(wall) = 1 - Σ_l K`` (clipped to [0, 1]; the map's
    ``K`` gives its own picture)."""
    K = _np(K)
    wall = np.clip(1.0 - K.sum(-1), 0.0, 1.0)[..., None]
    area = np.asarray(tints)[K.argmax(-1)]
    return (1.0 - wall) * area + wall * np.asarray(_WALL_RGB)


def save_knowledge_png(path, fetch_map: FetchMap, K, title: str = "learned K") -> Path:
    """The map's ``K`` and ``K`` side by side (:func:`knowledge_rgb`) as a PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from dbelief.domains.fetch.projected import map_knowledge

    tints = area_tints(fetch_map)
    fig, axes = plt.subplots(1, 2, figsize=(7.2, 4.0))
    for ax, k, name in zip(axes, (map_knowledge(fetch_map), K), ("the map's K", title)):
        ax.imshow(knowledge_rgb(k, tints), interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    names = [fetch_map.areas[i] if i < len(fetch_map.areas) else str(i) for i in range(fetch_map.sizes[2])]
    handles = [Patch(color=tints[i], label=f"area {n}") for i, n in enumerate(names)]
    handles.append(Patch(color=_WALL_RGB, label="wall (P = 1)"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ansi(fetch_map: FetchMap, cell, heading: int, holding: bool) -> str:
    """The map as text: walls ``#``, areas by their letter, target ``T``, object ``O`` (until
    held), the robot as an arrow for its heading.

    Examples:
        >>> m = FetchMap(map=["1#2", "hhh"], areas="12h", hall="h", target=[0, 0], object=[0, 2])
        >>> print(ansi(m, (1, 1), 0, False))
        T#O
        h^h
    """
    rows, cols = fetch_map.shape
    lines = []
    for x in range(rows):
        line = []
        for y in range(cols):
            if (x, y) == tuple(cell):
                ch = _ARROW[heading]
            elif (x, y) == tuple(fetch_map.target):
                ch = "T"
            elif (x, y) == tuple(fetch_map.object) and not holding:
                ch = "O"
            else:
                ch = fetch_map.map[x][y]
            line.append(ch)
        lines.append("".join(line))
    return "\n".join(lines)


def map_image(fetch_map: FetchMap, cell, heading: int, holding: bool, scale: int = 16) -> np.ndarray:
    """The map as an ``(rows * scale, cols * scale, 3)`` uint8 image, drawn with numpy alone
    (cheap enough for every ``render()`` of an env): area tints, walls dark, the target framed
    in red, the object as a blue square until held, the robot as a triangle pointing along its
    heading (black, blue while holding)."""
    if not (isinstance(scale, int) and scale >= 4):
        raise ValueError(f"scale must be an integer >= 4, got {scale!r}")
    img = np.repeat(np.repeat(_map_rgb(fetch_map), scale, 0), scale, 1)
    s, q = scale, max(1, scale // 8)

    def box(x, y):
        return img[x * s:(x + 1) * s, y * s:(y + 1) * s]

    tgt = box(*fetch_map.target)
    for edge in (tgt[:q], tgt[-q:], tgt[:, :q], tgt[:, -q:]):
        edge[:] = (0.85, 0.1, 0.1)
    if not holding:
        box(*fetch_map.object)[s // 4: s - s // 4, s // 4: s - s // 4] = (0.1, 0.2, 0.9)
    # The robot: pixels (i, j) of its cell inside a triangle whose apex points along the heading;
    # the North triangle is rotated by ``heading`` quarter turns clockwise.
    i, j = np.mgrid[0:s, 0:s] + 0.5
    u, v = i / s, j / s
    tri = (u > 0.15) & (u < 0.85) & (np.abs(v - 0.5) < (u - 0.15) * 0.5)
    tri = np.rot90(tri, k=-int(heading))
    box(*cell)[tri] = (0.1, 0.2, 0.9) if holding else (0.0, 0.0, 0.0)
    return (img * 255).round().astype(np.uint8)
