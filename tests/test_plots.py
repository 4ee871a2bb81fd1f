"""Figures for papers (jaxsusp.plots, jaxsusp.sweep_plots, jaxsusp.io.save_figure_atomic): every figure
function draws into given axes, time histories show a window, figures are written in several formats
and at a chosen resolution. Tiny made-up inputs, no simulation."""

from __future__ import annotations

import os

import numpy as np
import pytest
from matplotlib.figure import Figure

from jaxsusp import io, plots, sweep_plots as sp
from errors import raises_naming

T = np.linspace(0.0, 20.0, 2001)                  # a 20 s run at 100 Hz
N = T.size


def _rows():
    """Summary rows of a tiny made-up sweep: passive and a Skyhook at two c_sky, classes B and C, two speeds."""
    rows = []
    for ctrl, c_sky, scale in (("passive", None, 1.0), ("skyhook-ideal", 2000.0, 0.7), ("skyhook-ideal", 4000.0, 0.6)):
        for road, gd in (("B", 64e-6), ("C", 256e-6)):
            for speed in (15.0, 30.0):
                m = scale * gd * 1e3 * speed
                rows.append(dict(point=len(rows), controller=ctrl, road_class=road, gd_n0=gd, speed=speed,
                                 layout="delayed", ctrl_c_sky=c_sky, n=4, n_diverged=0, heave_acc_rms_mean=m,
                                 heave_acc_rms_ci95_lo=0.9 * m, heave_acc_rms_ci95_hi=1.1 * m))
    return rows


# name: (the call, given ax; the number of panels)
FIGURES = {
    "time_histories": (lambda ax: plots.time_histories(T, {"a": {"x": np.sin(T), "y": T}}, ["x", "y"], ["m", "s"],
                                                       title="t", warmup=2.0, ax=ax), 2),
    "comparison_panels": (lambda ax: plots.comparison_panels(T, {"a": np.sin(T), "b": np.cos(T), "c": T},
                                                             ylabel="h [m]", reference="a", title="t", ax=ax), 3),
    "psd_comparison": (lambda ax: plots.psd_comparison(T[1:], {"a": 1 / T[1:]}, title="t", ax=ax), 1),
    "simulate_overview": (lambda ax: plots.simulate_overview(T, np.ones((N, 3)), np.ones((N, 4)), np.ones((N, 4)),
                                                             np.ones((N, 4)), warmup=2.0, title="t", ax=ax), 4),
    "tradeoff": (lambda ax: plots.tradeoff([0.3, 0.4], [1.0, 0.8], labels=["a", "b"], points={"p": (0.35, 0.9)},
                                           xline=1 / 3, ax=ax), 1),
    "loss_curves": (lambda ax: plots.loss_curves([1, 2, 3], [3.0, 2.0, 1.5], [(3, 1.6)], title="t", ax=ax), 1),
    "fronts": (lambda ax: plots.fronts({"a": [(0.3, 1.0), (0.4, 0.8)]}, xline=1 / 3, ax=ax), 1),
    "parameter_trajectories": (lambda ax: plots.parameter_trajectories(
        [0, 1, 2], {"c_sky": {"c_sky": [3000.0, 3100.0, 3150.0]}, "k1": {"k1[0]": [1.0, 1.1, 1.2], "k1[1]": [2.0, 2.1, 2.0]}},
        units={"c_sky": "N s/m"}, title="t", ax=ax), 2),
    "metric_vs_speed": (lambda ax: sp.metric_vs_speed(_rows(), "heave_acc_rms", ax=ax), 2),   # two road classes
    "improvement_heatmap": (lambda ax: sp.improvement_heatmap(_rows(), "heave_acc_rms", ax=ax), 2),   # two c_sky
}


@pytest.mark.parametrize("name", FIGURES)
def test_every_figure_draws_into_given_axes_and_returns_their_figure(name):
    draw, n = FIGURES[name]
    own = draw(None)
    assert isinstance(own, Figure)
    fig = Figure()
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    assert draw(axes if n > 1 else axes[0]) is fig
    assert all(ax.has_data() for ax in axes)               # every panel drawn into, none added in their place
    assert set(axes) <= set(fig.axes)
    other = Figure().subplots(n + 1, 1, squeeze=False)[:, 0]
    with raises_naming(ValueError, "ax", str(n)):           # one axes per panel, no more, no fewer
        draw(other)


