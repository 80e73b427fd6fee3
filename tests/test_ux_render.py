"""The render's pictures read (issue 22, item 7): a grid of steps × methods no wider than
1,600 px, a legend, labelled axes, ``filter/method`` titles; the GIF the same frames."""

import pytest
from PIL import Image

from dbelief.cli import render as render_cli
from dbelief.cli.render import render
from dbelief.domains.fetch import viz

from conftest import make_cfg


@pytest.mark.slow
def test_grid_titles_and_size(tmp_path, monkeypatch):
    drawn = {}
    draw = viz.draw_frames

    def spy(fetch_map, columns, dpi=100):
        drawn["labels"] = [col[0].label for col in columns]
        return draw(fetch_map, columns, dpi=dpi)

    monkeypatch.setattr(render_cli.viz, "draw_frames", spy)
    cfg = make_cfg(f"render.out_dir={tmp_path}", "render.steps=5", "render.strip_frames=3",
                   "render.methods=[normal,projected/proposed]", config="render")
    summaries = render(cfg, tmp_path)
    assert list(summaries) == ["normal", "projected/proposed"]  # the names as given
    assert drawn["labels"] == ["factored/normal", "projected/proposed"]  # the titles name the filter
    with Image.open(tmp_path / "render.gif") as gif:
        n, (w, h) = gif.n_frames, gif.size
    with Image.open(tmp_path / "render.png") as png:
        assert png.size == (w, 3 * h)  # three steps, one row each, the two methods in a row
    assert 800 <= w <= 1600 and h < w  # it was 4,608 x 288 for two methods
    assert n == 6


def test_wide_frames_stay_within_1600_px():
    assert viz.MAX_WIDTH_IN * 100 == 1600 and viz.PANEL_WIDTH_IN * 2 < viz.MAX_WIDTH_IN


def test_the_legend_names_every_mark(fetch_map):
    labels = [h.get_label() for h in viz._legend_handles(fetch_map)]
    for mark in ("belief over cells", "true value (bars)", "target", "object", "robot (heading)",
                 "area h (hall)", "area c (corridor)", "area 1", "area 2", "wall"):
        assert mark in labels


@pytest.mark.parametrize("n, k, steps", [(31, 4, [0, 10, 20, 30]), (3, 8, [0, 1, 2]), (10, 1, [0])])
def test_strip_steps_spread_over_the_episode(n, k, steps):
    assert viz.strip_steps(n, k) == steps


def test_marginals_have_ticks_and_labels(fetch_map):
    import matplotlib

    matplotlib.use("Agg")
    import torch

    frame = viz.Frame(cell=(8, 3), heading=1, holding=False, label="factored/normal",
                      belief={"x": torch.full((13,), 1 / 13), "y": torch.full((13,), 1 / 13),
                              "l": torch.full((4,), 0.25)})
    fig = viz._step_figure(fetch_map, [frame], 0, dpi=40)
    axes = fig.get_axes()
    bars = [ax for ax in axes if ax.get_ylabel().startswith("b_")]
    assert [ax.get_ylabel() for ax in bars] == ["b_x", "b_y", "b_l"]
    assert all(len(ax.get_yticks()) == 3 and len(ax.get_xticks()) > 1 for ax in bars)
    assert [t.get_text() for t in bars[2].get_xticklabels()] == list(fetch_map.areas)
    assert axes[0].get_title().startswith("factored/normal")
    import matplotlib.pyplot as plt

    plt.close(fig)
