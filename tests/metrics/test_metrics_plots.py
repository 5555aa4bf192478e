"""metrics.plots: the figures have their panels and data, and render to real PNG images."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread

from metrics.plots import error_map_figure, fig11_figure, figure_to_png_bytes, xy_figure

DISTANCE_M = np.linspace(0.2, 4.0, 20)


def system(gain: float) -> pd.DataFrame:
    t_us = np.minimum(1000.0, 300.0 / gain * DISTANCE_M**2)
    return pd.DataFrame(
        {
            "distance_m": DISTANCE_M[::-1],  # any row order
            "mean_error_m": (0.001 + 0.0005 * DISTANCE_M**2 / gain)[::-1],
            "std_m": (0.0005 * DISTANCE_M)[::-1],
            "amplitude_dn": (800.0 / DISTANCE_M**2 * t_us / 1000.0)[::-1],
            "integration_time_us": t_us[::-1],
            "energy_per_frame_j": (1.0 * 8 * t_us * 1e-6)[::-1],  # 1 W, 8 samples
        }
    )


def decode(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return imread(io.BytesIO(png), format="png")


def assert_not_blank(image: np.ndarray) -> None:
    rgb = image[..., :3]
    non_white = np.mean(np.any(rgb < 0.98, axis=-1))
    assert non_white > 0.02, non_white
    colours = np.unique((rgb * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 20


def test_fig11_has_four_panels_one_curve_per_system_and_renders():
    systems = {"flood": system(1.0), "spots": system(3.4), "spots x2": system(6.8)}
    fig = fig11_figure(systems, title="flood vs spots")
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 4
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == [
        "(a) depth error",
        "(b) amplitude",
        "(c) integration time",
        "(d) energy per frame",
    ]
    for ax in fig.axes:
        assert len(ax.get_lines()) == 3
        assert ax.get_xlabel() == "distance (m)"
    # the error panel holds |mean| in mm, sorted by distance, and one std band per system
    x, y = fig.axes[0].get_lines()[1].get_data()
    np.testing.assert_allclose(x, DISTANCE_M)
    np.testing.assert_allclose(y, 1e3 * (0.001 + 0.0005 * DISTANCE_M**2 / 3.4))
    assert len(fig.axes[0].collections) == 3
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == list(systems)
    assert fig.axes[3].get_ylabel() == "energy per frame (mJ)"  # peak 8 mJ
    png = figure_to_png_bytes(fig, dpi=50)
    image = decode(png)
    assert image.shape[:2] == (375, 500)  # 10 x 7.5 in at 50 dpi
    assert_not_blank(image)


def test_fig11_tolerates_nan_and_rejects_missing_columns():
    df = system(1.0)
    df.loc[3:5, ["mean_error_m", "std_m"]] = np.nan
    assert_not_blank(decode(figure_to_png_bytes(fig11_figure({"flood": df}), dpi=40)))
    with pytest.raises(ValueError, match=r"systems\['flood'\] lacks column\(s\) \['std_m'\]"):
        fig11_figure({"flood": df.drop(columns="std_m")})
    with pytest.raises(ValueError, match="non-empty dict"):
        fig11_figure({})
    with pytest.raises(ValueError, match="must be a pandas DataFrame"):
        fig11_figure({"flood": df.to_numpy()})


def test_fig11_error_panel_plots_the_chosen_metric():
    """A study that reads its range from the RMS error shows the RMS error in panel (a)."""
    df = system(1.0).assign(rmse_m=lambda d: 2.0 * d["mean_error_m"] + 0.003)
    fig = fig11_figure({"flood": df}, error_column="rmse_m")
    x, y = fig.axes[0].get_lines()[0].get_data()
    np.testing.assert_allclose(x, DISTANCE_M)
    np.testing.assert_allclose(y, 1e3 * (2.0 * (0.001 + 0.0005 * DISTANCE_M**2) + 0.003))
    assert fig.axes[0].get_ylabel().startswith("RMS error (mm)")
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['rmse_m'\]"):
        fig11_figure({"flood": system(1.0)}, error_column="rmse_m")


def test_error_maps_share_one_colour_scale():
    rng = np.random.default_rng(50)
    flood = 0.002 * rng.standard_normal((24, 32))
    spots = 0.010 * rng.standard_normal((24, 32))
    spots[0, 0] = np.nan
    fig = error_map_figure({"flood": flood, "spots": spots}, title="depth error", unit="mm")
    assert len(fig.axes) == 3  # two maps and the colour bar
    images = [im for ax in fig.axes[:2] for im in ax.get_images()]
    assert len(images) == 2
    vmax = 1e3 * np.nanmax(np.abs(spots))
    for im in images:
        assert im.norm.vmin == pytest.approx(-vmax) and im.norm.vmax == pytest.approx(vmax)
    np.testing.assert_allclose(images[0].get_array(), 1e3 * flood)
    assert fig.axes[2].get_ylabel() == "depth error (mm)"
    assert_not_blank(decode(figure_to_png_bytes(fig, dpi=60)))
    # percentile clipping and a sequential scale
    fig2 = error_map_figure(
        {"std": np.abs(spots)}, title="noise", unit="cm", symmetric=False, clip_percentile=90
    )
    norm = fig2.axes[0].get_images()[0].norm
    finite = 1e2 * np.abs(spots[np.isfinite(spots)])
    assert norm.vmax == pytest.approx(np.percentile(finite, 90))
    assert norm.vmin == pytest.approx(np.percentile(finite, 10))


def test_error_map_bad_input():
    with pytest.raises(ValueError, match="unit="):
        error_map_figure({"a": np.zeros((2, 2))}, title="t", unit="inch")
    with pytest.raises(ValueError, match=r"maps\['a'\] has shape \(4,\)"):
        error_map_figure({"a": np.zeros(4)}, title="t")
    with pytest.raises(ValueError, match="cmap="):
        error_map_figure({"a": np.zeros((2, 2))}, title="t", cmap="nope")
    with pytest.raises(ValueError, match="clip_percentile="):
        error_map_figure({"a": np.zeros((2, 2))}, title="t", clip_percentile=20)


def test_xy_figure_lines_scales_and_render():
    ys = {"flood": 1e-3 * DISTANCE_M**2, "spots": 3e-4 * DISTANCE_M**2}
    fig = xy_figure(
        DISTANCE_M, ys, xlabel="distance (m)", ylabel="t_int (s)", logx=True, logy=True, title="t"
    )
    (ax,) = fig.axes
    assert len(ax.get_lines()) == 2
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) == ("distance (m)", "t_int (s)", "t")
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), ys["spots"])
    assert_not_blank(decode(figure_to_png_bytes(fig)))
    with pytest.raises(ValueError, match=r"ys\['a'\] has shape \(3,\) but x has shape \(20,\)"):
        xy_figure(DISTANCE_M, {"a": [1, 2, 3]}, xlabel="x", ylabel="y")


def test_png_bytes_bad_input():
    with pytest.raises(ValueError, match="matplotlib Figure"):
        figure_to_png_bytes(object())
    with pytest.raises(ValueError, match="dpi=0"):
        figure_to_png_bytes(Figure(), dpi=0)


def test_fig11_error_panel_is_scaled_to_the_threshold_and_marks_aliasing():
    """A 1 m alias past the range would flatten the millimetres that matter: the panel keeps
    the in-range errors (at most 10 x the threshold), draws the threshold, marks the alias
    distance and puts what lies above the scale at its top edge."""
    flood = system(1.0)
    aliased = flood.copy()
    far = aliased["distance_m"] > 3.5
    aliased.loc[far, "mean_error_m"] = 1.0  # a whole wrap beyond the alias distance
    fig = fig11_figure({"flood": aliased}, threshold_m=0.005, alias_distance_m={"flood": 3.5})
    ax = fig.axes[0]
    top = ax.get_ylim()[1]
    in_range = aliased[~far]
    expected = 1e3 * (np.abs(in_range["mean_error_m"]) + in_range["std_m"]).max()
    assert top == pytest.approx(1.1 * min(max(expected, 7.5), 50.0))
    labels = [line.get_label() for line in ax.get_lines()]
    assert "threshold 5 mm" in labels
    assert "flood: aliasing beyond 3.50 m" in labels
    marks = next(line for line in ax.get_lines() if line.get_label() == "flood: above the scale")
    assert len(marks.get_xdata()) == int(far.sum())
    np.testing.assert_allclose(marks.get_ydata(), 0.97 * top)
    # without the options the panel is as before: from 0 to the largest error
    plain = fig11_figure({"flood": aliased}).axes[0]
    assert plain.get_ylim()[1] > 1000.0
