"""Matplotlib figures from plain arrays and dicts (floor 1: no physics imported here).

Every function returns a :class:`matplotlib.figure.Figure` built without ``pyplot`` (no global
figure registry, no GUI backend needed: safe under Agg, in threads and in tests); save it with
:func:`jaxsusp.io.save_figure_atomic` (PNG, PDF, SVG) or ``fig.savefig``. Inputs are
numpy-compatible arrays (JAX arrays work), time along the first axis of each series.

Every function takes ``ax=``: one :class:`~matplotlib.axes.Axes` for a one-panel figure, a
sequence of as many axes as the figure has panels otherwise. Given ``ax``, the function draws into
those axes and returns their figure, whose layout stays its owner's (the ``title`` goes above the
first axes); without, it builds a new figure.

Time histories show :data:`WINDOW` seconds after the warm-up by default (a long run's traces merge
into a band), and their time axis says which stretch it shows; ``window=None`` shows the whole run.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

import numpy as np
from matplotlib import ticker
from matplotlib.axes import Axes
from matplotlib.figure import Figure

__all__ = ["target_axes", "time_histories", "psd_comparison", "simulate_overview", "CORNERS", "DPI", "WINDOW",
           "tradeoff", "loss_curves", "parameter_trajectories", "fronts", "comparison_panels"]

#: Figure resolution [dots per inch].
DPI = 120
#: The stretch of a run that time histories show by default, after the warm-up [s].
WINDOW = 5.0
#: Corner labels, in the package's wheel order (1 front-left .. 4 rear-right).
CORNERS = ("FL", "FR", "RL", "RR")

_LINE = dict(linewidth=0.9)
# legend above the top-right corner of its axes, next to the left-aligned subplot title
_LEGEND = dict(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize="small", ncol=5,
               frameon=False, borderaxespad=0.1, handlelength=1.5, columnspacing=1.2)


def _figure(nrows: int, width: float = 10.0, row_height: float = 2.3, sharex: bool = True):
    fig = Figure(figsize=(width, 0.6 + row_height * nrows), dpi=DPI)
    return fig, list(fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0])


def _single(width: float, height: float):
    fig = Figure(figsize=(width, height), dpi=DPI)
    return fig, [fig.subplots()]


def _layout(fig, own: bool) -> Figure:
    """A figure of the function's own gets a tight layout; a caller's keeps its own."""
    if own:
        fig.tight_layout()
    return fig


def target_axes(ax, n: int, new: Callable[[], tuple]) -> tuple[Figure, list, bool]:
    """The figure and the ``n`` axes to draw into, and whether the figure is this function's own.

    ``ax``: None (``new()`` builds the figure and its axes), one Axes where ``n`` is 1, or a
    sequence (or array) of ``n`` axes.

    Raises:
      ValueError: an ``ax`` that is not ``n`` matplotlib axes.
    """
    if ax is None:
        fig, axes = new()
        return fig, list(axes), True
    axes = [ax] if isinstance(ax, Axes) else np.asarray(ax, dtype=object).ravel().tolist()
    if len(axes) != n or not all(isinstance(a, Axes) for a in axes):
        what = "one matplotlib Axes or a sequence of 1" if n == 1 else f"a sequence of {n} matplotlib Axes"
        raise ValueError(f"ax must be {what} (one per panel of the figure); got {len(axes)} item(s) "
                         f"of type {', '.join(sorted({type(a).__name__ for a in axes})) or 'none'}")
    return axes[0].figure, axes, False


def _finish(fig, axes, own: bool, title: str | None) -> Figure:
    """Title and layout of a multi-panel figure: its own gets a figure title and a tight layout; in
    a caller's axes, the title goes above the first one and the layout stays the caller's."""
    if title and own:
        fig.suptitle(title)
    elif title:
        axes[0].set_title(title, fontsize="medium")
    return _layout(fig, own)


def _window(t: np.ndarray, window, warmup: float | None) -> tuple[np.ndarray, str]:
    """The samples of ``t`` a time history shows and its time-axis label.

    ``window``: None (all), a length [s] after ``t[0] + warmup``, or a ``(t_start, t_end)`` pair [s].

    Raises:
      ValueError: a bad ``window``, or one that holds no sample of ``t``.
    """
    bad = f"window = {window!r} must be a length > 0 [s], a (t_start, t_end) pair [s] or None (the whole run)"
    if window is None:
        keep = np.ones(t.shape, bool)
    else:
        if isinstance(window, (int, float, np.number)) and not isinstance(window, bool):
            if not (math.isfinite(window) and window > 0):
                raise ValueError(bad)
            lo = float(t[0]) + float(warmup or 0.0)
            hi = lo + float(window)
        else:
            try:
                lo, hi = (float(w) for w in window)
            except (TypeError, ValueError):
                raise ValueError(bad) from None
            if not lo < hi:
                raise ValueError(f"window = {window!r}: t_start must be < t_end [s]")
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))      # a time grid's rounding keeps its edge samples
        keep = (t >= lo - tol) & (t <= hi + tol)
    if not keep.any():
        raise ValueError(f"window = {window!r} holds no sample of t = [{t[0]:g}, {t[-1]:g}] s")
    if keep.all():
        return keep, "time [s]"
    shown = t[keep]
    return keep, f"time [s]: {shown[0]:g}-{shown[-1]:g} s shown of {t[0]:g}-{t[-1]:g} s"


def _label(name: str, unit: str | None) -> str:
    return f"{name} [{unit}]" if unit else name


def _shade_warmup(ax, t0: float, warmup: float | None, text: bool) -> None:
    if warmup:
        ax.axvspan(t0, t0 + warmup, color="0.85", alpha=0.6, zorder=0, linewidth=0,
                   label="warm-up (not in metrics)" if text else None)


def _color(colors: Mapping[str, str] | None, label: str) -> dict:
    return {"color": colors[label]} if colors and label in colors else {}


def time_histories(t, series: Mapping[str, Mapping[str, object]], channels: Sequence[str],
                   units: Mapping[str, str] | Sequence[str] | None = None, title: str | None = None,
                   *, warmup: float | None = None, colors: Mapping[str, str] | None = None,
                   window: float | tuple[float, float] | None = WINDOW, ax=None) -> Figure:
    """One subplot per channel, one line per label, shared time axis.

    Args:
      t: (N,) time [s].
      series: ``{label: {channel: (N,) array}}``, e.g. one entry per controller. A label that
        lacks a channel is skipped in that subplot.
      channels: the channels to plot, top to bottom (also the y-axis names).
      units: ``{channel: unit}`` or a sequence aligned with ``channels`` (shown as ``[unit]``).
      title: figure title.
      warmup: shade ``[t0, t0 + warmup]`` [s] as the warm-up; a length ``window`` starts after it.
      colors: ``{label: colour}``, so a label keeps its colour across figures (default: the
        colour cycle in the order of ``series``).
      window: the stretch shown: a length [s] after the warm-up (default :data:`WINDOW`), a
        ``(t_start, t_end)`` pair [s], or None for the whole run; the time axis names it.
      ax: ``len(channels)`` axes to draw into (one Axes for one channel); default: a new figure.

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: a bad ``window`` or one that holds no sample of ``t``; an ``ax`` that is not
        ``len(channels)`` axes.
    """
    t = np.asarray(t)
    keep, xlabel = _window(t, window, warmup)
    t0_all = float(t[0])
    t = t[keep]
    channels = list(channels)
    if units is None:
        units = {}
    elif not isinstance(units, Mapping):
        units = dict(zip(channels, units))
    fig, axes, own = target_axes(ax, len(channels), lambda: _figure(len(channels)))
    shade = warmup if warmup and t0_all + warmup > float(t[0]) else None   # not when the window starts later
    for ax_, ch in zip(axes, channels):
        ax_.grid(True, alpha=0.3)
        _shade_warmup(ax_, t0_all, shade, text=ax_ is axes[0])
        for label, chans in series.items():
            if ch in chans:
                ax_.plot(t, np.asarray(chans[ch])[keep], label=label, **_color(colors, label), **_LINE)
        ax_.set_ylabel(_label(ch, units.get(ch)))
        ax_.set_xlim(float(t[0]), float(t[-1]))
    axes[0].legend(**_LEGEND)
    axes[-1].set_xlabel(xlabel)
    return _finish(fig, axes, own, title)


def comparison_panels(t, signals: Mapping[str, object], *, ylabel: str = "", title: str | None = None,
                      reference: str | None = None, window: float | tuple[float, float] | None = WINDOW,
                      warmup: float | None = None, colors: Mapping[str, str] | None = None, ax=None) -> Figure:
    """One signal per label, one panel each (shared axes), so that no trace hides another.

    Args:
      t: (N,) time [s].
      signals: ``{label: (N,) array}``, top to bottom.
      ylabel: y-axis label with its unit.
      title: figure title.
      reference: a label drawn again, thin and faint, behind every other panel's signal (e.g.
        the passive car).
      window: the stretch shown: a length [s] after the warm-up (default :data:`WINDOW`), a
        ``(t_start, t_end)`` pair [s], or None for the whole run; the time axis names it.
      warmup: the warm-up [s] a length ``window`` starts after.
      colors: ``{label: colour}`` (default: the colour cycle).
      ax: ``len(signals)`` axes to draw into (one Axes for one signal); default: a new figure.

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: a bad ``window`` or one that holds no sample of ``t``; an ``ax`` that is not
        ``len(signals)`` axes.
    """
    t = np.asarray(t)
    keep, xlabel = _window(t, window, warmup)
    labels = list(signals)

    def new():
        fig = Figure(figsize=(10.0, 0.8 + 1.45 * len(labels)), dpi=DPI)
        return fig, fig.subplots(len(labels), 1, sharex=True, sharey=True, squeeze=False)[:, 0]

    fig, axes, own = target_axes(ax, len(labels), new)
    cycle = [f"C{i}" for i in range(10)]
    for i, (ax_, label) in enumerate(zip(axes, labels)):
        ax_.grid(True, alpha=0.3)
        color = (colors or {}).get(label, cycle[i % len(cycle)])
        if reference is not None and label != reference and reference in signals:
            ref_color = (colors or {}).get(reference, cycle[labels.index(reference) % len(cycle)])
            ax_.plot(t[keep], np.asarray(signals[reference])[keep], color=ref_color, alpha=0.45,
                     linewidth=0.7, label=reference)
        ax_.plot(t[keep], np.asarray(signals[label])[keep], color=color, label=label, **_LINE)
        ax_.set_title(label, fontsize="medium", loc="left", color=color, pad=2)
        if reference is not None and label != reference and reference in signals:
            ax_.legend(**{**_LEGEND, "fontsize": "x-small"})     # above the panel, beside its title
        ax_.set_xlim(float(t[keep][0]), float(t[keep][-1]))
        if ylabel and not own:
            ax_.set_ylabel(ylabel)
    if ylabel and own:
        fig.supylabel(ylabel)
    axes[-1].set_xlabel(xlabel)
    return _finish(fig, axes, own, title)


def psd_comparison(f, pxx: Mapping[str, object], bands=((0.0, 5.0), (10.0, 20.0)),
                   ylabel: str = "PSD", title: str | None = None, logy: bool = True, *,
                   xlabel: str = "frequency [Hz]",
                   xlim: tuple[float, float] | None = None, colors: Mapping[str, str] | None = None,
                   ax=None) -> Figure:
    """Power spectral densities of several signals on one axis, frequency bands shaded.

    Args:
      f: (M,) frequencies [Hz].
      pxx: ``{label: (M,) PSD}`` [unit^2/Hz].
      bands: ``(f_lo, f_hi)`` pairs [Hz] to shade and label (e.g. the body and wheel-hop bands).
      ylabel: y-axis label with its unit, e.g. ``"heave acc. PSD [(m/s^2)^2/Hz]"``.
      title: figure title.
      logy: logarithmic PSD axis.
      xlabel: x-axis label.
      xlim: frequency range [Hz] (default: up to 1.5 times the highest band edge).
      colors: ``{label: colour}`` (default: the colour cycle).
      ax: the Axes to draw into (default: a new figure).

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an ``ax`` that is not one Axes.
    """
    f = np.asarray(f)
    fig, (ax,), own = target_axes(ax, 1, lambda: _single(9.0, 4.2))
    ax.grid(True, which="both", alpha=0.3)
    band_colors = ("tab:green", "tab:orange", "tab:purple", "tab:brown")
    for i, (lo, hi) in enumerate(bands or ()):
        ax.axvspan(lo, hi, color=band_colors[i % len(band_colors)], alpha=0.12, linewidth=0, zorder=0)
        ax.text(0.5 * (lo + hi), 0.98, f"{lo:g}-{hi:g} Hz", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize="small", color=band_colors[i % len(band_colors)])
    for label, p in pxx.items():
        p = np.asarray(p)
        if logy:
            p = np.where(p > 0, p, np.nan)  # zeros cannot be drawn on a log axis
        ax.plot(f, p, label=label, **_color(colors, label), **_LINE)
    if logy:
        ax.set_yscale("log")
    if xlim is None:
        top = max([hi for _, hi in bands or ()] or [float(np.max(f))])
        xlim = (float(np.min(f)), min(1.5 * top, float(np.max(f))))
    ax.set_xlim(*xlim)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(loc="lower left", fontsize="small")
    if title:
        ax.set_title(title)
    return _layout(fig, own)


def simulate_overview(t, body_accel, suspension_deflection, tyre_deflection, u, *,
                      title: str | None = None, warmup: float | None = None,
                      corners: Sequence[str] = CORNERS, command=None,
                      window: float | tuple[float, float] | None = WINDOW, ax=None) -> Figure:
    """One run at a glance: four rows against time [s].

    1. body heave acceleration [m/s^2] (left axis), pitch and roll acceleration [rad/s^2] (right);
    2. suspension deflection [mm] of the four corners; 3. tyre deflection [mm]; 4. actuator
       force [N].

    Args:
      t: time, shape (N,) [s].
      body_accel: shape (N, 3): heave [m/s^2], pitch, roll [rad/s^2].
      suspension_deflection: shape (N, 4) [m] (plotted in mm).
      tyre_deflection: shape (N, 4) [m] (plotted in mm).
      u: actuator force, shape (N, 4) [N].
      title: figure title.
      warmup: shade ``[t0, t0 + warmup]`` [s] (excluded from the metrics); a length ``window``
        starts after it.
      corners: the four corner labels.
      command: shape (N, 4), the controllers' commands [N] of a lagging actuator
        (``Trajectory.command``), drawn thin and dashed behind the delivered force.
      window: the stretch shown: a length [s] after the warm-up (default :data:`WINDOW`), a
        ``(t_start, t_end)`` pair [s], or None for the whole run; the time axis names it.
      ax: four axes to draw into, top to bottom (the first gets a twin for pitch and roll);
        default: a new figure.

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an array whose shape does not match ``t``; a bad ``window`` or one that holds
        no sample of ``t``; an ``ax`` that is not four axes.
    """
    t = np.asarray(t)
    acc, d, zt, u = (np.asarray(a) for a in (body_accel, suspension_deflection, tyre_deflection, u))
    command = None if command is None else np.asarray(command)
    for name, a, n in (("body_accel", acc, 3), ("suspension_deflection", d, 4),
                       ("tyre_deflection", zt, 4), ("u", u, 4), *([("command", command, 4)] if command is not None else [])):
        if a.shape != (t.shape[0], n):
            raise ValueError(f"{name} must have shape (N, {n}) = ({t.shape[0]}, {n}); "
                             f"got {a.shape}")
    keep, xlabel = _window(t, window, warmup)
    t0_all = float(t[0])
    t, acc, d, zt, u = t[keep], acc[keep], d[keep], zt[keep], u[keep]
    command = None if command is None else command[keep]
    warmup = warmup if warmup and t0_all + warmup > float(t[0]) else None   # not when the window starts later
    fig, axes, own = target_axes(ax, 4, lambda: _figure(4, width=11.0, row_height=2.2))
    for ax_ in axes:
        ax_.grid(True, alpha=0.3)
    for ax_ in axes[1:]:
        _shade_warmup(ax_, t0_all, warmup, text=False)

    ax_ = axes[0]
    h0, = ax_.plot(t, acc[:, 0], color="black", label="heave", **_LINE)
    ax_.set_ylabel("heave acc. [m/s$^2$]")
    ax2 = ax_.twinx()
    h1, = ax2.plot(t, acc[:, 1], color="tab:blue", alpha=0.8, label="pitch (right axis)", **_LINE)
    h2, = ax2.plot(t, acc[:, 2], color="tab:red", alpha=0.8, label="roll (right axis)", **_LINE)
    ax2.set_ylabel("pitch, roll acc. [rad/s$^2$]")
    _shade_warmup(ax2, t0_all, warmup, text=True)  # under every line of the row
    ax_.set_zorder(ax2.get_zorder() + 1)  # heave drawn over pitch and roll
    ax_.patch.set_visible(False)
    for a, cols in ((ax_, acc[:, :1]), (ax2, acc[:, 1:])):  # zero of both axes at the same height
        top = float(np.nanmax(np.abs(cols))) if cols.size else 0.0
        a.set_ylim(-1.05 * top, 1.05 * top) if top > 0 else None
    handles = [h0, h1, h2] + (ax2.patches[:1] if warmup else [])
    ax_.legend(handles=handles, **_LEGEND)
    ax_.set_title("body acceleration", fontsize="medium", loc="left")

    rows = ((axes[1], 1e3 * d, "suspension defl. [mm]", "suspension deflection z$_i$ - zu$_i$ "
             "(+ = extension)"),
            (axes[2], 1e3 * zt, "tyre defl. [mm]", "tyre deflection zu$_i$ - q$_i$"),
            (axes[3], u, "actuator force [N]", "actuator force U$_i$" if command is None else
             "actuator force U$_i$ (dashed: the command U$_{c,i}$, which the lagging actuator follows)"))
    for ax_, values, ylabel, heading in rows:
        for j, name in enumerate(corners):
            line, = ax_.plot(t, values[:, j], label=name, **_LINE)
            if values is u and command is not None:
                ax_.plot(t, command[:, j], color=line.get_color(), lw=0.6, ls="--", alpha=0.7)
        if values is u and command is not None:
            ax_.plot([], [], color="0.4", lw=0.6, ls="--", label="command")   # the legend's key
        ax_.set_ylabel(ylabel)
        ax_.set_title(heading, fontsize="medium", loc="left")
        ax_.legend(**_LEGEND)
    if not np.any(u):
        axes[3].text(0.5, 0.75, "no actuator force (U = 0)", transform=axes[3].transAxes,
                     ha="center", va="center", color="0.3",
                     bbox=dict(facecolor="white", edgecolor="0.7", boxstyle="round"))
    for ax_ in axes:
        ax_.set_xlim(float(t[0]), float(t[-1]))
    axes[-1].set_xlabel(xlabel)
    return _finish(fig, axes, own, title)


def tradeoff(x, y, *, labels: Sequence[str] | None = None, points: Mapping[str, tuple] | None = None,
             xlabel: str = "", ylabel: str = "", title: str | None = None,
             xline: float | None = None, curve_label: str = "swept", curve_color: str = "tab:blue",
             colors: Mapping[str, str] | None = None, ax=None) -> Figure:
    """A trade-off curve ``y(x)``, optional labelled reference points and a criterion line.

    Args:
      x: the curve's x values (e.g. tyre load ratio as a weight varies), shape (K,).
      y: the curve's y values (e.g. comfort), shape (K,).
      labels: a label per curve point (e.g. the weight), shown where points stand apart.
      points: reference points ``{name: (x, y)}`` (e.g. other controllers).
      xlabel: x-axis label with its unit.
      ylabel: y-axis label with its unit.
      title: figure title.
      xline: x of a vertical criterion line (None: none).
      curve_label: the curve's legend label.
      curve_color: the curve's colour.
      colors: ``{name: colour}`` of the reference points (default: the colour cycle).
      ax: the Axes to draw into (default: a new figure).

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an ``ax`` that is not one Axes.
    """
    fig, (ax,), own = target_axes(ax, 1, lambda: _single(7.5, 5.0))
    ax.grid(True, alpha=0.3)
    ax.plot(np.asarray(x), np.asarray(y), "o-", color=curve_color, label=curve_label, **_LINE)
    last = None
    span = float(np.ptp(np.asarray(x))) or 1.0
    for i, text in enumerate(labels or ()):
        if last is not None and abs(float(x[i]) - last) < 0.04 * span:
            continue  # crowded: label only points that stand apart
        last = float(x[i])
        ax.annotate(text, (float(x[i]), float(y[i])), textcoords="offset points", xytext=(4, 4),
                    fontsize="x-small", color=curve_color)
    markers = "s^vDP*X"
    for j, (name, (px, py)) in enumerate((points or {}).items()):
        ax.plot([px], [py], markers[j % len(markers)], markersize=8, label=name, **_color(colors, name))
    if xline is not None:
        ax.axvline(xline, color="0.4", linestyle="--", linewidth=1.0)
        ax.text(xline, ax.get_ylim()[1], " criterion", va="top", fontsize="small", color="0.3")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    return _layout(fig, own)


class _PlainLogFormatter(ticker.LogFormatterSciNotation):
    """A log axis's tick labels as plain numbers (``2.4``, ``0.5``, ``1e-05``); the ticks it
    labels are the ones matplotlib's default log formatter labels."""

    def __call__(self, x, pos=None):
        return f"{x:.3g}" if super().__call__(x, pos) else ""


