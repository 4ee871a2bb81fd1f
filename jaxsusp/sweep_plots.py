"""Figures of a Monte Carlo sweep (floor 5: reads the CSV files :mod:`jaxsusp.sweep` writes).

``summary.csv`` has one row per grid point (controller configuration x road class x speed x
layout x vehicle variant) with ``<metric>_mean``, ``_std``, ``_ci95_lo``, ``_ci95_hi``;
``results.csv`` one row per grid point x road realisation. This module loads them with the
``csv`` module into lists of dicts (:func:`jaxsusp.load_sweep` gives pandas DataFrames) and draws:

* :func:`metric_vs_speed`: one subplot per road class, the mean of a metric against speed, one
  line per controller configuration, the 95% confidence interval of the mean shaded;
* :func:`improvement_heatmap`: the ratio of a controller's mean to the baseline's (passive) on
  the same road class, speed, layout and vehicle variant, road classes x speeds;
* :func:`plot_sweep`: both, for several metrics, written to ``<out_dir>/plots/``.

A *line* is one controller configuration: the controller label plus the values of those
controller parameters (``ctrl_*``), vehicle fields (``vehicle_*``) and the layout that take
several values among the rows of that label, e.g. ``"skyhook-ideal c_sky=2000"`` (:func:`line_labels`,
the CSV files' ``config`` column; in the figures' legends with units, ``"skyhook-ideal c_sky=2000 N s/m"``).
Figures are :class:`matplotlib.figure.Figure` objects built without ``pyplot`` (Agg-safe, no global state);
both figure functions take ``ax=``, the axes to draw into, as :mod:`jaxsusp.plots`'s do.
"""

from __future__ import annotations

import csv
import math
import os
import re
import sys
import textwrap
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure

from . import io
from .metrics import BAND_METRIC, metric_unit
from .plots import DPI, target_axes
from .tables import line_labels

__all__ = ["load_summary", "load_results", "metric_vs_speed", "improvement_heatmap", "improvement_table",
           "plot_sweep", "line_labels", "metric_unit", "available_metrics", "DEFAULT_METRICS"]

#: The metrics :func:`plot_sweep` draws by default (those of them that the sweep kept).
DEFAULT_METRICS = ("heave_acc_rms", "pitch_acc_rms", "roll_acc_rms", "tyre_load_ratio")

_TEXT_COLUMNS = ("controller", "config", "road_class", "layout")   # always kept as text ("1e-05" is a class too)
_NAMES = {
    "heave_acc_rms": "RMS heave acceleration", "heave_acc_peak": "peak heave acceleration",
    "pitch_acc_rms": "RMS pitch acceleration", "pitch_acc_peak": "peak pitch acceleration",
    "roll_acc_rms": "RMS roll acceleration", "roll_acc_peak": "peak roll acceleration",
    "heave_acc_wk_rms": "Wk-weighted RMS heave acceleration",
    "pitch_acc_we_rms": "We-weighted RMS pitch acceleration",
    "roll_acc_we_rms": "We-weighted RMS roll acceleration",
    "heave_vdv_wk": "Wk-weighted heave vibration dose value",
    "susp_defl_rms": "RMS suspension deflection (worst corner)",
    "susp_defl_peak": "peak suspension deflection (worst corner)",
    "tyre_defl_rms": "RMS tyre deflection (worst corner)",
    "tyre_defl_peak": "peak tyre deflection (worst corner)",
    "tyre_load_ratio": "RMS dynamic tyre load / static load (worst corner)",
    "force_rms": "RMS actuator force", "force_peak": "peak actuator force",
    "force_rate_rms": "RMS actuator force rate",
    "power_mean": "mean actuator power",
}
_AXIS = {"tyre_load_ratio": "dyn. / static tyre load"}


# ------------------------------------------------------------------------------------- loading


