"""Colour maps: viridis, inferno and the difference map (bwr) equal matplotlib's (every table entry, and the value
→ entry rule); grey-red is the field's own ramp (IAG-Net's figures: grey 190 → red)."""
from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest
from matplotlib import colormaps as mpl_colormaps
from matplotlib import colors as mpl_colors

from affviz.core import colormaps as cm

MATPLOTLIB_MAPS = ("viridis", "inferno")


@pytest.mark.parametrize("name", MATPLOTLIB_MAPS)
def test_every_entry_is_within_one_step_of_matplotlib(name):
    ours = cm.colorize(np.arange(256) / 255.0, name).astype(np.float64) / 255.0
    theirs = mpl_colormaps[name].resampled(256)(np.arange(256))[:, :3]
    assert ours.shape == (256, 3)
    assert np.abs(ours - theirs).max() <= 1 / 255


@pytest.mark.parametrize("name", MATPLOTLIB_MAPS)
def test_scores_pick_the_entry_matplotlib_picks(name):
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.random(5000), [0.0, 1.0, 0.5, 1 / 256, 255 / 256, 1 - 1e-9]])
    ours = cm.colorize(values, name).astype(np.float64) / 255.0
    theirs = mpl_colormaps[name](values)[:, :3]
    assert np.abs(ours - theirs).max() <= 1 / 255


def test_the_stored_tables_are_what_the_script_writes():
    script = runpy.run_path(str(Path(__file__).resolve().parents[1] / "scripts" / "make_colormap_tables.py"))
    assert set(script["MAPS"]) == set(MATPLOTLIB_MAPS) and set(cm.COLORMAPS) >= set(MATPLOTLIB_MAPS)
    for name in MATPLOTLIB_MAPS:
        np.testing.assert_array_equal(cm.colorize(np.arange(256) / 256, name), script["table"](name))
    assert script["DIVERGING"] == cm.DIVERGING_MAP == "bwr"
    np.testing.assert_array_equal(cm.diverging(np.arange(256) / 128 - 1), script["table"]("bwr"))


def test_the_difference_map_is_matplotlibs_blue_white_red():
    """prediction − GT in [-span, span] → bwr over [0, 1]: blue below 0, near-white at 0, red above."""
    rng = np.random.default_rng(0)
    diffs = np.concatenate([rng.uniform(-1, 1, 5000), [-1.0, 0.0, 1.0, -1e-9, 1e-9]])
    theirs = mpl_colormaps["bwr"]((diffs + 1) / 2)[:, :3]
    assert np.abs(cm.diverging(diffs).astype(np.float64) / 255.0 - theirs).max() <= 1 / 255
    for span in (0.25, 2.0):
        np.testing.assert_array_equal(cm.diverging(diffs * span, span=span), cm.diverging(diffs))
    low, zero, high = cm.diverging(np.array([-1.0, 0.0, 1.0])).astype(int)
    assert low[2] > low[0] + 50 and high[0] > high[2] + 50 and zero.min() >= 240
    bar = cm.colorbar("", width=256, height=2, diverging_map=True).astype(np.float64) / 255.0
    assert bar.shape == (2, 256, 3)
    assert np.abs(bar[0] - mpl_colormaps["bwr"](np.linspace(0, 1, 256))[:, :3]).max() <= 1 / 255
    assert cm.DIVERGING_MAP not in cm.COLORMAPS   # offered for differences only, not in the scores' list


def test_out_of_range_and_nan_are_clipped_to_the_ends():
    ends = cm.colorize(np.array([0.0, 1.0]), "viridis")
    got = cm.colorize(np.array([-3.0, np.nan, 7.0]), "viridis")
    np.testing.assert_array_equal(got, ends[[0, 0, 1]])


def test_value_range_and_colour_bar_follow_the_same_table():
    np.testing.assert_array_equal(cm.colorize(np.array([5.0, 10.0]), "inferno", vmin=5, vmax=10),
                                  cm.colorize(np.array([0.0, 1.0]), "inferno"))
    bar = cm.colorbar("viridis", width=256, height=2)
    np.testing.assert_array_equal(bar[0], cm.colorize(np.linspace(0, 1, 256), "viridis"))


def test_grey_red_is_the_fields_reference_ramp():
    np.testing.assert_array_equal(cm.colorize(np.array([0.0, 0.5, 1.0]), "grey-red"),
                                  [[190, 190, 190], [222, 95, 95], [255, 0, 0]])


def test_unknown_map_names_the_choices():
    with pytest.raises(ValueError, match="viridis"):
        cm.colorize(np.zeros(3), "jet")


def tab_colours(name: str) -> np.ndarray:
    """(N, 3) RGB 0..255 of one of matplotlib's listed qualitative maps."""
    cmap = mpl_colormaps[name]
    assert isinstance(cmap, mpl_colors.ListedColormap)
    return np.rint(np.asarray(cmap.colors, dtype=np.float64)[:, :3] * 255).astype(int)


def test_argmax_colours_are_matplotlibs_tab_colours():
    palette = {tuple(int(v) for v in rgb) for name in ("tab10", "tab20", "tab20b") for rgb in tab_colours(name)}
    assert all(tuple(int(v) for v in rgb) in palette for rgb in cm.CATEGORICAL)