def loss_curves(steps, train, val=(), *, title: str | None = None, others: Mapping[str, tuple] | None = None,
                logy: bool = True, ax=None) -> Figure:
    """Training loss per step, validation loss as markers, and optional other curves.

    Args:
      steps: optimiser steps, shape (K,).
      train: training loss per step, shape (K,).
      val: validation losses ``[(step, loss), ...]``.
      title: figure title.
      others: other curves ``{label: (steps, values)}`` (e.g. a gradient-free baseline at the
        same number of rollouts).
      logy: logarithmic loss axis.
      ax: the Axes to draw into (default: a new figure).

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an ``ax`` that is not one Axes.
    """
    fig, (ax,), own = target_axes(ax, 1, lambda: _single(8.0, 4.5))
    ax.grid(True, which="both", alpha=0.3)
    ax.plot(np.asarray(steps), np.asarray(train), color="tab:blue", label="train (fresh roads each step)", **_LINE)
    if len(val):
        vs, vv = zip(*val)
        ax.plot(vs, vv, "o-", color="tab:orange", markersize=4, label="validation (held-out roads)", **_LINE)
    for i, (label, (xs, ys)) in enumerate((others or {}).items()):
        ax.plot(np.asarray(xs), np.asarray(ys), "--", color=f"C{i + 2}", label=label, **_LINE)
    if logy:
        ax.set_yscale("log")
        for axis_set in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
            axis_set(_PlainLogFormatter(labelOnlyBase=False))   # "2.4", not "2.4x10^0"
    ax.set_xlabel("optimiser step (one batch of rollouts each)")
    ax.set_ylabel("loss (passive car = 1 per comfort term)")
    if title:
        ax.set_title(title, fontsize="medium")
    ax.legend(loc="upper right", fontsize="small")
    return _layout(fig, own)


