"""Matplotlib figures from plain arrays and dicts (floor 1: no physics imported here).

Every function returns a :class:`matplotlib.figure.Figure` built without ``pyplot`` (no global
figure registry, no GUI backend needed: safe under Agg, in threads and in tests); save it with
:func:`jaxsusp.io.save_figure_atomic` or ``fig.savefig``. Inputs are numpy-compatible arrays
(JAX arrays work), time along the first axis of each series.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

__all__ = ["time_histories", "psd_comparison", "simulate_overview", "CORNERS", "DPI", "tradeoff", "loss_curves", "fronts"]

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


def time_histories(t, series: Mapping[str, Mapping[str, object]], channels: Sequence[str],
                   units: Mapping[str, str] | Sequence[str] | None = None, title: str | None = None,
                   *, warmup: float | None = None) -> Figure:
    """One subplot per channel, one line per label, shared time axis.

    Args:
      t: (N,) time [s].
      series: ``{label: {channel: (N,) array}}``, e.g. one entry per controller. A label that
        lacks a channel is skipped in that subplot.
      channels: the channels to plot, top to bottom (also the y-axis names).
      units: ``{channel: unit}`` or a sequence aligned with ``channels`` (shown as ``[unit]``).
      title: figure title.  warmup: shade ``[t0, t0 + warmup]`` [s] as the warm-up.
    """
    t = np.asarray(t)
    channels = list(channels)
    if units is None:
        units = {}
    elif not isinstance(units, Mapping):
        units = dict(zip(channels, units))
    fig, axes = _figure(len(channels))
    for ax, ch in zip(axes, channels):
        _shade_warmup(ax, float(t[0]), warmup, text=ax is axes[0])
        for label, chans in series.items():
            if ch in chans:
                ax.plot(t, np.asarray(chans[ch]), label=label, **_LINE)
        ax.set_ylabel(_label(ch, units.get(ch)))
    axes[0].legend(**_LEGEND)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def psd_comparison(f, pxx: Mapping[str, object], bands=((0.0, 5.0), (10.0, 20.0)),
                   ylabel: str = "PSD", title: str | None = None, logy: bool = True, *,
                   xlabel: str = "frequency [Hz]",
                   xlim: tuple[float, float] | None = None) -> Figure:
    """Power spectral densities of several signals on one axis, frequency bands shaded.

    Args:
      f: (M,) frequencies [Hz].  pxx: ``{label: (M,) PSD}``.
      bands: ``(f_lo, f_hi)`` pairs [Hz] to shade and label (e.g. the body and wheel-hop bands).
      ylabel: y-axis label with its unit, e.g. ``"heave acc. PSD [(m/s^2)^2/Hz]"``.
      logy: logarithmic PSD axis.  xlim: frequency range (default up to 1.5x the highest band).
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
        ax.plot(f, p, label=label, **_LINE)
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
                      corners: Sequence[str] = CORNERS) -> Figure:
    """One run at a glance: four rows against time [s].

    1. body heave acceleration [m/s^2] (left axis), pitch and roll acceleration [rad/s^2] (right);
    2. suspension deflection [mm] of the four corners; 3. tyre deflection [mm]; 4. actuator
       force [N].

    Args:
      t: (N,) time [s].  body_accel: (N, 3) heave [m/s^2], pitch, roll [rad/s^2].
      suspension_deflection, tyre_deflection: (N, 4) [m] (plotted in mm).  u: (N, 4) force [N].
      title: figure title.  warmup: shade ``[t0, t0 + warmup]`` [s] (excluded from the metrics).
      corners: the four corner labels.
    """
    t = np.asarray(t)
    acc, d, zt, u = (np.asarray(a) for a in (body_accel, suspension_deflection, tyre_deflection, u))
    for name, a, n in (("body_accel", acc, 3), ("suspension_deflection", d, 4),
                       ("tyre_deflection", zt, 4), ("u", u, 4)):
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
            (axes[3], u, "actuator force [N]", "actuator force U$_i$"))
    for ax, values, ylabel, heading in rows:
        for j, name in enumerate(corners):
            ax.plot(t, values[:, j], label=name, **_LINE)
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
             xline: float | None = None, curve_label: str = "swept") -> Figure:
    """A trade-off curve ``y(x)`` (e.g. comfort against tyre load as a weight varies), optional
    labelled reference points (other controllers) and a vertical criterion line at ``xline``."""
    fig = Figure(figsize=(7.5, 5.0), dpi=DPI)
    ax = fig.subplots()
    ax.grid(True, alpha=0.3)
    ax.plot(np.asarray(x), np.asarray(y), "o-", color="tab:blue", label=curve_label, **_LINE)
    last = None
    span = float(np.ptp(np.asarray(x))) or 1.0
    for i, text in enumerate(labels or ()):
        if last is not None and abs(float(x[i]) - last) < 0.04 * span:
            continue  # crowded: label only points that stand apart
        last = float(x[i])
        ax.annotate(text, (float(x[i]), float(y[i])), textcoords="offset points", xytext=(4, 4),
                    fontsize="x-small", color="tab:blue")
    markers = "s^vDP*X"
    for j, (name, (px, py)) in enumerate((points or {}).items()):
        ax.plot([px], [py], markers[j % len(markers)], markersize=8, label=name)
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


def loss_curves(steps, train, val=(), *, title: str | None = None, others: Mapping[str, tuple] | None = None,
                logy: bool = True) -> Figure:
    """Training loss per step, validation loss as markers, and optional other curves
    ``{label: (steps, values)}`` (e.g. a gradient-free baseline at the same number of rollouts)."""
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
    ax.set_xlabel("optimiser step (one batch of rollouts each)")
    ax.set_ylabel("loss (passive car = 1 per comfort term)")
    if title:
        ax.set_title(title, fontsize="medium")
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    return fig


def fronts(curves: Mapping[str, Sequence[tuple]], *, xlabel: str = "", ylabel: str = "", title: str | None = None,
           xline: float | None = None) -> Figure:
    """Trade-off fronts ``{label: [(x, y), ...]}``, one line with markers per family."""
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