def _convert(key: str, text: str):
    """A CSV field as bool, int, float or text; an empty field is None."""
    if text == "":
        return None
    if key in _TEXT_COLUMNS:
        return text
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _read_csv(out_dir, name: str) -> list[dict]:
    """``out_dir/name`` as a list of dicts (:func:`_convert`-ed fields).

    Raises:
        ValueError: the file is missing.
        io.BrokenFileError: the file is not UTF-8, not CSV, or has a row with more or fewer fields
            than its header.
    """
    path = os.path.join(os.fspath(out_dir), name)
    if not os.path.isfile(path):
        raise ValueError(f"{out_dir} has no {name}: not a finished sweep output directory (run "
                         f"`jaxsusp sweep FILE --out {out_dir}` first; a multi-host sweep writes it "
                         f"once every shard's chunks are done)")
    fix = f"run `jaxsusp sweep FILE --out {out_dir}` again to write it anew"
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = list(csv.reader(f))
    except UnicodeDecodeError:
        raise io.BrokenFileError(path, "is not UTF-8 text", fix) from None
    except csv.Error as e:
        raise io.BrokenFileError(path, f"is not a CSV file ({e})", fix) from None
    if not lines:
        raise io.BrokenFileError(path, "is empty (no header row)", fix)
    header = lines[0]
    for i, row in enumerate(lines[1:], start=2):
        if len(row) != len(header):
            raise io.BrokenFileError(path, f"line {i} has {len(row)} fields where the header has {len(header)}",
                                     fix)
    return [{k: _convert(k, v) for k, v in zip(header, row)} for row in lines[1:]]


def load_summary(out_dir) -> list[dict]:
    """``<out_dir>/summary.csv`` as a list of dicts, one per grid point.

    Args:
      out_dir: a sweep's output directory.

    Returns:
      The rows: numbers as int/float, ``true``/``false`` as bool, empty fields None,
      ``controller``/``config``/``road_class``/``layout`` as text.

    Raises:
      ValueError: no ``summary.csv`` (not a finished sweep output directory).
      jaxsusp.io.BrokenFileError: a ``summary.csv`` that is not UTF-8 CSV with whole rows.
    """
    return _read_csv(out_dir, "summary.csv")


def load_results(out_dir) -> list[dict]:
    """``<out_dir>/results.csv`` as a list of dicts, one per grid point x realisation.

    Args:
      out_dir: a sweep's output directory.

    Returns:
      The rows, typed as :func:`load_summary`'s; ``diverged`` is a bool, a diverged element's
      metrics are NaN.

    Raises:
      ValueError: no ``results.csv`` (not a finished sweep output directory).
      jaxsusp.io.BrokenFileError: a ``results.csv`` that is not UTF-8 CSV with whole rows.
    """
    return _read_csv(out_dir, "results.csv")


# ------------------------------------------------------------------------------------- metrics


def _pretty(metric: str) -> str:
    m = BAND_METRIC.match(metric)
    if m:
        lo, hi = (s.replace("p", ".") for s in m.group(2, 3))
        return f"RMS {m.group(1)} acceleration, {lo}-{hi} Hz band"
    return _NAMES.get(metric, metric)


def _unit_tex(unit: str | None) -> str:
    if not unit:
        return ""
    return re.sub(r"\^([0-9.]+)", r"$^{\1}$", unit)


def _axis_label(metric: str) -> str:
    unit = metric_unit(metric)
    name = _AXIS.get(metric) or _pretty(metric).replace(" (worst corner)", "").replace(" acceleration", " acc.")
    return f"{name} [{_unit_tex(unit)}]" if unit else name


def available_metrics(rows: Sequence[Mapping]) -> list[str]:
    """The metric names a summary has (columns ``<metric>_mean``).

    Args:
      rows: summary rows (:func:`load_summary`).

    Returns:
      The metric names, in column order.
    """
    keys = rows[0].keys() if rows else ()
    return [k[:-5] for k in keys if k.endswith("_mean")]