def fronts(curves: Mapping[str, Sequence[tuple]], *, xlabel: str = "", ylabel: str = "", title: str | None = None,
           xline: float | None = None, ax=None) -> Figure:
    """Trade-off fronts, one line with markers per family.

    Args:
      curves: ``{label: [(x, y), ...]}``.
      xlabel: x-axis label with its unit.
      ylabel: y-axis label with its unit.
      title: figure title.
      xline: x of a vertical criterion line (None: none).
      ax: the Axes to draw into (default: a new figure).

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an ``ax`` that is not one Axes.
    """
    fig, (ax,), own = target_axes(ax, 1, lambda: _single(7.5, 5.0))
    ax.grid(True, alpha=0.3)
    markers = "os^vDP*X"
    for i, (label, pts) in enumerate(curves.items()):
        xs, ys = zip(*pts) if pts else ((), ())
        ax.plot(xs, ys, marker=markers[i % len(markers)], label=label, **_LINE)
    if xline is not None:
        ax.axvline(xline, color="0.4", linestyle="--", linewidth=1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    return _layout(fig, own)


def parameter_trajectories(steps, curves: Mapping[str, Mapping[str, Sequence]], *,
                           units: Mapping[str, str] | None = None, title: str | None = None, ax=None) -> Figure:
    """The tuned parameters along a tuning run, the companion of :func:`loss_curves`: a panel per
    parameter, a line per scalar of it (a legend for up to 8).

    Args:
      steps: optimiser steps, shape (K,) (0: the start).
      curves: ``{parameter: {scalar's name: values, shape (K,)}}`` (NaN: a step not recorded).
      units: ``{parameter: unit}`` for the panels' titles.
      title: figure title.
      ax: the axes to draw into, one per parameter (None: a new figure).

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an ``ax`` that is not one axes per parameter.
    """
    ncols = min(max(len(curves), 1), 3)
    nrows = -(-max(len(curves), 1) // ncols)

    def new():
        fig = Figure(figsize=(3.4 * ncols + 0.8, 1.0 + 2.4 * nrows), dpi=DPI)
        return fig, fig.subplots(nrows, ncols, squeeze=False).ravel()

    fig, axes, own = target_axes(ax, len(curves), new)
    x = np.asarray(steps)
    for ax, (name, lines) in zip(axes, curves.items()):
        ax.grid(True, alpha=0.3)
        for i, (label, values) in enumerate(lines.items()):
            ax.plot(x, np.asarray(values, float), color=f"C{i % 10}", label=label, **_LINE)
        ax.set_title(_label(name, (units or {}).get(name)), fontsize="small", loc="left")
        ax.xaxis.set_major_locator(ticker.MaxNLocator(integer=True))
        if 1 < len(lines) <= 8:
            ax.legend(fontsize="x-small")
    for a in axes:
        a.set_xlabel("optimiser step (0: the start)", fontsize="small")
    if own:
        for a in fig.axes[len(curves):]:
            a.set_visible(False)
    return _finish(fig, axes, own, title)
