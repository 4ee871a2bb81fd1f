"""Results as tables: trajectories, metrics, sweeps and tuning runs as pandas DataFrames (and xarray).

Every DataFrame made here carries its columns' units in ``DataFrame.attrs["units"]`` (column ->
unit; ``"-"`` a dimensionless quantity, ``""`` no quantity: a label, an index, a count or a
flag). pandas and xarray are imported inside the functions that need them, so ``import jaxsusp``
and the command line's ``--help`` never import them.

The names of a sweep's CSV columns and their units are defined here too (:func:`line_labels`
names a controller configuration, :func:`column_unit` gives a column's unit), so the files
:mod:`jaxsusp.sweep` writes, its ``columns.json`` sidecar and :func:`load_sweep` agree.
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
import re
from typing import Any, Mapping, Sequence

import numpy as np

from . import io
from .metrics import metric_unit

__all__ = ["TRAJECTORY_COLUMNS", "CONTROLLER_OPTION_UNITS", "COLUMNS_FILE", "SweepTables", "TuneTables",
           "trajectory_frame", "trajectory_dataset", "metrics_frame", "load_sweep", "load_tune", "line_labels",
           "column_unit", "vehicle_unit", "sweep_columns", "trajectory_repr", "trajectory_html", "metrics_repr",
           "metrics_html"]

_CORNERS = ("fl", "fr", "rl", "rr")
_CORNER_NAMES = ("front-left", "front-right", "rear-left", "rear-right")


def _corners(prefix: str, unit: str, what: str) -> tuple:
    return tuple((f"{prefix}_{c}", unit, f"{what}, {n}") for c, n in zip(_CORNERS, _CORNER_NAMES))


#: Trajectory field -> its columns along the last axis: ``(name, unit, description)`` each
#: (corners FL, FR, RL, RR; the body's heave, pitch, roll), as :meth:`Trajectory.to_dataframe` names them.
TRAJECTORY_COLUMNS = {
    "x": (("z", "m", "heave z"), ("theta", "rad", "pitch theta"), ("phi", "rad", "roll phi"))
         + _corners("zu", "m", "wheel height zu")
         + (("dz", "m/s", "heave rate dz"), ("dtheta", "rad/s", "pitch rate dtheta"), ("dphi", "rad/s", "roll rate dphi"))
         + _corners("dzu", "m/s", "wheel rate dzu"),
    "u": _corners("u", "N", "actuator force U acting"),
    "command": _corners("command", "N", "controller force command"),
    "q": _corners("q", "m", "road height under the wheel q"),
    "body_accel": (("heave_acc", "m/s^2", "body heave acceleration"), ("pitch_acc", "rad/s^2", "body pitch acceleration"),
                   ("roll_acc", "rad/s^2", "body roll acceleration")),
    "suspension_deflection": _corners("susp_defl", "m", "suspension deflection z_i - zu_i (positive: extension)"),
    "suspension_velocity": _corners("susp_vel", "m/s", "suspension velocity dz_i - dzu_i (positive: extending)"),
    "tyre_deflection": _corners("tyre_defl", "m", "tyre deflection zu_i - q_i"),
}

#: The unit of each option of the built-in controller kinds a sweep records (its ``ctrl_<name>``
#: columns); a vector option's units are separated by ";" as its values are. An option not
#: listed (a user's controller's) has the unit "".
CONTROLLER_OPTION_UNITS = {
    "c_sky": "N s/m", "ideal": "", "u_max": "N",
    "heave": "-", "pitch": "-", "roll": "-", "susp_defl": "-", "tyre_defl": "-", "force": "-",
    "travel": "m", "force_scale": "N", "speed": "m/s", "model_actuator_tau": "s",
    "k1": "1/s;1/s;1/s", "k0": "1/s^2;1/s^2;1/s^2", "T": "s", "Q": "", "R": "",
    "eta": "m/s^2;rad/s^2;rad/s^2", "eps": "m/s;rad/s;rad/s", "M0": "", "rate": "", "ref_hz": "Hz",
    "ref_zeta": "-", "groundhook": "N s/m", "reference": "", "robust": "", "model_scale_m": "-", "run": "",
}

#: The sidecar of a sweep's output directory: ``{file name: {column: unit}}`` for its CSV files.
COLUMNS_FILE = "columns.json"

#: The columns of a sweep's CSV files that are not metrics, controller options or vehicle fields
_SWEEP_UNITS = {"point": "", "controller": "", "config": "", "road_class": "", "gd_n0": "m^3", "speed": "m/s",
                "layout": "", "realisation": "", "diverged": "", "engine": "", "n": "", "n_diverged": "",
                "seed": "", "key_data": "", "step": ""}
#: columns read as text whatever they hold ("1e-05" is a road class, "0012" a key)
_TEXT = ("controller", "config", "road_class", "layout", "engine", "key_data", "ctrl_reference", "ctrl_robust",
         "ctrl_run")
_STATISTICS = ("_mean", "_std", "_ci95_lo", "_ci95_hi")
_SWEEP_FILES = ("results.csv", "summary.csv", "diverged.csv")


def _pandas():
    import pandas

    return pandas


# ------------------------------------------------------------------------------------ trajectories


def _flat(value, n_batch: int) -> np.ndarray:
    """``value`` (batch..., N, width) as (cars, N, width)."""
    a = np.asarray(value)
    return a.reshape((n_batch,) + a.shape[-2:])


def _trajectory_columns(traj) -> tuple[int, np.ndarray, dict, dict, dict]:
    """``(cars, t, {column: (cars, N) values}, {column: unit}, {column: description})`` of a trajectory."""
    n_batch = math.prod(traj.batch_shape)
    values, units, about = {}, {}, {}
    for field, columns in TRAJECTORY_COLUMNS.items():
        a = _flat(getattr(traj, field), n_batch)
        for i, (name, unit, text) in enumerate(columns):
            values[name], units[name], about[name] = a[..., i], unit, text
    return n_batch, np.asarray(traj.t), values, units, about


def trajectory_frame(traj):
    """A trajectory's time histories as a DataFrame: the time as its index, one column per signal.

    The columns are :data:`TRAJECTORY_COLUMNS`'s: ``z, theta, phi, zu_fl .. zu_rr``, their rates
    ``dz .. dzu_rr``, ``u_fl ..``, ``command_fl ..``, ``q_fl ..``, ``heave_acc, pitch_acc,
    roll_acc``, ``susp_defl_fl ..``, ``susp_vel_fl ..``, ``tyre_defl_fl ..``. A batch is in long
    form: a leading column ``car`` (the flat index over the batch axes, in C order), the N rows of
    car 0, then those of car 1, and so on. ``diverged`` and ``diverged_step`` are per car: see
    :func:`trajectory_dataset`.

    Args:
      traj: a :class:`~jaxsusp.Trajectory` (concrete arrays, not traced).

    Returns:
      A ``pandas.DataFrame`` of ``cars * N`` rows, index ``time`` [s]; ``attrs["units"]`` holds
      every column's unit and ``attrs["dt"]`` the step [s].
    """
    pd = _pandas()
    n_batch, t, values, units, _ = _trajectory_columns(traj)
    data = {name: v.reshape(-1) for name, v in values.items()}
    if traj.batch_shape:
        data = {"car": np.repeat(np.arange(n_batch), t.size), **data}
        units = {"car": "", **units}
    frame = pd.DataFrame(data, index=pd.Index(np.tile(t, n_batch), name="time"))
    frame.attrs["units"] = {"time": "s", **units}
    frame.attrs["dt"] = float(traj.dt)
    return frame


def trajectory_dataset(traj):
    """A trajectory as an ``xarray.Dataset``: one variable per signal, dimensions ``car`` and ``time``.

    The variables are named as :func:`trajectory_frame`'s columns, each with ``units`` and
    ``long_name`` attributes, plus ``diverged`` and ``diverged_step`` per car. One car (no batch
    axes) has the dimension ``time`` only; a batch's ``car`` is the flat index over its axes, in
    C order.

    Args:
      traj: a :class:`~jaxsusp.Trajectory` (concrete arrays, not traced).

    Returns:
      The dataset; its coordinate ``time`` [s], its attribute ``dt`` [s].

    Raises:
      ModuleNotFoundError: xarray is not installed (``pip install xarray``).
    """
    import xarray

    n_batch, t, values, units, about = _trajectory_columns(traj)
    one = not traj.batch_shape
    dims = ("time",) if one else ("car", "time")
    cars = () if one else ("car",)
    shaped = (lambda v: v[0]) if one else (lambda v: v)
    variables = {name: (dims, shaped(v), {"units": units[name], "long_name": about[name]}) for name, v in values.items()}
    variables["diverged"] = (cars, shaped(np.asarray(traj.diverged).reshape(n_batch)),
                             {"units": "", "long_name": "left the model's range at some sample"})
    variables["diverged_step"] = (cars, shaped(np.asarray(traj.diverged_step).reshape(n_batch)),
                                  {"units": "", "long_name": "first sample out of range, -1 where none"})
    coords = {"time": ("time", t, {"units": "s", "long_name": "time"})}
    if not one:
        coords["car"] = ("car", np.arange(n_batch), {"units": "", "long_name": "car (flat batch index)"})
    return xarray.Dataset(variables, coords=coords, attrs={"dt": float(traj.dt)})


# ------------------------------------------------------------------------------------------ metrics


def _metric_arrays(metrics: Mapping) -> tuple[tuple, dict]:
    """``(batch shape, {name: flat values})`` of a metrics mapping whose values share one shape."""
    shapes = {k: np.shape(v) for k, v in metrics.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError("the metrics have different shapes (" + ", ".join(f"{k}: {s}" for k, s in shapes.items())
                         + "); a table needs one value per car for each metric")
    shape = next(iter(shapes.values()), ())
    return shape, {k: np.asarray(v).reshape(-1) for k, v in metrics.items()}


def _metric_unit(name: str) -> str:
    return metric_unit(name) or ""


def metrics_frame(metrics: Mapping):
    """A metrics mapping (:func:`jaxsusp.simulate_metrics`' result) as a DataFrame, one row per car.

    Args:
      metrics: metric name -> array of the batch shape (all the same shape; a scalar per metric
        for one car).

    Returns:
      A ``pandas.DataFrame`` with index ``car`` (the flat index over the batch axes, C order; one
      row for one car) and one column per metric; ``attrs["units"]`` holds their units and
      ``attrs["engine"]`` the engine that ran them (where the mapping records it).

    Raises:
      ValueError: the metrics differ in shape.
    """
    pd = _pandas()
    shape, data = _metric_arrays(metrics)
    frame = pd.DataFrame(data, index=pd.RangeIndex(math.prod(shape), name="car"))
    frame.attrs["units"] = {k: _metric_unit(k) for k in data}
    if getattr(metrics, "engine", None) is not None:
        frame.attrs["engine"] = metrics.engine
    return frame


def _concrete(value) -> np.ndarray | None:
    """``value`` as a numpy array, or None where it has no values (traced, or not an array)."""
    try:
        return np.asarray(value, dtype=float)
    except Exception:      # a repr never raises: a tracer or a placeholder leaf has no numbers to show
        return None


def _shape_text(value) -> str:
    shape = () if isinstance(value, (int, float, np.number)) else getattr(value, "shape", None)
    return type(value).__name__ if shape is None else str(tuple(shape))


def _number(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else str(x)


def _diverged_text(value) -> str:
    a = _concrete(value)
    return "" if a is None else f", {int(np.sum(a > 0))} of {a.size} diverged"


def _kept(flat: Mapping[str, np.ndarray | None]) -> np.ndarray:
    """The cars a summary of the metrics keeps (flat mask): those not diverged, where ``diverged`` says."""
    n = max((a.size for a in flat.values() if a is not None), default=0)
    div = flat.get("diverged")
    return div.reshape(-1) == 0 if div is not None and div.size == n else np.ones(n, bool)


def _mean_interval(a: np.ndarray | None, keep: np.ndarray) -> tuple[float, float, int]:
    """``(mean, half width of its 95% interval, n)`` of the kept finite values (NaN where none)."""
    if a is None or a.size != keep.size:
        return math.nan, math.nan, 0
    v = a.reshape(-1)[keep]
    v = v[np.isfinite(v)]
    mean = float(np.mean(v)) if v.size else math.nan
    half = 1.96 * float(np.std(v, ddof=1)) / math.sqrt(v.size) if v.size > 1 else math.nan
    return mean, half, v.size


def metrics_repr(metrics: Mapping) -> str:
    """One line naming a metrics mapping: its engine, how many metrics, their shape, a key number.

    The key number is the mean RMS heave acceleration (else the first metric's) over the cars
    that did not diverge.

    Args:
      metrics: a :class:`~jaxsusp.engine.result.Metrics` (or any mapping of arrays).

    Returns:
      E.g. ``Metrics(engine='native', 28 metrics, batch (8,): heave_acc_rms mean 0.5123 m/s^2, 0 of 8 diverged)``.
    """
    head = f"Metrics(engine={getattr(metrics, 'engine', None)!r}, {len(metrics)} metrics"
    if not metrics:
        return head + ")"
    shapes = {_shape_text(v) for v in metrics.values()}
    shape = shapes.pop() if len(shapes) == 1 else "of several shapes"
    text = f"{head}, {'one car' if shape == '()' else f'batch {shape}'}"
    key = "heave_acc_rms" if "heave_acc_rms" in metrics else next(iter(metrics))
    flat = {k: _concrete(metrics[k]) for k in (key, "diverged") if k in metrics}
    mean, _, n = _mean_interval(flat[key], _kept(flat))
    if n:
        unit = _metric_unit(key)
        text += f": {key} {'mean ' if n > 1 else ''}{_number(mean)}{' ' + unit if unit else ''}"
    if "diverged" in metrics:
        text += _diverged_text(metrics["diverged"])
    return text + ")"


def _html_table(header: Sequence[str], rows: Sequence[Sequence], caption: str) -> str:
    cell = lambda tag, x: f"<{tag}>{html.escape(str(x))}</{tag}>"  # noqa: E731
    head = "".join(cell("th", h) for h in header)
    body = "".join("<tr>" + "".join(cell("td", x) for x in r) + "</tr>" for r in rows)
    return (f"<table><caption>{html.escape(caption)}</caption><thead><tr>{head}</tr></thead>"
            f"<tbody>{body}</tbody></table>")


def metrics_html(metrics: Mapping) -> str:
    """An HTML table of a metrics mapping: per metric its unit, mean and 95% confidence interval.

    Over the cars that did not diverge (``diverged`` 0) and have a finite value; the interval is
    the mean's, mean +- 1.96 s / sqrt(n), as in a sweep's ``summary.csv`` ("-" for fewer than two
    cars).

    Args:
      metrics: a :class:`~jaxsusp.engine.result.Metrics` (or any mapping of arrays).

    Returns:
      The ``<table>`` markup (its caption: :func:`metrics_repr`).
    """
    flat = {k: _concrete(v) for k, v in metrics.items()}
    keep = _kept(flat)
    show = lambda x: "-" if math.isnan(x) else f"{x:.4g}"  # noqa: E731
    rows = []
    for k, a in flat.items():
        if k not in ("diverged", "diverged_step"):
            mean, half, n = _mean_interval(a, keep)
            rows.append((k, _metric_unit(k), show(mean), show(mean - half), show(mean + half), n))
    return _html_table(("metric", "unit", "mean", "95% CI low", "95% CI high", "n"), rows, metrics_repr(metrics))


# ------------------------------------------------------------------------------------ trajectory repr


def trajectory_repr(traj) -> str:
    """One line naming a trajectory: its batch, its samples, the step and how many cars diverged.

    Args:
      traj: a :class:`~jaxsusp.Trajectory`.

    Returns:
      E.g. ``Trajectory(batch (8,), 2001 samples at dt=0.001 s (2 s), 0 of 8 diverged)``.
    """
    shape = getattr(traj.x, "shape", None)
    if shape is None or len(shape) < 2:
        return f"Trajectory(x {_shape_text(traj.x)}, dt={traj.dt!r} s)"
    batch, n = tuple(shape[:-2]), shape[-2]
    span = (n - 1) * traj.dt
    return (f"Trajectory({'one car' if not batch else f'batch {batch}'}, {n} samples at dt={traj.dt:g} s "
            f"({span:g} s){_diverged_text(traj.diverged)})")


def trajectory_html(traj) -> str:
    """An HTML table of a trajectory's fields: shape, columns and units of each.

    Args:
      traj: a :class:`~jaxsusp.Trajectory`.

    Returns:
      The ``<table>`` markup (its caption: :func:`trajectory_repr`).
    """
    def units(cols):
        return ", ".join(dict.fromkeys(u for _, u, _ in cols))

    def names(cols):
        return ", ".join(c for c, _, _ in cols) if len(cols) <= 4 else f"{cols[0][0]}, {cols[1][0]} .. {cols[-1][0]}"

    rows = [("t", _shape_text(traj.t), "time", "s")]
    rows += [(f, _shape_text(getattr(traj, f)), names(c), units(c)) for f, c in TRAJECTORY_COLUMNS.items()]
    rows += [("diverged", _shape_text(traj.diverged), "left the model's range", "bool"),
             ("diverged_step", _shape_text(traj.diverged_step), "first such sample, -1 where none", "index"),
             ("dt", "()", "integration step", "s")]
    return _html_table(("field", "shape", "columns", "units"), rows, trajectory_repr(traj))


# --------------------------------------------------------------------------------- sweep columns


def _fmt(v) -> str:
    """A column value in a label: a float as short as ``%g`` where that reads back exactly."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, float):
        short = f"{v:g}"
        return short if float(short) == v else repr(v)
    return str(v)


def _param_columns(rows: Sequence[Mapping]) -> list[str]:
    cols: dict[str, None] = {}
    for r in rows:
        cols.update((k, None) for k in r if k.startswith(("ctrl_", "vehicle_")))
    return list(cols) + ["layout"]


def _unit_text(column: str) -> str:
    """`` unit`` of a label's column (`` (unit, unit)`` where a vector's elements differ), or ``""``."""
    units = list(dict.fromkeys(u for u in column_unit(column).split(";") if u not in ("", "-")))
    return "" if not units else f" {units[0]}" if len(units) == 1 else f" ({', '.join(units)})"


def line_labels(rows: Sequence[Mapping], *, units: bool = False) -> list[str]:
    """A configuration label per row: the controller label and what varies among its rows.

    After the controller label, ``name=value`` for every controller parameter, vehicle field or
    layout that varies among the rows of that controller label, separated by spaces
    (``"skyhook-ideal c_sky=2000"``, ``"passive m=1600 actuator_tau=0.01"``; no comma, so the label
    is a CSV field). Over a sweep's grid points this is their ``config`` column, and a line of the
    sweep's figures.

    Args:
      rows: summary or result rows (dicts with ``controller``, ``layout``, ``ctrl_*``, ``vehicle_*``).
      units: each value followed by its unit (``"skyhook-ideal c_sky=2000 N s/m"``), as the figures'
        legends show them.

    Returns:
      One label per row.
    """
    cols = _param_columns(rows)
    by_ctrl: dict[str, list[Mapping]] = {}
    for r in rows:
        by_ctrl.setdefault(r["controller"], []).append(r)
    varying = {c: [k for k in cols if len({_fmt(r.get(k)) for r in rs}) > 1] for c, rs in by_ctrl.items()}
    out = []
    for r in rows:
        parts = [f"{k.split('_', 1)[1] if k != 'layout' else k}={_fmt(r.get(k))}"
                 + (_unit_text(k) if units and r.get(k) is not None and k != "layout" else "")
                 for k in varying[r["controller"]]]
        out.append(" ".join([r["controller"], *parts]))
    return out


def vehicle_unit(field: str) -> str:
    """The unit of a :class:`~jaxsusp.VehicleParams` field, from its documentation.

    Args:
      field: the field's name, e.g. ``"c1"``.

    Returns:
      Its unit, e.g. ``"N s/m"``; ``""`` for a flag (``tyre_liftoff``) or an unknown name.
    """
    from .params import VehicleParams

    doc = next((f.metadata.get("doc", "") for f in dataclasses.fields(VehicleParams) if f.name == field), "")
    m = re.search(r"\[([^\]]+)\]", doc)
    return m.group(1) if m else ""


def column_unit(column: str) -> str:
    """The unit of a column of a sweep's CSV files.

    Args:
      column: its name: a point's column (``speed``, ``gd_n0``, ...), ``ctrl_<option>``
        (:data:`CONTROLLER_OPTION_UNITS`), ``vehicle_<field>`` (:func:`vehicle_unit`), a metric or
        ``<metric>_mean`` / ``_std`` / ``_ci95_lo`` / ``_ci95_hi``.

    Returns:
      The unit (``"-"``: dimensionless; ``""``: a label, index, count, flag, or an unknown column).
    """
    if column in _SWEEP_UNITS:
        return _SWEEP_UNITS[column]
    if column.startswith("ctrl_"):
        return CONTROLLER_OPTION_UNITS.get(column[len("ctrl_"):], "")
    if column.startswith("vehicle_"):
        return vehicle_unit(column[len("vehicle_"):])
    unit = metric_unit(column)
    for suffix in _STATISTICS:
        if unit is None and column.endswith(suffix):
            unit = metric_unit(column[:-len(suffix)])
    return unit or ""


def sweep_columns(headers: Mapping[str, Sequence[str]]) -> dict:
    """The content of a sweep's :data:`COLUMNS_FILE`: every column's unit, file by file.

    Args:
      headers: file name -> its columns, e.g. ``{"results.csv": [...], ...}``.

    Returns:
      ``{file name: {column: unit}}``.
    """
    return {name: {c: column_unit(c) for c in cols} for name, cols in headers.items()}


# ---------------------------------------------------------------------------------- sweep loading


@dataclasses.dataclass(frozen=True)
class SweepTables:
    """A finished sweep's tables (:func:`load_sweep`), each a ``pandas.DataFrame`` whose
    ``attrs["units"]`` maps every column to its unit.

    Attributes:
      results: ``results.csv``: one row per grid point x realisation (the point's columns,
        ``config``, ``realisation``, every metric, ``diverged`` (bool), ``engine``).
      summary: ``summary.csv``: one row per grid point (``n``, ``n_diverged``, ``engine``, per metric
        ``<metric>_mean``, ``_std``, ``_ci95_lo``, ``_ci95_hi``).
      diverged: ``diverged.csv``: one row per diverged (point, realisation) with its ``seed``,
        road key ``key_data`` and ``step``; no rows when nothing diverged.
    """

    results: Any
    summary: Any
    diverged: Any

    def __repr__(self):
        return (f"SweepTables(results {self.results.shape[0]} rows, summary {self.summary.shape[0]} rows, "
                f"diverged {self.diverged.shape[0]} rows)")


def _missing(out_dir, name: str, command: str) -> ValueError:
    return ValueError(f"{out_dir} has no {name}: not a finished {command} output directory (run "
                      f"`jaxsusp {command} FILE --out {out_dir}` first)")


def _read_frame(out_dir, name: str, command: str, fix: str):
    """``out_dir/name`` read by pandas; the text columns as text, booleans as bool ("boolean" with gaps)."""
    pd = _pandas()
    path = os.path.join(os.fspath(out_dir), name)
    if not os.path.isfile(path):
        raise _missing(out_dir, name, command)
    try:
        frame = pd.read_csv(path, dtype={c: str for c in _TEXT}, encoding="utf-8")
    except UnicodeDecodeError:
        raise io.BrokenFileError(path, "is not UTF-8 text", fix) from None
    except pd.errors.EmptyDataError:
        raise io.BrokenFileError(path, "is empty (no header row)", fix) from None
    except pd.errors.ParserError as e:
        raise io.BrokenFileError(path, f"is not a CSV file with whole rows ({' '.join(str(e).split())})",
                                 fix) from None
    for c in frame.columns:
        if frame[c].dtype == object:
            values = frame[c].dropna()
            if len(values) and all(isinstance(v, (bool, np.bool_)) for v in values):
                frame[c] = frame[c].astype("boolean" if len(values) < len(frame) else bool)
    return frame


def _units_of(out_dir, name: str, frame, sidecar: dict | None) -> None:
    given = (sidecar or {}).get(name) or {}
    frame.attrs["units"] = {c: given[c] if c in given else column_unit(c) for c in frame.columns}


def load_sweep(out_dir) -> SweepTables:
    """A finished sweep's ``results.csv``, ``summary.csv`` and ``diverged.csv`` as DataFrames.

    Every frame's ``attrs["units"]`` maps its columns to their units, read from the directory's
    :data:`COLUMNS_FILE` (or, in a directory without one, :func:`column_unit`'s). Text columns
    (``controller``, ``config``, ``road_class``, ``layout``, ``engine``, ``key_data``) stay text,
    booleans (``diverged``, ``ctrl_ideal``, ``vehicle_tyre_liftoff``) load as bool (pandas'
    nullable ``"boolean"`` where some rows have none), a diverged element's metrics are NaN. An
    empty ``diverged`` has the columns of ``results`` it shares, with their types.

    Args:
      out_dir: the output directory of a finished ``jaxsusp sweep`` (:func:`jaxsusp.sweep.run_sweep`).

    Returns:
      The tables: ``.results``, ``.summary``, ``.diverged``.

    Raises:
      ValueError: a file is missing (not a finished sweep output directory).
      jaxsusp.io.BrokenFileError: a file that is not UTF-8 CSV with whole rows, or a broken
        ``columns.json``.
    """
    fix = f"run `jaxsusp sweep FILE --out {out_dir}` again to write it anew"
    frames = {name: _read_frame(out_dir, name, "sweep", fix) for name in _SWEEP_FILES}
    sidecar_path = os.path.join(os.fspath(out_dir), COLUMNS_FILE)
    sidecar = io.read_json(sidecar_path, expect=dict, fix=fix) if os.path.isfile(sidecar_path) else None
    results, diverged = frames["results.csv"], frames["diverged.csv"]
    if diverged.empty:        # a header only: give its columns their types
        ints = {c: "int64" for c in ("seed", "step") if c in diverged.columns}
        shared = {c: results[c].dtype for c in diverged.columns if c in results.columns}
        frames["diverged.csv"] = diverged.astype({**shared, **ints})
    for name, frame in frames.items():
        _units_of(out_dir, name, frame, sidecar)
    return SweepTables(results=frames["results.csv"], summary=frames["summary.csv"],
                       diverged=frames["diverged.csv"])


# ----------------------------------------------------------------------------------- tune loading


@dataclasses.dataclass(frozen=True)
class TuneTables:
    """A finished tuning run's tables (:func:`load_tune`), each a ``pandas.DataFrame`` whose
    ``attrs["units"]`` maps every column to its unit.

    Attributes:
      history: one row per optimiser step: ``step``, ``train_loss``, ``val_loss`` (NaN where the
        step was not evaluated) and, where the run wrote ``history.csv``, its further columns
        (the tuned parameters along the run).
      parameters: one row per tuned number, index ``parameter`` (``c_sky``, ``vehicle.c1``; a
        vector's elements ``k1[0]``, ``k1[1]``, ...): its ``unit`` (the unit of ``before`` and
        ``after``, row by row), ``before`` (the start) and ``after`` (tuned) values and their
        ``ratio``.
      validation: one row per validation metric, index ``metric``: ``unit``, ``before``,
        ``after`` and ``ratio`` (the ``loss`` first).
    """

    history: Any
    parameters: Any
    validation: Any

    def __repr__(self):
        return (f"TuneTables(history {self.history.shape[0]} steps, parameters {self.parameters.shape[0]} numbers, "
                f"validation {self.validation.shape[0]} metrics)")


def _parameter_unit(name: str) -> str:
    if name.startswith("vehicle."):
        return vehicle_unit(name[len("vehicle."):])
    return CONTROLLER_OPTION_UNITS.get(name, "")


def _parameter_rows(start: Mapping, tuned: Mapping) -> list[dict]:
    rows = []
    for name, after in tuned.items():
        a, b = np.asarray(after, dtype=float), np.asarray(start.get(name, np.nan), dtype=float)
        b = np.broadcast_to(b, a.shape)
        units = _parameter_unit(name).split(";")
        for k, idx in enumerate(np.ndindex(a.shape)):
            label = name if not a.shape else f"{name}[{','.join(map(str, idx))}]"
            unit = units[k] if len(units) == a.size else units[0] if len(units) == 1 else ""
            rows.append(dict(parameter=label, unit=unit, before=float(b[idx]), after=float(a[idx])))
    return rows


def _ratio(frame):
    before = frame["before"].where(frame["before"] != 0)
    frame["ratio"] = frame["after"] / before
    return frame


def load_tune(out_dir) -> TuneTables:
    """A finished tuning run's loss history, tuned parameters and validation metrics as DataFrames.

    The history is ``history.csv`` where the run wrote one, else the one in ``checkpoint.npz``
    (step, training and validation loss); the parameters and the validation metrics before and
    after tuning are ``tuned_parameters.json``'s.

    Args:
      out_dir: the output directory of a finished ``jaxsusp tune`` (:func:`jaxsusp.tune.run_recipe`).

    Returns:
      The tables: ``.history``, ``.parameters``, ``.validation``.

    Raises:
      ValueError: no ``tuned_parameters.json``, or neither ``history.csv`` nor ``checkpoint.npz``
        (not a finished tuning output directory).
      jaxsusp.io.BrokenFileError: one of those files is unreadable or not what it should hold.
    """
    pd = _pandas()
    fix = f"run `jaxsusp tune RECIPE --out {out_dir}` again to write it anew"
    path = os.path.join(os.fspath(out_dir), "tuned_parameters.json")
    if not os.path.isfile(path):
        raise _missing(out_dir, "tuned_parameters.json", "tune")
    saved = io.read_json(path, expect=dict, fix=fix)
    if not (isinstance(saved.get("tuned"), dict) and isinstance(saved.get("start"), dict)):
        raise io.BrokenFileError(path, "has no 'start' and 'tuned' parameter tables: not a tuning result", fix)
    if os.path.isfile(os.path.join(os.fspath(out_dir), "history.csv")):
        history = _read_frame(out_dir, "history.csv", "tune", fix)
    else:
        ckpt = os.path.join(os.fspath(out_dir), "checkpoint.npz")
        if not os.path.isfile(ckpt):
            raise _missing(out_dir, "history.csv or checkpoint.npz", "tune")
        h = io.load_npz(ckpt, fix=fix).get("history")
        if h is None or h.ndim != 2 or h.shape[1] != 3:
            raise io.BrokenFileError(ckpt, "holds no history of rows (step, train, val)", fix)
        history = pd.DataFrame({"step": h[:, 0].astype(np.int64), "train_loss": h[:, 1], "val_loss": h[:, 2]})
    history.attrs["units"] = {c: "" if c == "step" else "-" if c.endswith("_loss") else _parameter_unit(c)
                              for c in history.columns}
    parameters = _ratio(pd.DataFrame(_parameter_rows(saved["start"], saved["tuned"]),
                                     columns=["parameter", "unit", "before", "after"]).set_index("parameter"))
    parameters.attrs["units"] = {"unit": "", "before": "(unit column)", "after": "(unit column)", "ratio": "-"}
    before, after = saved.get("validation_before") or {}, saved.get("validation_after") or {}
    rows = [dict(metric=k, unit="-" if k == "loss" else _metric_unit(k), before=float(before.get(k, math.nan)),
                 after=float(v)) for k, v in after.items() if isinstance(v, (int, float))]
    validation = _ratio(pd.DataFrame(rows, columns=["metric", "unit", "before", "after"]).set_index("metric"))
    validation.attrs["units"] = dict(parameters.attrs["units"])
    return TuneTables(history=history, parameters=parameters, validation=validation)
