"""Matplotlib figures from plain arrays and dicts (floor 1: no physics imported here).

Every function returns a :class:`matplotlib.figure.Figure` built without ``pyplot`` (no global
figure registry, no GUI backend needed: safe under Agg, in threads and in tests); save it with
:func:`jaxsusp.io.save_figure_atomic` or ``fig.savefig``. Inputs are numpy-compatible arrays
(JAX arrays work), time along the first axis of each series.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib import ticker
from matplotlib.figure import Figure

__all__ = ["time_histories", "psd_comparison", "simulate_overview", "CORNERS", "DPI", "tradeoff", "loss_curves", "fronts",
           "comparison_panels", "parameter_trajectories"]

#: Figure resolution [dots per inch].
DPI = 120
#: Corner labels, in the package's wheel order (1 front-left .. 4 rear-right).
CORNERS = ("FL", "FR", "RL", "RR")

_LINE = dict(linewidth=0.9)
# legend above the top-right corner of its axes, next to the left-aligned subplot title
_LEGEND = dict(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize="small", ncol=5,
               frameon=False, borderaxespad=0.1, handlelength=1.5, columnspacing=1.2)


def _figure(nrows: int, width: float = 10.0, row_height: float = 2.3, sharex: bool = True):
    fig = Figure(figsize=(width, 0.6 + row_height * nrows), dpi=DPI)
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, axes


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
                   window: tuple[float, float] | None = None) -> Figure:
    """One subplot per channel, one line per label, shared time axis.

    Args:
      t: (N,) time [s].
      series: ``{label: {channel: (N,) array}}``, e.g. one entry per controller. A label that
        lacks a channel is skipped in that subplot.
      channels: the channels to plot, top to bottom (also the y-axis names).
      units: ``{channel: unit}`` or a sequence aligned with ``channels`` (shown as ``[unit]``).
      title: figure title.
      warmup: shade ``[t0, t0 + warmup]`` [s] as the warm-up.
      colors: ``{label: colour}``, so a label keeps its colour across figures (default: the
        colour cycle in the order of ``series``).
      window: ``(t0, t1)`` [s]: plot only this stretch (several labels overlaid over a long run
        are unreadable; a few seconds show each one's shape).

    Returns:
      The matplotlib figure.

    Raises:
      ValueError: a ``window`` that holds no sample of ``t``.
    """
    t = np.asarray(t)
    keep = np.ones(t.shape, bool) if window is None else (t >= window[0]) & (t <= window[1])
    if not keep.any():
        raise ValueError(f"window = {window} holds no sample of t = [{t[0]:g}, {t[-1]:g}]")
    t0_all = float(t[0])
    t = t[keep]
    channels = list(channels)
    if units is None:
        units = {}
    elif not isinstance(units, Mapping):
        units = dict(zip(channels, units))
    fig, axes = _figure(len(channels))
    shade = warmup if warmup and t0_all + warmup > float(t[0]) else None   # not when the window starts later
    for ax, ch in zip(axes, channels):
        _shade_warmup(ax, t0_all, shade, text=ax is axes[0])
        for label, chans in series.items():
            if ch in chans:
                ax.plot(t, np.asarray(chans[ch])[keep], label=label, **_color(colors, label), **_LINE)
        ax.set_ylabel(_label(ch, units.get(ch)))
    axes[0].legend(**_LEGEND)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def comparison_panels(t, signals: Mapping[str, object], *, ylabel: str = "", title: str | None = None,
                      reference: str | None = None, window: tuple[float, float] | None = None,
                      colors: Mapping[str, str] | None = None) -> Figure:
    """One signal per label, one panel each (shared axes), so that no trace hides another.

    Args:
      t: (N,) time [s].
      signals: ``{label: (N,) array}``, top to bottom.
      ylabel: y-axis label with its unit.
      title: figure title.
      reference: a label drawn again, thin and faint, behind every other panel's signal (e.g.
        the passive car).
      window: ``(t0, t1)`` [s]: plot only this stretch (a few seconds show a signal's shape; a
        long run's traces merge into a band).
      colors: ``{label: colour}`` (default: the colour cycle).

    Returns:
      The matplotlib figure.

    Raises:
      ValueError: a ``window`` that holds no sample of ``t``.
    """
    t = np.asarray(t)
    keep = np.ones(t.shape, bool) if window is None else (t >= window[0]) & (t <= window[1])
    if not np.any(keep):
        raise ValueError(f"window = {window} holds no sample of t = [{t[0]:g}, {t[-1]:g}]")
    labels = list(signals)
    fig = Figure(figsize=(10.0, 0.8 + 1.45 * len(labels)), dpi=DPI)
    axes = fig.subplots(len(labels), 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    cycle = [f"C{i}" for i in range(10)]
    for i, (ax, label) in enumerate(zip(axes, labels)):
        ax.grid(True, alpha=0.3)
        color = (colors or {}).get(label, cycle[i % len(cycle)])
        if reference is not None and label != reference and reference in signals:
            ref_color = (colors or {}).get(reference, cycle[labels.index(reference) % len(cycle)])
            ax.plot(t[keep], np.asarray(signals[reference])[keep], color=ref_color, alpha=0.45,
                    linewidth=0.7, label=reference)
        ax.plot(t[keep], np.asarray(signals[label])[keep], color=color, label=label, **_LINE)
        ax.set_title(label, fontsize="medium", loc="left", color=color, pad=2)
        if reference is not None and label != reference and reference in signals:
            ax.legend(**{**_LEGEND, "fontsize": "x-small"})     # above the panel, beside its title
    if ylabel:
        fig.supylabel(ylabel)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[keep][0]), float(t[keep][-1]))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def psd_comparison(f, pxx: Mapping[str, object], bands=((0.0, 5.0), (10.0, 20.0)),
                   ylabel: str = "PSD", title: str | None = None, logy: bool = True, *,
                   xlabel: str = "frequency [Hz]",
                   xlim: tuple[float, float] | None = None, colors: Mapping[str, str] | None = None) -> Figure:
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

    Returns:
      The matplotlib figure.
    """
    f = np.asarray(f)
    fig = Figure(figsize=(9.0, 4.2), dpi=DPI)
    ax = fig.subplots()
    ax.grid(True, which="both", alpha=0.3)
    colors = ("tab:green", "tab:orange", "tab:purple", "tab:brown")
    for i, (lo, hi) in enumerate(bands or ()):
        ax.axvspan(lo, hi, color=colors[i % len(colors)], alpha=0.12, linewidth=0, zorder=0)
        ax.text(0.5 * (lo + hi), 0.98, f"{lo:g}-{hi:g} Hz", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize="small", color=colors[i % len(colors)])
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
    fig.tight_layout()
    return fig


def simulate_overview(t, body_accel, suspension_deflection, tyre_deflection, u, *,
                      title: str | None = None, warmup: float | None = None,
                      corners: Sequence[str] = CORNERS, command=None) -> Figure:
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
      warmup: shade ``[t0, t0 + warmup]`` [s] (excluded from the metrics).
      corners: the four corner labels.
      command: shape (N, 4), the controllers' commands [N] of a lagging actuator
        (``Trajectory.command``), drawn thin and dashed behind the delivered force.

    Returns:
      The matplotlib figure.

    Raises:
      ValueError: an array whose shape does not match ``t``.
    """
    t = np.asarray(t)
    acc, d, zt, u = (np.asarray(a) for a in (body_accel, suspension_deflection, tyre_deflection, u))
    command = None if command is None else np.asarray(command)
    for name, a, n in (("body_accel", acc, 3), ("suspension_deflection", d, 4),
                       ("tyre_deflection", zt, 4), ("u", u, 4), *([("command", command, 4)] if command is not None else [])):
        if a.shape != (t.shape[0], n):
            raise ValueError(f"{name} must have shape (N, {n}) = ({t.shape[0]}, {n}); "
                             f"got {a.shape}")
    fig, axes = _figure(4, width=11.0, row_height=2.2)
    for ax in axes[1:]:
        _shade_warmup(ax, float(t[0]), warmup, text=False)

    ax = axes[0]
    h0, = ax.plot(t, acc[:, 0], color="black", label="heave", **_LINE)
    ax.set_ylabel("heave acc. [m/s$^2$]")
    ax2 = ax.twinx()
    h1, = ax2.plot(t, acc[:, 1], color="tab:blue", alpha=0.8, label="pitch (right axis)", **_LINE)
    h2, = ax2.plot(t, acc[:, 2], color="tab:red", alpha=0.8, label="roll (right axis)", **_LINE)
    ax2.set_ylabel("pitch, roll acc. [rad/s$^2$]")
    _shade_warmup(ax2, float(t[0]), warmup, text=True)  # under every line of the row
    ax.set_zorder(ax2.get_zorder() + 1)  # heave drawn over pitch and roll
    ax.patch.set_visible(False)
    for a, cols in ((ax, acc[:, :1]), (ax2, acc[:, 1:])):  # zero of both axes at the same height
        top = float(np.nanmax(np.abs(cols))) if cols.size else 0.0
        a.set_ylim(-1.05 * top, 1.05 * top) if top > 0 else None
    handles = [h0, h1, h2] + (ax2.patches[:1] if warmup else [])
    ax.legend(handles=handles, **_LEGEND)
    ax.set_title("body acceleration", fontsize="medium", loc="left")

    rows = ((axes[1], 1e3 * d, "suspension defl. [mm]", "suspension deflection z$_i$ - zu$_i$ "
             "(+ = extension)"),
            (axes[2], 1e3 * zt, "tyre defl. [mm]", "tyre deflection zu$_i$ - q$_i$"),
            (axes[3], u, "actuator force [N]", "actuator force U$_i$" if command is None else
             "actuator force U$_i$ (dashed: the command U$_{c,i}$, which the lagging actuator follows)"))
    for ax, values, ylabel, heading in rows:
        for j, name in enumerate(corners):
            line, = ax.plot(t, values[:, j], label=name, **_LINE)
            if values is u and command is not None:
                ax.plot(t, command[:, j], color=line.get_color(), lw=0.6, ls="--", alpha=0.7)
        if values is u and command is not None:
            ax.plot([], [], color="0.4", lw=0.6, ls="--", label="command")   # the legend's key
        ax.set_ylabel(ylabel)
        ax.set_title(heading, fontsize="medium", loc="left")
        ax.legend(**_LEGEND)
    if not np.any(u):
        axes[3].text(0.5, 0.75, "no actuator force (U = 0)", transform=axes[3].transAxes,
                     ha="center", va="center", color="0.3",
                     bbox=dict(facecolor="white", edgecolor="0.7", boxstyle="round"))
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def tradeoff(x, y, *, labels: Sequence[str] | None = None, points: Mapping[str, tuple] | None = None,
             xlabel: str = "", ylabel: str = "", title: str | None = None,
             xline: float | None = None, curve_label: str = "swept", curve_color: str = "tab:blue",
             colors: Mapping[str, str] | None = None) -> Figure:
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

    Returns:
      The matplotlib figure.
    """
    fig = Figure(figsize=(7.5, 5.0), dpi=DPI)
    ax = fig.subplots()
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
    fig.tight_layout()
    return fig


class _PlainLogFormatter(ticker.LogFormatterSciNotation):
    """A log axis's tick labels as plain numbers (``2.4``, ``0.5``, ``1e-05``); the ticks it
    labels are the ones matplotlib's default log formatter labels."""

    def __call__(self, x, pos=None):
        return f"{x:.3g}" if super().__call__(x, pos) else ""


def loss_curves(steps, train, val=(), *, title: str | None = None, others: Mapping[str, tuple] | None = None,
                logy: bool = True) -> Figure:
    """Training loss per step, validation loss as markers, and optional other curves.

    Args:
      steps: optimiser steps, shape (K,).
      train: training loss per step, shape (K,).
      val: validation losses ``[(step, loss), ...]``.
      title: figure title.
      others: other curves ``{label: (steps, values)}`` (e.g. a gradient-free baseline at the
        same number of rollouts).
      logy: logarithmic loss axis.

    Returns:
      The matplotlib figure.
    """
    fig = Figure(figsize=(8.0, 4.5), dpi=DPI)
    ax = fig.subplots()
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
    fig.tight_layout()
    return fig


def fronts(curves: Mapping[str, Sequence[tuple]], *, xlabel: str = "", ylabel: str = "", title: str | None = None,
           xline: float | None = None) -> Figure:
    """Trade-off fronts, one line with markers per family.

    Args:
      curves: ``{label: [(x, y), ...]}``.
      xlabel: x-axis label with its unit.
      ylabel: y-axis label with its unit.
      title: figure title.
      xline: x of a vertical criterion line (None: none).

    Returns:
      The matplotlib figure.
    """
    fig = Figure(figsize=(7.5, 5.0), dpi=DPI)
    ax = fig.subplots()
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
    fig.tight_layout()
    return fig


def parameter_trajectories(steps, curves: Mapping[str, Mapping[str, Sequence]], *,
                           units: Mapping[str, str] | None = None, title: str | None = None) -> Figure:
    """The tuned parameters along a tuning run, the companion of :func:`loss_curves`: a panel per
    parameter, a line per scalar of it (a legend for up to 8).

    Args:
      steps: optimiser steps, shape (K,) (0: the start).
      curves: ``{parameter: {scalar's name: values, shape (K,)}}`` (NaN: a step not recorded).
      units: ``{parameter: unit}`` for the panels' titles.
      title: figure title.

    Returns:
      The matplotlib figure.
    """
    ncols = min(max(len(curves), 1), 3)
    nrows = -(-max(len(curves), 1) // ncols)
    fig = Figure(figsize=(3.4 * ncols + 0.8, 1.0 + 2.4 * nrows), dpi=DPI)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    x = np.asarray(steps)
    for ax, (name, lines) in zip(axes, curves.items()):
        ax.grid(True, alpha=0.3)
        for i, (label, values) in enumerate(lines.items()):
            ax.plot(x, np.asarray(values, float), color=f"C{i % 10}", label=label, **_LINE)
        ax.set_title(_label(name, (units or {}).get(name)), fontsize="small", loc="left")
        ax.xaxis.set_major_locator(ticker.MaxNLocator(integer=True))
        if 1 < len(lines) <= 8:
            ax.legend(fontsize="x-small")
    for ax in axes[len(curves):]:
        ax.set_visible(False)
    fig.supxlabel("optimiser step (0: the start)", fontsize="small")
    if title:
        fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    return fig