def _check(rows: Sequence[Mapping], metric: str) -> None:
    if not rows:
        raise ValueError("the summary has no rows")
    have = available_metrics(rows)
    if metric in have:
        return
    if metric_unit(metric) is not None:
        raise ValueError(f"metric {metric!r} is not in this sweep's summary (the sweep's [sweep] metrics "
                         f"list left it out); available: {', '.join(sorted(have))}")
    raise ValueError(f"unknown metric {metric!r}; available: {', '.join(sorted(have))}")


# --------------------------------------------------------------------------------------- lines


def _classes(rows: Sequence[Mapping]) -> list[str]:
    """Road classes, smoothest first (by Gd(n0))."""
    gd = {}
    for r in rows:
        gd.setdefault(str(r["road_class"]), float(r["gd_n0"]))
    return sorted(gd, key=lambda c: (gd[c], c))


def _class_title(rows: Sequence[Mapping], c: str) -> str:
    gd = next(float(r["gd_n0"]) for r in rows if str(r["road_class"]) == c)
    exp = math.floor(math.log10(gd)) if gd > 0 else 0
    gd_text = f"{gd / 10 ** exp:.3g}$\\cdot$10$^{{{exp}}}$ m$^3$"
    name = f"ISO 8608 class {c}" if re.fullmatch(r"[A-Ha-h]", c) else "road"
    return f"{name}, $G_d(n_0)$ = {gd_text}"


def _match_key(r: Mapping) -> tuple:
    vehicle = tuple(sorted((k, r[k]) for k in r if k.startswith("vehicle_")))
    return (str(r["road_class"]), float(r["speed"]), r["layout"], vehicle)


def improvement_table(rows: Sequence[Mapping], metric: str = "heave_acc_rms", baseline: str = "passive", *,
                      include_baseline: bool = False) -> dict[str, dict[tuple[str, float], float]]:
    """``{configuration: {(road class, speed): mean(metric) / mean(baseline's metric)}}``, by ``config`` label.

    The baseline's value is taken at the same road class, speed, layout and vehicle variant (the
    same roads, by common random numbers). A ratio < 1 means a lower (better) value than the
    baseline; NaN where the baseline is missing, zero or not finite. The baseline's own lines are
    left out unless ``include_baseline`` (they are 1 by construction: a check).

    Args:
      rows: summary rows (:func:`load_summary`).
      metric: the metric name.
      baseline: the baseline's controller label.
      include_baseline: keep the baseline's own lines.

    Returns:
      The ratios (dimensionless).
    """
    _check(rows, metric)
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    if baseline not in controllers:
        raise ValueError(f"no baseline controller {baseline!r} in this sweep; controllers: {', '.join(controllers)}")
    base: dict[tuple, float] = {}
    for r in rows:
        if r["controller"] == baseline:
            key = _match_key(r)
            if key in base:
                raise ValueError(f"the baseline {baseline!r} has several configurations at {key[:3]}; "
                                 f"give each a label of its own in the sweep file")
            base[key] = r.get(f"{metric}_mean")
    table: dict[str, dict] = {}
    for r, label in zip(rows, line_labels(rows)):
        if r["controller"] == baseline and not include_baseline:
            continue
        b, v = base.get(_match_key(r)), r.get(f"{metric}_mean")
        ok = all(isinstance(x, (int, float)) and math.isfinite(x) for x in (b, v)) and b != 0
        table.setdefault(label, {})[(str(r["road_class"]), float(r["speed"]))] = v / b if ok else math.nan
    return table


def _lines(rows: Sequence[Mapping]) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = {}
    for r, label in zip(rows, line_labels(rows, units=True)):
        out.setdefault(label, []).append(r)
    return out


def _wrap(text: str, fig: Figure, chars_per_inch: float = 9.5) -> str:
    width = int(fig.get_figwidth() * chars_per_inch)
    return "\n".join(line for part in text.split("\n") for line in textwrap.wrap(part, width))


def _num(x) -> float:
    return float(x) if isinstance(x, (int, float)) else math.nan


# ------------------------------------------------------------------------------------- figures