def test_time_histories_show_a_window_after_the_warmup_by_default():
    series = {"a": {"x": np.sin(T)}}
    fig = plots.time_histories(T, series, ["x"], warmup=2.0)
    (ax,) = fig.axes
    lo, hi = ax.get_xlim()
    assert (lo, hi) == pytest.approx((2.0, 2.0 + plots.WINDOW)) and hi - lo < T[-1] - T[0]
    assert "2-7 s" in ax.get_xlabel() and "0-20 s" in ax.get_xlabel()   # the axis says which stretch
    x = ax.get_lines()[0].get_xdata()
    assert x.min() >= 2.0 - 1e-9 and x.max() <= 7.0 + 1e-9
    whole = plots.time_histories(T, series, ["x"], warmup=2.0, window=None).axes[0]
    assert whole.get_xlim() == (0.0, 20.0) and whole.get_xlabel() == "time [s]"
    pair = plots.time_histories(T, series, ["x"], window=(10.0, 12.0)).axes[0]
    assert pair.get_xlim() == pytest.approx((10.0, 12.0))
    overview = plots.simulate_overview(T, np.zeros((N, 3)), np.zeros((N, 4)), np.zeros((N, 4)), np.zeros((N, 4)),
                                       warmup=2.0)
    assert overview.axes[0].get_xlim() == pytest.approx((2.0, 2.0 + plots.WINDOW))
    panels = plots.comparison_panels(T, {"a": np.sin(T)}, warmup=1.0, window=3.0)
    assert panels.axes[0].get_xlim() == pytest.approx((1.0, 4.0))
    short = plots.time_histories(T[:301], {"a": {"x": T[:301]}}, ["x"], warmup=1.0).axes[0]
    assert short.get_xlim() == pytest.approx((1.0, 3.0))         # clipped to the run


@pytest.mark.parametrize("window", [0.0, -1.0, float("nan"), (5.0, 5.0), "all", (1.0,)])
def test_a_bad_window_is_refused_naming_it(window):
    with raises_naming(ValueError, "window"):
        plots.time_histories(T, {"a": {"x": T}}, ["x"], window=window)


def test_psd_comparison_keeps_the_colours_given():
    from matplotlib.colors import to_hex

    fig = plots.psd_comparison(T[1:], {"a": 1 / T[1:], "b": 2 / T[1:]}, colors={"a": "C3", "b": "C5"})
    assert [to_hex(ln.get_color()) for ln in fig.axes[0].get_lines()] == [to_hex("C3"), to_hex("C5")]


def _png_width(path) -> int:
    with open(path, "rb") as f:
        return int.from_bytes(f.read(24)[16:20], "big")


def test_figures_are_saved_in_every_format_at_the_dpi_asked(tmp_path):
    fig = plots.fronts({"a": [(0.3, 1.0), (0.4, 0.8)]})
    paths = io.save_figure_atomic(fig, tmp_path / "f.png", formats=("png", "pdf", "svg"))
    assert paths == [str(tmp_path / f"f.{e}") for e in ("png", "pdf", "svg")]
    assert (tmp_path / "f.pdf").read_bytes()[:5] == b"%PDF-" and b"<svg" in (tmp_path / "f.svg").read_bytes()[:400]
    assert _png_width(tmp_path / "f.png") == round(fig.get_figwidth() * plots.DPI)      # the figure's own
    io.save_figure_atomic(fig, tmp_path / "f.png", dpi=2 * plots.DPI)
    assert _png_width(tmp_path / "f.png") == round(fig.get_figwidth() * 2 * plots.DPI)
    for bad, names in ((dict(formats=("png", "jpeg")), ("formats", "'jpeg'", "png", "pdf", "svg")),
                       (dict(formats=()), ("formats",)), (dict(dpi=0), ("dpi", "0")), (dict(dpi=-5.0), ("dpi",))):
        with raises_naming(ValueError, *names):
            io.save_figure_atomic(fig, tmp_path / "g.png", **bad)
    assert not [f for f in os.listdir(tmp_path) if f.startswith("g")]        # refused before any file