def _over_first(ax, title: str) -> None:
    """``title`` above the first of a caller's axes, over that panel's own title."""
    ax.set_title(f"{title}\n{ax.get_title()}" if ax.get_title() else title, fontsize="medium")


def metric_vs_speed(summary_rows: Sequence[Mapping], metric: str = "heave_acc_rms",
                    title: str | None = None, *, ax=None) -> Figure:
    """The mean of ``metric`` against speed, one subplot per road class (smoothest first).

    One line per controller configuration, its 95% confidence interval of the mean shaded.

    Args:
      summary_rows: summary rows (:func:`load_summary`).
      metric: the metric name.
      title: figure title.
      ax: one axes per road class to draw into (one Axes for one class); the legend then goes
        to the first and the title above it. Default: a new figure.

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: an unknown metric or one the summary lacks; an ``ax`` that is not one axes per
        road class.
    """
    rows = list(summary_rows)
    _check(rows, metric)
    classes = _classes(rows)
    lines = _lines(rows)
    ncols = min(len(classes), 4)
    nrows = math.ceil(len(classes) / ncols)

    def new():
        fig = Figure(figsize=(max(6.5, 1.0 + 4.0 * ncols), 1.4 + 3.3 * nrows), dpi=DPI, layout="constrained")
        return fig, fig.subplots(nrows, ncols, squeeze=False).ravel()

    fig, axes, own = target_axes(ax, len(classes), new)
    colors = colormaps["tab10"].colors
    nonnegative = all(not _num(r.get(f"{metric}_mean")) < 0 for r in rows)   # RMS, peaks, ratios
    for ax, c in zip(axes, classes):
        ax.grid(True, alpha=0.3)
        for i, (label, lrows) in enumerate(lines.items()):
            sel = sorted((r for r in lrows if str(r["road_class"]) == c), key=lambda r: float(r["speed"]))
            if not sel:
                continue
            x = np.array([float(r["speed"]) for r in sel])
            y, lo, hi = (np.array([_num(r.get(f"{metric}{s}")) for r in sel])
                         for s in ("_mean", "_ci95_lo", "_ci95_hi"))
            color = colors[i % len(colors)]
            ax.plot(x, y, "o-", color=color, label=label, linewidth=1.2, markersize=4)
            if x.size > 1:
                ax.fill_between(x, lo, hi, color=color, alpha=0.18, linewidth=0)
            else:
                ax.errorbar(x, y, yerr=[y - lo, hi - y], color=color, capsize=3, linewidth=1.0)
        if metric == "tyre_load_ratio":
            ax.axhline(1 / 3, color="0.4", linestyle="--", linewidth=1.0,
                       label="road-holding criterion 1/3")
        ax.set_title(_class_title(rows, c), fontsize="medium")
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel(_axis_label(metric))
        if nonnegative:
            ax.set_ylim(bottom=0.0)
    for ax in axes[len(classes):]:
        ax.remove()
    axes = axes[:len(classes)]
    ns = sorted({int(r["n"]) for r in rows if isinstance(r.get("n"), (int, float))})
    n_text = f"n = {ns[0]}" if len(ns) == 1 else f"n = {ns[0]}-{ns[-1]}" if ns else "n = ?"
    bad = sum(int(r.get("n_diverged") or 0) for r in rows)
    note = f"line: mean over the realisations ({n_text} per point); band: 95% CI of the mean"
    if bad:
        note += f"; {bad} diverged realisations excluded"
    title = title or f"{_pretty(metric)} against speed ({metric})"
    if not own:
        axes[0].legend(fontsize="small", title=note, title_fontsize="x-small")
        _over_first(axes[0], title)
        return fig
    handles, labels = axes[0].get_legend_handles_labels()
    col_width = 0.75 + 0.068 * max(len(t) for t in labels)          # [in] at fontsize "small"
    ncol = max(1, min(len(labels), int(fig.get_figwidth() // col_width)))
    fig.legend(handles, labels, loc="outside lower center", ncol=ncol, fontsize="small",
               title=note, title_fontsize="small", frameon=False)
    fig.suptitle(_wrap(title, fig))
    return fig


def improvement_heatmap(summary_rows: Sequence[Mapping], metric: str = "heave_acc_rms",
                        baseline: str = "passive", *, ax=None) -> Figure:
    """A heat map of ``mean(metric)`` over the baseline's per non-baseline configuration.

    The baseline's value on the same road class, speed, layout and vehicle variant: road classes
    as rows, speeds as columns, the ratios written in the cells, a diverging colour map centred
    at 1 (blue: lower than the baseline, red: higher).

    Args:
      summary_rows: summary rows (:func:`load_summary`).
      metric: the metric name.
      baseline: the baseline's controller label.
      ax: one axes per non-baseline configuration to draw into (one Axes for one); the colour bar
        takes room from them and the title goes above the first. Default: a new figure.

    Returns:
      The matplotlib figure (``ax``'s where given).

    Raises:
      ValueError: no baseline, or no other configuration; an ``ax`` that is not one axes per
        non-baseline configuration.
    """
    rows = list(summary_rows)
    table = improvement_table(rows, metric, baseline)
    if not table:
        raise ValueError(f"the sweep has no controller besides the baseline {baseline!r}: nothing to compare")
    classes = _classes(rows)
    speeds = sorted({float(r["speed"]) for r in rows})
    mats = {label: np.array([[cells.get((c, s), math.nan) for s in speeds] for c in classes])
            for label, cells in table.items()}
    finite = np.concatenate([m[np.isfinite(m) & (m > 0)] for m in mats.values()])
    d = float(np.max(np.abs(np.log(finite)))) if finite.size else 0.0
    d = max(d, math.log(1.05))                      # symmetric in log(ratio): 0.5 as strong as 2
    norm = TwoSlopeNorm(vcenter=1.0, vmin=math.exp(-d), vmax=math.exp(d))
    cmap = colormaps["RdBu_r"].with_extremes(bad="0.85")
    n = len(mats)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    w = max(3.2, 1.4 + 0.85 * len(speeds))
    h = max(2.2, 1.2 + 0.45 * len(classes))

    def new():
        fig = Figure(figsize=(0.8 + w * ncols + 1.0, 1.0 + h * nrows), dpi=DPI, layout="constrained")
        return fig, fig.subplots(nrows, ncols, squeeze=False).ravel()

    fig, axes, own = target_axes(ax, n, new)
    titles = dict(zip(line_labels(rows), line_labels(rows, units=True)))    # config -> with units
    im = None
    for ax, (label, m) in zip(axes, mats.items()):
        im = ax.imshow(np.ma.masked_invalid(m), cmap=cmap, norm=norm, aspect="auto")
        for i in range(len(classes)):
            for j in range(len(speeds)):
                v = m[i, j]
                if not math.isfinite(v):
                    ax.text(j, i, "n/a", ha="center", va="center", fontsize="small", color="0.3")
                    continue
                dark = abs(float(norm(v)) - 0.5) > 0.3
                ax.text(j, i, f"{v:.2f}\n({100 * (v - 1):+.0f}%)", ha="center", va="center", fontsize="small",
                        color="white" if dark else "black")
        ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
        ax.set_yticks(range(len(classes)), classes)
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel("road class")
        ax.set_title(titles[label], fontsize="medium")
    for ax in axes[n:]:
        ax.remove()
    fig.colorbar(im, ax=list(axes[:n]), shrink=0.9, label=f"mean / mean of {baseline} (< 1: lower)")
    title = (f"{_pretty(metric)} relative to {baseline} ({metric})\nsame roads (common random numbers), speed, "
             f"layout and vehicle")
    if own:
        fig.suptitle(_wrap(title, fig, 11.0), fontsize="medium")
    else:
        _over_first(axes[0], title)
    return fig


def _baseline_zero(rows: Sequence[Mapping], metric: str, baseline: str) -> bool:
    """Whether the baseline's mean of ``metric`` is 0 wherever it is given (its ratios all n/a)."""
    values = [r.get(f"{metric}_mean") for r in rows if r["controller"] == baseline]
    values = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return bool(values) and all(v == 0 for v in values)


def plot_sweep(out_dir, metrics: Iterable[str] = DEFAULT_METRICS, *, baseline: str = "passive",
               note: Callable[[str], None] | None = None, formats: Sequence[str] = ("png",),
               dpi: float | None = None) -> list[str]:
    """Write a sweep's figures into ``<out_dir>/plots/``.

    For every metric ``<metric>_vs_speed.<format>`` and ``<metric>_improvement.<format>`` (the
    latter only if the sweep has the ``baseline`` controller and another one, and not for a metric
    whose baseline value is zero everywhere, such as the passive car's force: no ratio to draw),
    in each of ``formats``. With the default ``metrics``, those the sweep did not keep are
    skipped; a metric named explicitly must be in ``summary.csv``.

    Args:
      out_dir: a sweep's output directory.
      metrics: the metric names to plot.
      baseline: the controller label the heat maps divide by.
      note: called with one line per skipped heat map (default: printed on stderr).
      formats: the file formats, each one of :data:`jaxsusp.io.FIGURE_FORMATS`.
      dpi: resolution of the PNG files [dots per inch], > 0 (default: :data:`jaxsusp.plots.DPI`).

    Returns:
      The paths written.

    Raises:
      ValueError: no summary.csv, an unknown metric, a bad format or ``dpi``, or a figure that
        cannot be drawn, before any file is written.
    """
    formats = io.check_figure_formats(formats)
    dpi = io.check_dpi(dpi)
    if note is None:
        note = lambda text: print(text, file=sys.stderr)  # noqa: E731
    rows = load_summary(out_dir)
    if not rows:
        raise ValueError(f"{os.path.join(out_dir, 'summary.csv')} has no rows")
    missing = [c for c in ("controller", "road_class", "speed") if c not in rows[0]]
    if missing:
        raise ValueError(f"{os.path.join(out_dir, 'summary.csv')} has no column {', '.join(missing)}: not the "
                         f"summary of a jaxsusp sweep (jaxsusp sweep FILE --out DIR writes it)")
    if metrics is DEFAULT_METRICS:
        metrics = [m for m in DEFAULT_METRICS if m in available_metrics(rows)]
        if not metrics:
            raise ValueError(f"the sweep in {out_dir} kept none of the default metrics "
                             f"{', '.join(DEFAULT_METRICS)}; name some of: {', '.join(available_metrics(rows))}")
    metrics = [metrics] if isinstance(metrics, str) else list(metrics)
    for m in metrics:
        _check(rows, m)
    name = None
    manifest = os.path.join(out_dir, "manifest.json")
    if os.path.isfile(manifest):   # only the title needs it: a folder without one still plots
        name = io.read_json(manifest, expect=dict, fix=f"run `jaxsusp sweep FILE --out {out_dir} --repair` to "
                                                        f"write it anew").get("sweep")
    controllers = {r["controller"] for r in rows}
    heat = baseline in controllers and len(controllers) > 1
    figures = {}                      # every figure is built before any is saved: an error writes nothing
    for m in metrics:
        title = f"{'sweep ' + name + ': ' if name else ''}{_pretty(m)} against speed ({m})"
        figures[os.path.join(out_dir, "plots", f"{m}_vs_speed.png")] = metric_vs_speed(rows, m, title=title)
        if heat and _baseline_zero(rows, m, baseline):
            note(f"note: no {m}_improvement.{'/'.join(formats)}: {baseline}'s {m} is 0 at every point "
                 f"(no ratio to it)")
        elif heat:
            figures[os.path.join(out_dir, "plots", f"{m}_improvement.png")] = improvement_heatmap(rows, m, baseline)
    return [p for path, fig in figures.items() for p in io.save_figure_atomic(fig, path, formats=formats, dpi=dpi)]
