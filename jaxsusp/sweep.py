"""Batch Monte Carlo sweeps: a grid over controllers, roads, speeds and vehicle variants, run in
jitted, device-sharded chunks with the roads and the metrics generated inside the rollout,
written atomically chunk by chunk so an interrupted sweep resumes without losing work.

A sweep file (TOML, see docs/sweeps.md)::

    [sweep]       name, seed, realisations, duration, dt, warmup, precision, metrics, bands
    [road]        classes = ["A", "C"], speeds = [10, 20], layouts = ["delayed"]
    [vehicle]     any VehicleParams field, a value or a list (a grid axis), e.g. m = [1280, 1600]
    [[controller]] kind = "passive" | "skyhook" | "lqr" | "psmc" | "preview_lqr", with its parameters (a list of
                  scalars is a grid axis; vector parameters take a list, a list of lists is a grid),
                  kind = "package.module:factory", a user's factory (jaxsusp.controllers.make, looked
                  up in the sweep file's folder first) with its options (a list is a grid axis),
                  or kind = "tuned", run = "runs/psmc": the result of a ``jaxsusp tune`` run

Every realisation's road noise derives from the sweep seed and the realisation index alone
(``fold_in(PRNGKey(seed), r)``): every grid point sees the same road realisations (common random
numbers, so differences between controllers are not blurred by different roads), and no result
depends on the chunk size, the device count or the order of execution.

The work plan, which (point, realisation) elements each chunk holds, is a function of the sweep
file alone (``[sweep] chunk_size``), never of the devices, the hosts or ``--shard``; every chunk
file records its range and the sweep's digest, and the results are assembled only when the chunks
hold every element exactly once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import itertools
import json
import math
import os
import re
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import config, controllers, io, limits, road, tables
from ._progress import Progress
from .config import Field, Spec
from .controllers.make import factory_source, is_import_path, make
from .metrics import SUMMARY_UNITS
from .params import VehicleParams
from .integrate import control_steps, time_grid_problem
from .simulate import simulate, simulate_metrics
from .streaming import band_name, bands_problem
from .tune import load_tuned

__all__ = ["SweepDefinition", "GridPoint", "load_definition", "run_sweep", "summarise", "point_columns",
           "CONTROLLER_KINDS"]

CONTROLLER_KINDS = ("passive", "skyhook", "lqr", "psmc", "preview_lqr", "tuned")
#: (point, realisation) elements per chunk unless the recipe's ``[sweep] chunk_size`` says otherwise:
#: a constant, so the work plan never depends on the machine, its devices or ``--shard``
DEFAULT_CHUNK_SIZE = 1024
#: the most grid points a sweep file may define (counted before the grid is expanded)
MAX_POINTS = 100_000

_SWEEP = Spec({
    "name": Field((str,), "sweep name", default="sweep"),
    "seed": Field((int,), "PRNG seed of the roads", default=0,
                  check=lambda v: None if 0 <= v < 2 ** 32 else f"{v} must be in [0, 2^32)"),
    # realisation indices are folded into the road keys as 32-bit integers
    "realisations": Field((int,), "road realisations per grid point", required=True,
                          check=lambda v: None if 1 <= v <= 2 ** 31 else f"{v} must be in [1, 2^31]"),
    "duration": Field((float,), "simulated time per realisation [s]", required=True, check=config.positive),
    "dt": Field((float,), "integration step [s]", default=1e-3, check=config.positive),
    "warmup": Field((float,), "initial time dropped from the metrics [s]", default=2.0, check=config.nonnegative),
    "control_dt": Field((float,), "control period [s]", default=None, check=config.positive),
    "precision": Field((str,), "float32 or float64", default="float32",
                       check=config.one_of("float32", "float64")),
    "metrics": Field((list,), "metric names to keep (default all)", default=None),
    "bands": Field((list,), "frequency bands [Hz] for band RMS", default=[[0.0, 5.0], [10.0, 20.0]]),
    "chunk_steps": Field((int,), "time steps per road chunk inside the rollout", default=1000,
                         check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "chunk_size": Field((int,), "(point, realisation) elements per chunk of the work plan",
                        default=DEFAULT_CHUNK_SIZE,
                        check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
})
_ROAD = Spec({
    "classes": Field((str, float), "ISO 8608 classes or Gd(n0) [m^3]", default="C", list_ok=True,
                     check=lambda v: _road_class_problem(v)),
    "speeds": Field((float,), "vehicle speeds [m/s]", default=20.0, list_ok=True, check=config.positive),
    "layouts": Field((str,), "wheel layouts", default="delayed", list_ok=True,
                     check=config.one_of(*road.LAYOUTS)),
})
_VEHICLE = config.vehicle_spec(list_ok=True)
_VEC = dict(k1=3, k0=3, Q=3, R=4, eta=3, eps=3)
_VEC_ZERO_OK = ("eta",)                 #: vector parameters whose elements may be 0 (the rest: > 0)


def _csv_text(v) -> str | None:
    """A label is a CSV field of results.csv: refuse the characters io's CSV writer refuses."""
    bad = sorted({c for c in v if c in io.CSV_FORBIDDEN})
    return (f"{v!r} contains {', '.join(map(repr, bad))}; a label may not contain a comma, quote or "
            f"newline (it is a field of results.csv)") if bad else None


_LABEL = Field((str,), "label of the configuration (default: the kind)", check=_csv_text)
#: the defaults of skyhook's options, recorded in every skyhook point (its ctrl_* columns): the factory's
_SKYHOOK = {k: v.default for k, v in inspect.signature(controllers.skyhook).parameters.items()}
_CONTROLLERS = {
    "passive": Spec({"kind": Field((str,)), "label": _LABEL}),
    "skyhook": Spec({"kind": Field((str,)), "label": _LABEL,
                     "c_sky": Field((float,), "skyhook damping [N s/m]", default=_SKYHOOK["c_sky"], list_ok=True,
                                    check=config.nonnegative),
                     "ideal": Field((bool,), "ideal form (cancel c1)", default=_SKYHOOK["ideal"], list_ok=True),
                     "u_max": Field((float,), "force limit [N]", list_ok=True, check=config.positive)}),
    "lqr": Spec({"kind": Field((str,)), "label": _LABEL,
                 **{w: Field((float,), f"LQR weight on {w}", list_ok=True, check=config.nonnegative)
                    for w in ("heave", "pitch", "roll", "susp_defl", "tyre_defl")},
                 "force": Field((float,), "LQR weight on force", list_ok=True, check=config.positive),
                 **{w: Field((float,), w, list_ok=True, check=config.positive)
                    for w in ("travel", "force_scale", "speed", "u_max")},
                 "model_actuator_tau": Field((float,), "actuator lag the design assumes [s] (default: the car's; "
                                             "0: ideal actuators)", list_ok=True, check=config.nonnegative)}),
    "preview_lqr": Spec({"kind": Field((str,)), "label": _LABEL,
                         **{w: Field((float,), f"preview LQR weight on {w}", list_ok=True, check=config.nonnegative)
                            for w in ("heave", "pitch", "roll", "susp_defl", "tyre_defl")},
                         "force": Field((float,), "preview LQR weight on force", list_ok=True, check=config.positive),
                         **{w: Field((float,), w, list_ok=True, check=config.positive)
                            for w in ("travel", "force_scale", "speed", "u_max")},
                         "lookahead": Field((float,), "look-ahead sensor's distance ahead of the front wheels [m]",
                                            list_ok=True, check=config.nonnegative),
                         "wheelbase": Field((bool,), "preview the rear wheels from the front tracks (delayed "
                                            "layout)", list_ok=True),
                         "noise": Field((float,), "measurement noise of the preview [m]", list_ok=True,
                                        check=config.nonnegative),
                         "dt": Field((float,), "control period the design samples at [s] (default: the sweep's)",
                                     check=config.positive),
                         "model_actuator_tau": Field((float,), "actuator lag the design assumes [s] (default: the "
                                                     "car's; 0: ideal actuators)", list_ok=True,
                                                     check=config.nonnegative)}),
    "tuned": Spec({"kind": Field((str,)),
                   "label": Field((str,), "label of the configuration (default: the run directory's name)",
                                  check=_csv_text),
                   "run": Field((str,), "output directory of a `jaxsusp tune` run (relative: to the working "
                                "directory)", required=True, list_ok=True, check=_csv_text)}),
    "psmc": Spec({"kind": Field((str,)), "label": _LABEL,
                  **{k: Field((list,), f"PSMC {k} ({n} values; a list of lists is a grid axis)")
                     for k, n in _VEC.items()},
                  **{k: Field((float,), f"PSMC {k}", list_ok=True, check=config.positive)
                     for k in ("T", "M0", "ref_hz", "ref_zeta", "u_max")},
                  **{k: Field((float,), f"PSMC {k}", list_ok=True, check=config.nonnegative)
                     for k in ("rate", "groundhook")},
                  "reference": Field((str,), "lowpass or zero", list_ok=True, check=config.one_of("lowpass", "zero")),
                  "robust": Field((str,), "sat or sign", list_ok=True, check=config.one_of("sat", "sign")),
                  "model_scale_m": Field((float,), "controller's sprung mass / plant's", list_ok=True,
                                         check=config.positive),
                  "model_actuator_tau": Field((float,), "actuator lag the prediction assumes [s] (default: the "
                                              "car's; 0: the article's law)", list_ok=True,
                                              check=config.nonnegative)}),
}
#: static options: points that differ in one are compiled apart (a tuned run: its own program)
_STATIC = {"skyhook": ("ideal",), "psmc": ("reference", "robust"), "lqr": (), "passive": (), "tuned": ("run",),
           "preview_lqr": ("lookahead", "wheelbase", "noise", "dt", "speed")}


def _road_class_problem(v):
    try:
        road.gd_n0(v)
    except ValueError as e:
        return str(e)
    return None


@dataclasses.dataclass(frozen=True)
class GridPoint:
    """One point of the grid: a controller configuration, a road, a vehicle variant."""

    index: int
    controller: str                     #: label
    kind: str
    ctrl_params: tuple                  #: ((name, value), ...) incl. static ones
    road_class: Any
    gd: float
    speed: float
    layout: str
    vehicle: tuple                      #: ((field, value), ...) of the varied fields
    #: the folder a user's kind (an import path) is looked up in first: the sweep file's
    base_dir: str | None = None
    #: a user's kind: its controller's structure (static fields, leaf shapes), which its group shares
    structure: str = ""

    def group(self) -> tuple:
        statics = (tuple((k, v) for k, v in self.ctrl_params if k in _STATIC[self.kind]) if self.kind in _STATIC
                   else (("structure", self.structure),))
        vehicle = dict(self.vehicle)   # static structure: the tyre model, and whether the actuator lags
        if self.kind == "preview_lqr":  # its horizons, static sizes, follow the design speed and the wheelbase
            statics += (("design_speed", dict(self.ctrl_params).get("speed", self.speed)),
                        ("a", vehicle.get("a")), ("b", vehicle.get("b")))
        return (self.kind, statics, self.layout, vehicle.get("tyre_liftoff", False), "actuator_tau" in vehicle)

    def columns(self) -> dict:
        cols = dict(point=self.index, controller=self.controller, road_class=str(self.road_class),
                    gd_n0=self.gd, speed=self.speed, layout=self.layout)
        for k, v in self.ctrl_params:
            cols[f"ctrl_{k}"] = v if not isinstance(v, list) else ";".join(map(_number_text, v))
        for k, v in self.vehicle:
            cols[f"vehicle_{k}"] = v
        return cols


@dataclasses.dataclass(frozen=True)
class SweepDefinition:
    """A validated sweep file: its settings and the grid points (:func:`load_definition`)."""

    path: str
    text: str
    name: str
    seed: int
    realisations: int
    duration: float
    dt: float
    warmup: float
    control_dt: float | None
    precision: str
    metrics: tuple | None
    bands: tuple
    chunk_steps: int
    points: tuple
    #: (point, realisation) elements per chunk of the work plan
    chunk_size: int = DEFAULT_CHUNK_SIZE
    #: the content of every tuned run's tuned_parameters.json the sweep reads ("" without one)
    tuned_text: str = ""
    #: the source of every user's factory the sweep names ("" without one)
    code_text: str = ""

    @property
    def digest(self) -> str:
        """Identifies the results: the file's content and that of the tuned runs and the users'
        controller modules it reads (so a changed sweep, a run tuned again or an edited controller
        never mixes results)."""
        return hashlib.sha256((self.text + self.tuned_text + self.code_text).encode()).hexdigest()[:16]


def _number_text(x: float) -> str:
    """``x`` as short as ``%g`` where that reads back as ``x``, else its round-trip ``repr``."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def _grid_values(value):
    """A scalar parameter's value as a list of grid values."""
    return value if isinstance(value, list) else [value]


def _vector_grid(value: list) -> list:
    """A vector parameter's grid values: a flat list is one value, a list of lists one per entry."""
    return value if value and all(isinstance(v, list) for v in value) else [value]


def _vector_problem(v, n: int, zero_ok: bool) -> str | None:
    """Why ``v`` is not a vector of ``n`` finite numbers > 0 (>= 0 if ``zero_ok``), or None."""
    what = f"must be {n} {'non-negative' if zero_ok else 'positive'} numbers"
    if any(isinstance(x, list) for x in v):
        return (f"{v!r} mixes numbers and lists: give one vector [a, b, ...] of {n} numbers, or a "
                f"list of such vectors (a grid axis)")
    if len(v) != n:
        return f"{v!r} {what}"
    for i, x in enumerate(v):
        if not config.is_of_types(x, (float,)):
            return f"{v!r} {what}: element {i} is {type(x).__name__} {x!r}"
        if not (math.isfinite(x) and (x >= 0 if zero_ok else x > 0)):
            return f"{v!r} {what}: element {i} is {x!r}"
    return None


def _check_vector(doc, where: tuple, value: list, n: int, zero_ok: bool) -> list:
    """A PSMC vector parameter's grid as lists of floats; errors name the key and the line."""
    grid = _vector_grid(value)
    for v in grid:
        problem = _vector_problem(v, n, zero_ok)
        if problem:
            raise doc.error(where, problem)
    grid = [[float(x) for x in v] for v in grid]
    problem = config.repeated(grid)
    if problem:
        raise doc.error(where, problem)
    return grid


def _road_classes(doc, value) -> list:
    """The road classes: letters upper-case (as the CLI's --road-class), no road given twice."""
    classes = [c.strip().upper() if isinstance(c, str) else c for c in _grid_values(value)]
    problem = config.repeated([road.gd_n0(c) for c in classes],
                              show=lambda gd: f"Gd(n0) = {gd:g} m^3")
    if problem:
        raise doc.error(("road", "classes"), f"{value!r}: {problem}")
    return classes


def _time_problems(sw: dict, given: dict) -> tuple | None:
    """``(key, message)`` if the run's time grid does not fit together (duration, control period,
    warm-up: :func:`~jaxsusp.integrate.time_grid_problem`; road chunks), else None: the checks the
    rollout would otherwise make after compiling."""
    problem = time_grid_problem(sw["duration"], sw["dt"], sw["warmup"], sw["control_dt"])
    if problem:
        return problem
    n_sub = control_steps(sw["dt"], sw["control_dt"])
    chunk = min(sw["chunk_steps"], int(round(sw["duration"] / sw["dt"])))
    if chunk % n_sub:
        default = "" if "chunk_steps" in given else " (the default)"
        return ("chunk_steps" if "chunk_steps" in given else "control_dt",
                f"chunk_steps = {sw['chunk_steps']}{default} is not a multiple of the {n_sub} steps per "
                f"control period (control_dt = {sw['control_dt']:g} s); set chunk_steps to a multiple of {n_sub}")
    return None


def _controller_problem(kind: str, cp: tuple, base_dir=None) -> tuple | None:
    """``(key or None, message)`` if the configuration's controller (built for the paper's car)
    fails its own validation, else None: every range check the controller makes, before compiling.
    A user's kind may also fail with a ``TypeError`` (an option its factory does not take)."""
    user = is_import_path(kind)
    try:
        _controller_of(kind, dict(cp), VehicleParams.paper(), speed=20.0, base_dir=base_dir).validate()
    except (ValueError, TypeError) as e:
        if not user and isinstance(e, TypeError):
            raise
        text = " ".join(str(e).split()) or type(e).__name__
        m = re.search(r"keyword argument '(\w+)'", text) if user else re.match(rf"{kind}\.(\w+)", text)
        if user and m is None:
            m = re.search(r"\w+\.(\w+) = ", text)          # "hybrid.c_gnd = ...": the option's own line
        key = m.group(1) if m and m.group(1) in dict(cp) else None
        return key, text
    return None


def _user_structure(kind: str, cp: tuple, base_dir) -> str:
    """A user's configuration's controller structure (its static fields and leaf shapes, built for
    the paper's car): the points of one group are stacked, so they must share it."""
    ctrl = _controller_of(kind, dict(cp), VehicleParams.paper(), speed=20.0, base_dir=base_dir)
    leaves, treedef = jax.tree_util.tree_flatten(ctrl)
    return repr((str(treedef), [tuple(np.shape(x)) for x in leaves]))


def _user_options(doc, where: tuple, table: dict) -> dict:
    """A user's kind's options (every key but ``kind`` and ``label``) as grid values: a list is a grid
    axis of its entries (a vector option's value is a list: ``[[1, 2, 3, 4]]`` is one value)."""
    params = {}
    for k, v in table.items():
        if k in ("kind", "label"):
            continue
        values = _grid_values(v)
        if not values:
            raise doc.error(where + (k,), "an empty list has no values to sweep")
        for x in values:
            flat = x if isinstance(x, list) else [x]
            if not all(isinstance(y, (bool, int, float, str, list)) for y in flat):
                raise doc.error(where + (k,), f"{x!r} is not a number, bool, string or list of them; allowed: "
                                              f"one such value, or a list of them (a grid axis)")
        problem = config.repeated(values)
        if problem:
            raise doc.error(where + (k,), problem)
        params[k] = values
    return params


def load_definition(path) -> SweepDefinition:
    """Parse and validate a sweep file (docs/sweeps.md).

    Args:
      path: the sweep file (TOML).

    Returns:
      The definition, its grid expanded into points.

    Raises:
      jaxsusp.config.ConfigError: (a ``ValueError``) a bad file; every message names the file,
        the line and the key.
      OSError: the file cannot be read.
    """
    doc = config.load(path)
    data = doc.data
    for key in data:
        if key not in ("sweep", "road", "vehicle", "controller"):
            raise doc.error((key,), "unknown table; allowed: sweep, road, vehicle, controller")
    if "sweep" not in data:
        raise doc.error((), "missing table [sweep]")
    sw = _SWEEP.check(doc, data["sweep"], ("sweep",))
    rd = _ROAD.check(doc, data.get("road", {}), ("road",))
    vh = _VEHICLE.check(doc, data.get("vehicle", {}), ("vehicle",))
    for key in ("dt", "control_dt"):
        if sw[key] is not None:
            try:
                limits.check_dt(sw[key], key)
            except limits.LimitError as e:
                raise doc.error(("sweep", key), str(e)) from None
    for s in _grid_values(rd["speeds"]):
        try:
            limits.check_speed(s, "speed")
        except limits.LimitError as e:
            raise doc.error(("road", "speeds"), str(e)) from None
    try:
        VehicleParams.paper().validate(sw["dt"])
    except ValueError as e:
        raise doc.error(("sweep", "dt"), str(e)) from None
    problem = _time_problems(sw, data["sweep"])
    if problem:
        raise doc.error(("sweep", problem[0]), problem[1])
    known = set(SUMMARY_UNITS) | {"diverged", "diverged_step"}
    problem = bands_problem(sw["bands"], sw["dt"])
    if problem:
        raise doc.error(("sweep", "bands"), problem)
    bands = []
    for b in sw["bands"]:
        bands.append((float(b[0]), float(b[1])))
        known |= {band_name(s, tuple(b)) for s in ("heave", "pitch", "roll")}
    metrics = None
    if sw["metrics"] is not None:
        if not sw["metrics"]:
            raise doc.error(("sweep", "metrics"), "an empty list keeps no metric; leave the key out to keep all")
        for m in sw["metrics"]:
            if not isinstance(m, str) or m not in known:
                raise doc.error(("sweep", "metrics"), f"unknown metric {m!r}; known: {', '.join(sorted(known))}")
        problem = config.repeated(sw["metrics"])
        if problem:
            raise doc.error(("sweep", "metrics"), problem)
        metrics = tuple(sw["metrics"])
    ctrl_tables = data.get("controller")
    if not ctrl_tables:
        raise doc.error((), "needs at least one [[controller]] table")
    if not isinstance(ctrl_tables, list):
        raise doc.error(("controller",), "must be an array of tables: write [[controller]]")
    ctrl_points, seen, tuned, code, label_kinds = [], {}, {}, {}, {}
    base_dir = os.path.dirname(os.path.abspath(path))
    # grid points per controller configuration (classes x speeds x layouts x vehicle variants)
    per_config = math.prod(len(_grid_values(v)) for v in (rd["classes"], rd["speeds"], rd["layouts"])) * \
        math.prod(len(_grid_values(v)) for v in vh.values() if v is not None)
    n_configs = 0
    for i, t in enumerate(ctrl_tables):
        where = ("controller", i)
        kind = t.get("kind") if isinstance(t, dict) else None
        user = is_import_path(kind)
        if kind not in CONTROLLER_KINDS and not user:
            raise doc.error(where + ("kind",), f"{kind!r}; allowed: {', '.join(CONTROLLER_KINDS)}, or an import path "
                                               f"'package.module:factory' (a user's controller)")
        if user:
            t = Spec({"kind": Field((str,)), "label": _LABEL}, allow_extra=True).check(doc, t, where) | \
                {k: v for k, v in t.items() if k not in ("kind", "label")}
            try:
                source = factory_source(kind, base_dir)
            except (ValueError, TypeError, ImportError) as e:
                raise doc.error(where + ("kind",), str(e)) from None
            if source is not None:
                code[source[0]] = source[1]
            params = _user_options(doc, where, t)
        else:
            t = _CONTROLLERS[kind].check(doc, t, where)
            params = {k: (_check_vector(doc, where + (k,), v, _VEC[k], k in _VEC_ZERO_OK)
                          if kind == "psmc" and k in _VEC else _grid_values(v))
                      for k, v in t.items() if k not in ("kind", "label") and v is not None}
            if kind == "preview_lqr":
                params.setdefault("dt", [sw["control_dt"] or sw["dt"]])   # designed for the control period
                if True in params.get("wheelbase", [True]) and "independent" in _grid_values(rd["layouts"]):
                    raise doc.error(where + (("wheelbase",) if "wheelbase" in t and t["wheelbase"] is not None
                                             else ("kind",)),
                                    "wheelbase preview (preview_lqr's default) needs the delayed layout, and "
                                    "road.layouts has 'independent'; allowed: wheelbase = false, or "
                                    "layouts = ['delayed']")
        n_configs += math.prod(len(v) for v in params.values())
        if n_configs * per_config > MAX_POINTS:     # counted before anything is expanded
            raise doc.error(where, f"the grid reaches {n_configs * per_config:.3g} points, more than the "
                                   f"{MAX_POINTS} a sweep may have; split it into several sweep files")
        if kind == "tuned":
            params["run"] = [_tuned_run(doc, where + ("run",), r, vh, tuned) for r in params["run"]]
        names = sorted(params)
        for combo in itertools.product(*(params[k] for k in names)):
            cp = tuple(zip(names, combo))
            label = t.get("label") or (os.path.basename(dict(cp)["run"]) if kind == "tuned" else
                                       kind + ("-ideal" if dict(cp).get("ideal") else ""))
            problem = _controller_problem(kind, cp, base_dir)
            if problem:
                raise doc.error(where + ((problem[0],) if problem[0] else ()), problem[1])
            same = seen.setdefault(repr((label, kind, cp)), i)
            if same != i:
                raise doc.error(where, f"repeats a configuration of controller[{same}] under the same label "
                                       f"{label!r}; remove it, or give it a label of its own")
            # the config column tells a label's configurations apart by their options, not their kind
            other, first = label_kinds.setdefault(label, (kind, i))
            if other != kind:
                raise doc.error(where + (("label",) if t.get("label") else ("kind",)),
                                f"the label {label!r} is controller[{first}]'s, of kind {other!r}; a label names "
                                f"configurations of one kind: give this {kind!r} table a label of its own")
            ctrl_points.append((label, kind, cp, _user_structure(kind, cp, base_dir) if user else ""))
    classes = _road_classes(doc, rd["classes"])
    speeds = [float(s) for s in _grid_values(rd["speeds"])]
    layouts = _grid_values(rd["layouts"])
    v_names = sorted(k for k, v in vh.items() if v is not None)
    v_combos = list(itertools.product(*(_grid_values(vh[k]) for k in v_names))) or [()]
    points = []
    for (label, kind, cp, structure), c, s, lay, vc in itertools.product(ctrl_points, classes, speeds, layouts,
                                                                        v_combos):
        vehicle = tuple((k, v if isinstance(v, bool) else float(v)) for k, v in zip(v_names, vc))
        if kind == "tuned":             # the run's tuned vehicle fields (a tuned damper) join the plant
            vehicle = tuple(sorted(vehicle + tuned[dict(cp)["run"]][1]))
        try:
            _vehicle(vehicle).validate(sw["dt"])
        except ValueError as e:
            m = re.match(r"VehicleParams\.(\w+)", str(e))     # a field's own error: that key's line
            raise doc.error(("vehicle", m.group(1)) if m and m.group(1) in vh else ("vehicle",), str(e)) from None
        points.append(GridPoint(index=len(points), controller=label, kind=kind, ctrl_params=cp, road_class=c,
                                gd=float(road.gd_n0(c)), speed=s, layout=lay, vehicle=vehicle,
                                **(dict(base_dir=base_dir, structure=structure) if is_import_path(kind) else {})))
    with open(path) as f:
        text = f.read()
    return SweepDefinition(path=str(path), text=text, name=sw["name"], seed=sw["seed"],
                           realisations=sw["realisations"], duration=float(sw["duration"]), dt=float(sw["dt"]),
                           warmup=float(sw["warmup"]), control_dt=sw["control_dt"], precision=sw["precision"],
                           metrics=metrics, bands=tuple(bands), chunk_steps=sw["chunk_steps"], points=tuple(points),
                           chunk_size=sw["chunk_size"],
                           tuned_text="".join(tuned[r][0] for r in sorted(tuned)),
                           code_text="".join(code[f] for f in sorted(code)))


_TUNED_FILE = "tuned_parameters.json"


def _tuned_run(doc, where: tuple, run: str, vehicle_table: dict, seen: dict) -> str:
    """A ``kind = "tuned"`` configuration's run directory, absolute, after checking that it holds a
    finished tuning run whose tuned vehicle fields the sweep's ``[vehicle]`` table does not also set.
    ``seen[path]`` gets its ``tuned_parameters.json`` text (the sweep's digest) and its tuned vehicle
    fields, ``((field, value), ...)`` (the plant's in its points: a tuned passive damper, say)."""
    path = os.path.abspath(run)
    file = os.path.join(path, _TUNED_FILE)
    if not os.path.isfile(file):
        raise doc.error(where, f"{run!r} holds no {_TUNED_FILE}; allowed: the --out directory of a finished "
                               f"`jaxsusp tune RECIPE --out DIR` run")
    fix = (f"run `jaxsusp tune RECIPE --out {run}` again to write it, or point run at the directory of another "
           f"finished tuning run")
    try:
        saved = io.read_json(file, expect=dict, fix=fix)
        names = (saved.get("start_configuration") or {}).get("parameters") if isinstance(
            saved.get("start_configuration"), dict) else None
        if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
            raise io.BrokenFileError(file, "has no start_configuration.parameters list: not a tuning result", fix)
        try:
            vehicle, _ = load_tuned(path)
            fields = [n.split(".", 1)[1] for n in names if n.startswith("vehicle.")]
            tuned_fields = tuple((k, float(getattr(vehicle, k))) for k in fields)
        except io.BrokenFileError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
            # whatever the loader trips over, the user learns which file and what to do
            detail = " ".join(str(e).split()) or type(e).__name__
            raise io.BrokenFileError(file, f"is not a complete tuning result ({type(e).__name__}: {detail})",
                                     fix) from None
        with open(file, encoding="utf-8") as f:
            text = f.read()
    except (io.BrokenFileError, OSError) as e:
        raise doc.error(where, f"{run!r}: {' '.join(str(e).split())}") from None
    seen[path] = (text, tuned_fields)
    both = sorted(k for k in fields if vehicle_table.get(k) is not None)
    if both:
        raise doc.error(where, f"{run!r} tuned vehicle.{both[0]}, which the [vehicle] table also sets; allowed: "
                               f"a [vehicle] table without the run's tuned fields")
    return path


def _vehicle(fields: tuple) -> VehicleParams:
    return config.vehicle_from_table(dict(fields))


def _controller(point: GridPoint, car: VehicleParams):
    return _controller_of(point.kind, dict(point.ctrl_params), car, point.speed, point.base_dir)


def _controller_of(kind: str, p: dict, car: VehicleParams, speed: float, base_dir=None):
    """The controller of one configuration ``p`` (parameter name -> value), designed for ``car``
    (:func:`jaxsusp.controllers.make`; an LQR or preview LQR without its own ``speed`` is designed for
    the grid point's ``speed``, a PSMC's ``model_scale_m`` scales its model's sprung mass, a ``tuned`` run is
    its tuned controller, and a user's kind is looked up in ``base_dir`` first)."""
    if kind == "tuned":                 # the tuned controller as it was tuned: its design car is its own
        return load_tuned(p["run"])[1]
    if kind in ("lqr", "preview_lqr"):
        p.setdefault("speed", speed)
    if kind == "psmc":
        scale = p.pop("model_scale_m", None)
        p["model"] = car.linear() if scale is None else car.linear().replace(m=car.m * scale)
    return make(kind, car, base_dir=base_dir, **p)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def _groups(defn: SweepDefinition) -> list[list[GridPoint]]:
    """The points of each group (one compiled program: kind, static options, layout), in order."""
    groups: dict[tuple, list[GridPoint]] = {}
    for p in defn.points:
        groups.setdefault(p.group(), []).append(p)
    return list(groups.values())


def _copies(defn: SweepDefinition) -> dict[int, int]:
    """Points not simulated but copied: a passive point that differs from an earlier one only in the
    vehicle's ``actuator_tau`` -> that earlier point's index. The passive car commands no force, so
    its actuator delivers exactly none whatever its lag (``model.actuator_force`` of a zero command
    from rest is 0): its metrics are the earlier point's."""
    first, copies = {}, {}
    for p in defn.points:
        if p.kind == "passive":
            key = (p.controller, p.ctrl_params, p.gd, p.speed, p.layout,
                   tuple(kv for kv in p.vehicle if kv[0] != "actuator_tau"))
            if first.setdefault(key, p.index) != p.index:
                copies[p.index] = first[key]
    return copies


def _computed_groups(defn: SweepDefinition) -> list[list[GridPoint]]:
    """:func:`_groups` without the points :func:`_copies` copies (what is simulated)."""
    copies = _copies(defn)
    return [[p for p in pts if p.index not in copies] for pts in _groups(defn)]


#: a chunk file's name: its group and its range of the group's elements
_CHUNK_NAME = re.compile(r"^g(\d+)-e(\d+)-(\d+)\.npz$")
_REPAIR_FIX = "rerun with --repair (run_sweep(..., repair=True)) to move it aside into chunks/broken/ and compute it again"
_MANIFEST_FIX = ("delete it (a run rebuilds it from the chunks when they agree with the sweep) or rerun with --repair "
                 "(run_sweep(..., repair=True))")


@dataclasses.dataclass(frozen=True)
class _Chunk:
    """One chunk of a work plan: elements ``start`` to ``stop - 1`` of group ``group`` (element ``i``
    of a group is realisation ``i % realisations`` of the group's ``i // realisations``-th computed
    point, :func:`_computed_groups`)."""

    group: int
    start: int
    stop: int

    @property
    def name(self) -> str:
        return f"g{self.group:03d}-e{self.start:09d}-{self.stop:09d}.npz"

    def describe(self) -> str:
        return f"group {self.group} elements {self.start}-{self.stop - 1}"

    @classmethod
    def parse(cls, name: str) -> "_Chunk | None":
        """The chunk a file name stands for, or None for a name no chunk has."""
        m = _CHUNK_NAME.match(name)
        if not m:
            return None
        chunk = cls(*(int(v) for v in m.groups()))
        return chunk if chunk.name == name and chunk.start < chunk.stop else None


def _chunk_elements(groups, realisations: int, chunk: _Chunk) -> list[tuple[GridPoint, int]]:
    """The (point, realisation) elements of ``chunk`` among ``groups`` (:func:`_computed_groups`)."""
    pts = groups[chunk.group]
    return [(pts[i // realisations], i % realisations) for i in range(chunk.start, chunk.stop)]


class _Plan:
    """A sweep's work plan: each group's elements cut into chunks of ``chunk_size`` (a group's last
    chunk shorter), a function of the definition and the chunk size alone. Chunks are produced on
    demand, so a plan of millions of chunks holds no list of them.

    Args:
        defn: the sweep.
        chunk_size: elements per chunk, >= 1; sizes beyond the largest group cut the same chunks
            (a chunk never spans groups) and are recorded as the largest group's size.
    """

    def __init__(self, defn: SweepDefinition, chunk_size: int):
        self.groups = _computed_groups(defn)
        self.realisations = defn.realisations
        self.sizes = [len(pts) * defn.realisations for pts in self.groups]
        self.chunk_size = min(int(chunk_size), max(self.sizes))
        text = json.dumps(dict(sweep=defn.digest, groups=self.sizes, chunk_size=self.chunk_size))
        self.digest = hashlib.sha256(text.encode()).hexdigest()[:16]

    def __len__(self) -> int:
        return sum(-(-n // self.chunk_size) for n in self.sizes)

    def __iter__(self):
        for g, n in enumerate(self.sizes):
            for s in range(0, n, self.chunk_size):
                yield _Chunk(g, s, min(s + self.chunk_size, n))

    def has(self, chunk: _Chunk | None) -> bool:
        """Whether ``chunk`` is one of the plan's."""
        return (chunk is not None and chunk.group < len(self.sizes) and chunk.start % self.chunk_size == 0
                and chunk.start < self.sizes[chunk.group]
                and chunk.stop == min(chunk.start + self.chunk_size, self.sizes[chunk.group]))

    def elements(self, chunk: _Chunk) -> list[tuple[GridPoint, int]]:
        return _chunk_elements(self.groups, self.realisations, chunk)


def _group_history(defn: SweepDefinition, pts) -> int:
    """The rear wheels' road history (a static size of the compiled rollout) of every chunk of the
    group of ``pts``: that of its slowest car (speed and wheelbase of every point), so the chunks of
    a group share one program whatever speeds each of them holds (a longer history gives the same
    road, :func:`road.iso8608_stream`)."""
    wheelbase = {}
    for p in pts:
        if p.vehicle not in wheelbase:
            car = _vehicle(p.vehicle)
            wheelbase[p.vehicle] = np.asarray(car.a + car.b)
    return road.stream_history(np.array([p.speed for p in pts]), np.array([wheelbase[p.vehicle] for p in pts]),
                               defn.dt)


def _round_up(n: int, k: int) -> int:
    return n + (-n) % k


def _manifest_of(defn: SweepDefinition, plan: _Plan) -> dict:
    """The manifest of an output directory computed with ``plan``."""
    manifest = dict(sweep=defn.name, digest=defn.digest, precision=defn.precision, chunk_size=plan.chunk_size,
                    plan=plan.digest, chunks=len(plan), points=len(defn.points), realisations=defn.realisations)
    copies = _copies(defn)
    if copies:        # recorded only where there are any
        manifest["copied_points"] = len(copies)
    return manifest


def _manifest_conflict(old: dict, new: dict) -> str | None:
    """What makes an output directory's manifest ``old`` incompatible with this run's ``new``, or None
    (the same definition cut into the same chunks)."""
    problems = []
    if old.get("digest") != new["digest"]:
        problems.append(f"of a different sweep definition (digest {old.get('digest')}; this file's is "
                        f"{new['digest']}): use another --out directory")
    if old.get("copied_points", 0) != new.get("copied_points", 0):
        problems.append(f"planned with {old.get('copied_points', 0)} passive point(s) copied from the same car "
                        f"at another actuator_tau (this run copies {new.get('copied_points', 0)}: its chunks hold "
                        f"other elements): use another --out directory")
    elif old.get("chunk_size") != new["chunk_size"] or (not problems and old.get("plan") != new["plan"]):
        problems.append(f"computed at chunk size {old.get('chunk_size')} (this run's is {new['chunk_size']}): "
                        f"use --chunk-size {old.get('chunk_size')}, or another --out directory")
    return "; and ".join(problems) or None


def _read_manifest(mpath) -> dict:
    """An output directory's manifest, checked to be one.

    Raises:
        io.BrokenFileError: the file is not UTF-8 JSON, not an object, or lacks the digest, chunk
            size and plan a manifest has.
    """
    old = io.read_json(mpath, expect=dict, fix=_MANIFEST_FIX)
    size = old.get("chunk_size")
    if not (isinstance(old.get("digest"), str) and isinstance(old.get("plan"), str) and isinstance(size, int)
            and not isinstance(size, bool) and size >= 1):
        raise io.BrokenFileError(mpath, "is not a sweep manifest (it lacks a digest, a plan or a chunk_size >= 1)",
                                 _MANIFEST_FIX)
    return old


def _create_manifest(mpath, manifest: dict) -> dict | None:
    """Write ``manifest`` to ``mpath`` unless a file is there (checked and written in one step, so
    of processes starting together exactly one writes it); returns the manifest found instead, or
    None if this call wrote it."""
    tmp = os.path.join(os.path.dirname(mpath), f".manifest.json.{os.getpid()}.{os.urandom(6).hex()}.new")
    io.write_json_atomic(tmp, manifest)
    try:
        os.link(tmp, mpath)      # fails if the target exists, also on network filesystems
        return None
    except FileExistsError:
        return _read_manifest(mpath)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _move_aside(out_dir, path) -> str:
    """Move a broken or foreign file into ``out_dir/chunks/broken/`` (never over another); returns
    its new path."""
    broken = os.path.join(out_dir, "chunks", "broken")
    os.makedirs(broken, exist_ok=True)
    target = os.path.join(broken, os.path.basename(path))
    k = 1
    while os.path.exists(target):
        target = os.path.join(broken, f"{os.path.basename(path)}.{k}")
        k += 1
    with contextlib.suppress(FileNotFoundError):    # a shard repairing beside this one moved it first
        os.replace(path, target)
    return target


def _chunk_files(out_dir) -> list[str]:
    """The names of the finished chunk files in ``out_dir/chunks`` (temporary files left out)."""
    folder = os.path.join(out_dir, "chunks")
    return sorted(f for f in os.listdir(folder) if f.endswith(".npz") and not f.startswith(".")
                  and os.path.isfile(os.path.join(folder, f)))


def _chunk_problem(defn: SweepDefinition, groups, arrays: dict, chunk: _Chunk) -> str | None:
    """What makes a chunk file's ``arrays`` not the ``chunk`` its name says, or None."""
    digest = arrays.get("digest")
    digest = bytes(np.asarray(digest, dtype=np.uint8)).decode("ascii", "replace") if digest is not None else None
    if digest != defn.digest:
        return f"belongs to another sweep definition (digest {digest}; this sweep's is {defn.digest})"
    rng = np.asarray(arrays.get("range", ())).tolist()
    if rng != [chunk.group, chunk.start, chunk.stop]:
        held = (f"group {rng[0]} elements {rng[1]}-{rng[2] - 1}" if len(rng) == 3 else "no range")
        return f"holds {held}, not the {chunk.describe()} its name says (a chunk copied or renamed)"
    if chunk.group >= len(groups) or chunk.stop > len(groups[chunk.group]) * defn.realisations:
        return f"holds {chunk.describe()}, which this sweep does not have"
    elements = _chunk_elements(groups, defn.realisations, chunk)
    n = len(elements)
    if any(np.shape(v) != (n,) for k, v in arrays.items() if k not in ("digest", "range")):
        return f"has arrays of other lengths than its {n} elements"
    if (not np.array_equal(arrays.get("point"), [p.index for p, _ in elements])
            or not np.array_equal(arrays.get("realisation"), [r for _, r in elements])):
        return f"holds other (point, realisation) rows than those of {chunk.describe()}"
    return None


def _read_chunk(defn: SweepDefinition, groups, path) -> tuple[_Chunk, dict]:
    """A chunk file's chunk and arrays, checked against its checksum and its name.

    Raises:
        io.BrokenFileError: the file is unreadable, fails its checksum, is not named as a chunk, or
            holds another chunk or another sweep's.
    """
    chunk = _Chunk.parse(os.path.basename(path))
    if chunk is None:
        raise io.BrokenFileError(path, "is not named as a chunk (g<group>-e<start>-<stop>.npz)", _REPAIR_FIX)
    arrays = io.load_npz(path, fix=_REPAIR_FIX)
    problem = _chunk_problem(defn, groups, arrays, chunk)
    if problem:
        raise io.BrokenFileError(path, problem, _REPAIR_FIX)
    return chunk, arrays


def _chunk_memory(defn: SweepDefinition, cars: int) -> float:
    """Estimated working set of one chunk of ``cars`` elements [bytes]: per car, the road chunk and
    its noise, the rear-wheel history, the carried state and the metric accumulators."""
    item = 4 if defn.precision == "float32" else 8
    steps = min(defn.chunk_steps, int(round(defn.duration / defn.dt)))
    history = max(int(math.ceil(3.1 / (min(p.speed for p in defn.points) * defn.dt))) + 3, 2)
    return float(cars) * item * (steps * (4 + 4 + 8) + 2 * history + 600)


def _check_chunk_memory(defn: SweepDefinition, size: int, n_dev: int, max_memory: float) -> None:
    """Refuse a chunk size whose chunk would not fit ``max_memory`` bytes, or whose call (one chunk
    per device at most) would not fit the machine.

    Raises:
        limits.LimitError: naming chunk_size.
    """
    need = _chunk_memory(defn, _round_up(size, n_dev))
    if need > max_memory:
        raise limits.LimitError(
            f"chunk_size: one chunk of {size} cars needs about {need / 1e9:.3g} GB, more than --max-memory = "
            f"{max_memory / 1e9:.3g} GB; give a smaller chunk_size in the sweep file's [sweep] table (or --chunk-size) "
            f"and a new --out directory, or a larger --max-memory")
    limits.check_memory(_chunk_memory(defn, size) * n_dev, f"{n_dev} chunk(s) of {size} cars at once (one per "
                                                           f"device)", "chunk_size")


def _ranges_text(slots: np.ndarray, computed: list[GridPoint], realisations: int, limit: int = 6) -> str:
    """Sorted element slots (computed point ``k``, realisation ``r``: ``k * realisations + r``) as
    ranges, e.g. ``point 3 realisations 32-63``; at most ``limit`` ranges, then a count."""
    runs, start = [], None
    for i, s in enumerate(slots.tolist()):
        if start is None:
            start = prev = s
        elif s != prev + 1 or s // realisations != prev // realisations:
            runs.append((start, prev))
            start = s
        prev = s
    if start is not None:
        runs.append((start, prev))
    text = [f"point {computed[a // realisations].index} realisation{'s' if b > a else ''} {a % realisations}"
            + (f"-{b % realisations}" if b > a else "") for a, b in runs[:limit]]
    if len(runs) > limit:
        text.append(f"and {len(runs) - limit} more range(s)")
    return ", ".join(text)


def _coverage_problem(defn: SweepDefinition, groups, parts: list[tuple[str, dict]]) -> str | None:
    """What keeps the chunks ``parts`` (file name, arrays) from holding every computed (point,
    realisation) exactly once, from their own point and realisation rows, or None."""
    computed = [p for pts in groups for p in pts]
    slot_of = np.full(len(defn.points), -1, dtype=np.int64)
    slot_of[[p.index for p in computed]] = np.arange(len(computed))
    R = defn.realisations
    counts = np.zeros(len(computed) * R, dtype=np.int64)
    slots = []
    for _, arrays in parts:
        s = slot_of[np.asarray(arrays["point"], dtype=np.int64)] * R + np.asarray(arrays["realisation"], np.int64)
        slots.append(s)
        np.add.at(counts, s, 1)
    problems = []
    missing = np.flatnonzero(counts == 0)
    if missing.size:
        problems.append(f"{missing.size} (point, realisation) element(s) are missing ({_ranges_text(missing, computed, R)})")
    duplicated = np.flatnonzero(counts > 1)
    if duplicated.size:
        files = [f for (f, _), s in zip(parts, slots) if np.any(counts[s] > 1)]
        problems.append(f"{duplicated.size} element(s) appear more than once "
                        f"({_ranges_text(duplicated, computed, R)}; in {', '.join(files[:4])}"
                        f"{' and more' if len(files) > 4 else ''})")
    return "; ".join(problems) or None


def _same_trees(trees) -> bool:
    """Whether every tree has the first's structure and leaf values."""
    first, *rest = trees
    leaves0, tdef0 = jax.tree_util.tree_flatten(first)
    for t in rest:
        leaves, tdef = jax.tree_util.tree_flatten(t)
        if tdef != tdef0 or not all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(leaves, leaves0)):
            return False
    return True


def _group_designs(pts) -> tuple[dict, Any, Any]:
    """A group's designs: ``{point index: (car, designed controller)}`` (each point designed once,
    for all its chunks), and the car and the controller every point of the group shares (None
    where they differ). A shared car or controller runs unbatched: its design matrices are then one
    matrix for every car, and the rollout's small matrix products stay dots (much faster than the
    same car given per element). Decided per group, so the results do not depend on the chunking."""
    designs = {}
    for p in pts:
        car = _vehicle(p.vehicle)
        designs[p.index] = (car, controllers.designed(_controller(p, car)))
    cars, ctrls = zip(*designs.values())
    return (designs, cars[0] if len({p.vehicle for p in pts}) == 1 else None,
            ctrls[0] if _same_trees(ctrls) else None)


def _runs_on_xla(defn: SweepDefinition, group: tuple) -> bool:
    """Whether a group's chunks run on the XLA engine (not the native kernel): a fact of the group
    (its controller class, actuator and tyre models), of the precision and of the backend."""
    from . import native

    designs, _, _ = group
    car, ctrl = next(iter(designs.values()))
    dtype = np.float32 if defn.precision == "float32" else np.float64
    return native.unsupported(car, ctrl, dtype) is not None or not native.available()[0]


def _run_chunk(defn: SweepDefinition, elements, pad_to: int, history: int, group: tuple):
    """One jitted, sharded call: every element's road generated in the rollout, metrics back;
    ``history``: the group's rear-wheel road history (:func:`_group_history`); ``group``: its
    designs (:func:`_group_designs`)."""
    dtype = jnp.float32 if defn.precision == "float32" else jnp.float64
    designs, shared_car, shared_ctrl = group
    pts = sorted({p.index: p for p, _ in elements}.values(), key=lambda p: p.index)
    local = {p.index: i for i, p in enumerate(pts)}
    which = np.array([local[p.index] for p, _ in elements] + [local[elements[-1][0].index]] * (pad_to - len(elements)))
    reals = np.array([r for _, r in elements] + [elements[-1][1]] * (pad_to - len(elements)))
    take = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a)[which], _stack(tree))  # noqa: E731
    car_b = shared_car if shared_car is not None else take([designs[p.index][0] for p in pts])
    ctrl_b = shared_ctrl if shared_ctrl is not None else take([designs[p.index][1] for p in pts])
    base = jax.random.PRNGKey(defn.seed)
    keys = jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.asarray(reals))
    gd = np.array([pts[i].gd for i in which])
    speed = np.array([pts[i].speed for i in which])
    wheelbase = np.broadcast_to(np.asarray(car_b.a + car_b.b), which.shape)
    stream = road.iso8608_stream(keys, gd, speed, defn.duration, defn.dt, layout=pts[0].layout, wheelbase=wheelbase,
                                 history=history)
    stream = stream.replace(gd=jnp.asarray(gd, dtype), speed=jnp.asarray(speed, dtype),
                            wheelbase=jnp.asarray(wheelbase, dtype))
    car_b = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), car_b)
    # allow_long: the whole sweep's work was checked against the limit before the first chunk
    out = simulate_metrics(car_b, ctrl_b, stream, defn.dt, warmup=defn.warmup, bands=defn.bands,
                           control_dt=defn.control_dt, chunk_steps=min(defn.chunk_steps, stream.n_steps),
                           allow_long=True)
    n = len(elements)
    arrays = {k: np.asarray(v)[:n] for k, v in out.items() if defn.metrics is None or k in defn.metrics
              or k in ("diverged", "diverged_step")}
    arrays["point"] = np.array([p.index for p, _ in elements])
    arrays["realisation"] = np.array([r for _, r in elements])
    arrays["engine"] = np.full(n, out["engine"])          # "native" or "xla": which engine ran it
    return arrays


def run_sweep(path, out_dir, *, max_memory: float = 2e9, chunk_size: int | None = None,
              save_traces: int = 0, shard: tuple[int, int] = (0, 1), progress: bool = True,
              allow_long: bool = False, repair: bool = False) -> list[dict] | None:
    """Run (or resume) the sweep in ``path``, writing into ``out_dir``.

    The work plan is a function of the sweep file alone: every group's (point, realisation)
    elements cut into chunks of ``[sweep] chunk_size`` elements (:data:`DEFAULT_CHUNK_SIZE` unless
    the file says otherwise), whatever the devices, hosts or ``shard``. Finished chunks are files
    ``out_dir/chunks/g<group>-e<start>-<stop>.npz``, written atomically, each holding its range and
    the sweep's digest; a rerun skips them, so an interrupted sweep resumes where it stopped and
    ends with the same results. Processes with different device counts compute the same chunks
    (each pads a chunk to whole shards per device and drops the padding), so two processes that
    happen to compute one chunk write the same content. The results are assembled only if the
    chunks hold every (point, realisation) exactly once.

    Args:
        path: the sweep file (TOML).
        out_dir: the output directory; one plain run at a time writes into it (shards of one sweep
            run side by side).
        max_memory: the memory one chunk may plan to use [bytes]; a larger chunk is refused.
        chunk_size: elements per chunk, overriding the file's; a directory keeps the chunk size its
            manifest records (a different one is refused), so a resume may leave it out.
        save_traces: also save full trajectories of the first ``save_traces`` realisations of every point.
        shard: ``(i, n)``: compute only the plan's chunks ``k`` with ``k % n == i`` (one process of a
            multi-host run); whichever run finds every chunk done assembles the results.
        progress: show a progress line on stderr.
        allow_long: run a sweep beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps.
        repair: move broken or foreign chunk files (and a broken manifest) aside into
            ``out_dir/chunks/broken/`` and compute those chunks again.

    Returns:
        The summary rows (one dict per grid point), or None while chunks of other shards are missing.

    Raises:
        ValueError: a bad file or argument, a size beyond the limits (:class:`jaxsusp.limits.LimitError`),
            a folder in use (:class:`jaxsusp.io.OutputLocked`), a directory of another sweep or chunk
            size, a broken chunk or manifest (:class:`jaxsusp.io.BrokenFileError`), or chunks that do not
            hold every element exactly once; each message one line naming the file or parameter.
    """
    defn = load_definition(path)
    if defn.precision == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(f"{path}: precision = 'float64' needs 64-bit JAX: call "
                         f"jax.config.update('jax_enable_x64', True) before creating any array (the "
                         f"jaxsusp command line does), or set precision = 'float32'")
    try:
        shard = tuple(int(v) for v in shard)
    except (TypeError, ValueError):
        shard = ()
    if not (len(shard) == 2 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard = {shard!r} must be (i, n) with 0 <= i < n")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer))
                                   or chunk_size < 1):
        raise ValueError(f"chunk_size = {chunk_size!r} must be an int >= 1")
    if not (isinstance(max_memory, (int, float)) and max_memory > 0):
        raise ValueError(f"max_memory = {max_memory!r} must be a positive number of bytes")
    n_steps = int(round(defn.duration / defn.dt))
    n_elements = sum(len(pts) for pts in _computed_groups(defn)) * defn.realisations
    limits.check_work(float(n_elements) * n_steps, "sweep.realisations or sweep.duration", allow_long=allow_long)
    # assembly holds every row as a dict of its fields (about 100 bytes each)
    n_fields = (len(defn.metrics) if defn.metrics else len(SUMMARY_UNITS) + 3 * len(defn.bands)) + 12
    limits.check_memory(float(len(defn.points)) * defn.realisations * n_fields * 100,
                        f"assembling results.csv of {len(defn.points) * defn.realisations} rows", "sweep.realisations")
    n_dev = jax.local_device_count()
    _check_chunk_memory(defn, _Plan(defn, chunk_size or defn.chunk_size).chunk_size, n_dev, max_memory)
    # shards of one sweep share the folder (they coordinate through the manifest and the chunks' ranges)
    lock = (io.output_lock(out_dir, "jaxsusp sweep") if shard[1] == 1 else
            io.output_lock(out_dir, f"jaxsusp sweep --shard {shard[0]}/{shard[1]}", shared=True))
    with lock:
        plan = _prepare_directory(defn, out_dir, chunk_size, repair, exclusive=shard[1] == 1)
        _check_chunk_memory(defn, plan.chunk_size, n_dev, max_memory)
        return _run_plan(defn, plan, out_dir, save_traces, shard, progress, n_dev)


def _prepare_directory(defn: SweepDefinition, out_dir, chunk_size: int | None, repair: bool,
                       exclusive: bool) -> _Plan:
    """Tie ``out_dir`` to the sweep and its plan: read, create or rebuild the manifest, refuse
    another sweep's or chunk size's chunks, and (``repair``) move broken and foreign files aside.
    ``exclusive``: this process is the folder's only writer (a plain run), so it may plan a folder
    without finished chunks afresh; a shard must follow the manifest it finds. Returns the plan."""
    folder = os.path.join(out_dir, "chunks")
    os.makedirs(folder, exist_ok=True)
    mpath = os.path.join(out_dir, "manifest.json")
    old = None
    finished = _chunk_files(out_dir)
    if os.path.exists(mpath):
        try:
            old = _read_manifest(mpath)
        except io.BrokenFileError:
            if finished and not repair:
                raise
            if finished:
                _move_aside(out_dir, mpath)
            else:                        # nothing planned by it is there: the run plans afresh
                os.unlink(mpath)
    size = chunk_size or (old["chunk_size"] if old and old["digest"] == defn.digest else defn.chunk_size)
    plan = _Plan(defn, size)
    manifest = _manifest_of(defn, plan)
    if old is not None:
        conflict = _manifest_conflict(old, manifest)
        if conflict and finished:
            raise ValueError(f"{out_dir} holds {len(finished)} finished chunk(s) {conflict}")
        if conflict and not exclusive:    # another shard may be computing that plan's first chunks
            raise ValueError(f"{out_dir} is planned (manifest.json) {conflict}")
        if conflict:                      # a directory without finished chunks is reused
            io.write_json_atomic(mpath, manifest)
    foreign = [f for f in finished if not plan.has(_Chunk.parse(f))]
    if foreign and not repair:
        sizes = sorted({c.stop - c.start for c in map(_Chunk.parse, foreign) if c is not None})
        hint = (f" (they look like chunks of size {sizes[-1]}: --chunk-size {sizes[-1]} resumes with them)"
                if sizes and old is None else "")
        raise ValueError(f"{folder} holds {len(foreign)} file(s) that are no chunk of this sweep at chunk size "
                         f"{plan.chunk_size} (e.g. {foreign[0]}){hint}; rerun with --repair (run_sweep(..., "
                         f"repair=True)) to move them aside into chunks/broken/, or use another --out directory")
    for f in foreign:
        _move_aside(out_dir, os.path.join(folder, f))
    if repair or (old is None and finished):
        # every chunk is read: a repair moves the broken ones aside, a manifest is rebuilt only
        # from chunks that are this sweep's
        for f in _chunk_files(out_dir):
            try:
                _read_chunk(defn, plan.groups, os.path.join(folder, f))
            except io.BrokenFileError:
                if not repair:
                    raise
                _move_aside(out_dir, os.path.join(folder, f))
    if old is None:
        found = _create_manifest(mpath, manifest)
        if found is not None:           # another process (a shard starting together) wrote it first
            conflict = _manifest_conflict(found, manifest)
            if conflict:
                raise ValueError(f"{out_dir} was just planned by another process {conflict}")
    return plan


def _run_plan(defn: SweepDefinition, plan: _Plan, out_dir, save_traces: int, shard: tuple[int, int],
              progress: bool, n_dev: int) -> list[dict] | None:
    """Compute this process's missing chunks of ``plan`` and, once every chunk is there, assemble them."""
    folder = os.path.join(out_dir, "chunks")
    # every chunk of a group padded to the same size (one compiled program per group); the
    # padding rows are dropped. On the native kernel a chunk is one call whatever the devices (its
    # results do not depend on the batch split) padded to whole shards per device; the XLA
    # engine's rounding depends on the batch each device runs, so there every device runs one
    # whole chunk per call (a call holds as many chunks as devices), the same program on any count
    size = [min(plan.chunk_size, n) for n in plan.sizes]
    history = [_group_history(defn, pts) for pts in plan.groups]
    designs, on_xla = {}, {}                                    # per group, on its first chunk to run
    mine = [c for k, c in enumerate(plan) if k % shard[1] == shard[0]]
    veh_s = lambda chunk: (chunk.stop - chunk.start) * defn.duration  # noqa: E731
    done = set(_chunk_files(out_dir))
    pending: list[_Chunk] = []                                  # XLA-engine chunks of one call

    def write(chunk, arrays, bar):
        arrays["digest"] = np.frombuffer(defn.digest.encode(), dtype=np.uint8)
        arrays["range"] = np.array([chunk.group, chunk.start, chunk.stop], dtype=np.int64)
        io.save_npz_atomic(os.path.join(folder, chunk.name), arrays)
        bar.update(int(veh_s(chunk)), diverged=int(np.sum(arrays["diverged"])))

    def flush(bar):
        if not pending:
            return
        g, S = pending[0].group, size[pending[0].group]
        elements = []
        for c in pending + [pending[-1]] * (n_dev - len(pending)):    # a device without a chunk repeats one
            own = plan.elements(c)
            elements += own + [own[-1]] * (S - len(own))
        arrays = _run_chunk(defn, elements, len(elements), history[g], designs[g])
        for k, c in enumerate(pending):
            write(c, {key: v[k * S:k * S + c.stop - c.start] for key, v in arrays.items()}, bar)
        pending.clear()

    # counted in simulated vehicle-seconds (cars x seconds of road): chunks differ in duration
    with Progress(int(sum(veh_s(c) for c in mine)), f"sweep {defn.name}", unit="vehicle-s",
                  disable=not progress) as bar:
        t0 = time.perf_counter()
        for chunk in mine:
            if chunk.name in done:
                bar.skip(int(veh_s(chunk)))
                continue
            g = chunk.group
            if g not in designs:
                designs[g] = _group_designs(plan.groups[g])
                on_xla[g] = _runs_on_xla(defn, designs[g])
            if on_xla[g] and n_dev > 1:
                if pending and pending[0].group != g:
                    flush(bar)
                pending.append(chunk)
                if len(pending) == n_dev:
                    flush(bar)
                continue
            write(chunk, _run_chunk(defn, plan.elements(chunk), _round_up(size[g], n_dev), history[g], designs[g]),
                  bar)
        flush(bar)
        elapsed = time.perf_counter() - t0
    done = set(_chunk_files(out_dir))
    names = [c.name for c in plan]
    if any(n not in done for n in names):
        return None
    manifest = _read_manifest(os.path.join(out_dir, "manifest.json"))
    conflict = _manifest_conflict(manifest, _manifest_of(defn, plan))
    if conflict:
        raise ValueError(f"{out_dir} was planned again by another process while this one ran: its manifest is now "
                         f"{conflict}")
    rows = summarise(defn, out_dir, names)
    if save_traces:
        _save_traces(defn, out_dir, save_traces)
    io.write_text_atomic(os.path.join(out_dir, "sweep.toml"), defn.text)
    io.write_json_atomic(os.path.join(out_dir, "versions.json"), dict(io.versions(), devices=n_dev,
                                                                      last_run_seconds=elapsed))
    return rows


def summarise(defn: SweepDefinition, out_dir, files=None) -> list[dict]:
    """Assemble the chunks into ``results.csv`` (one row per grid point x realisation),
    ``summary.csv`` (mean, std, 95% CI per point; diverged elements excluded and counted),
    ``diverged.csv`` (grid point, realisation, road key, step of every diverged element; the header
    alone if none) and ``columns.json`` (every column's unit, file by file: :func:`jaxsusp.tables.sweep_columns`).
    Every row carries its point's ``config`` (:func:`point_columns`).

    Args:
        defn: the sweep (:func:`load_definition`).
        out_dir: its output directory.
        files: the chunk files to assemble, names in ``out_dir/chunks`` (default: every one there).

    Returns:
        The summary rows, one dict per grid point.

    Raises:
        io.BrokenFileError: a chunk is unreadable, fails its checksum, or is not the chunk its name says.
        ValueError: the chunks do not hold every computed (point, realisation) exactly once; the
            message names the missing and the duplicated ranges.
    """
    groups = _computed_groups(defn)
    files = _chunk_files(out_dir) if files is None else list(files)
    parts = []
    for f in files:
        _, arrays = _read_chunk(defn, groups, os.path.join(out_dir, "chunks", f))
        arrays.pop("digest")
        arrays.pop("range")
        parts.append((f, arrays))
    problem = _coverage_problem(defn, groups, parts)
    if problem:
        raise ValueError(f"{os.path.join(out_dir, 'chunks')}: not assembled: {problem}; rerun the sweep into it "
                         f"(it computes missing chunks; --repair moves chunks that do not belong aside)")
    for _, p in parts:            # chunks of a version that did not record the engine
        p.setdefault("engine", np.full(p["point"].shape, ""))
    data = {k: np.concatenate([p[k] for _, p in parts]) for k in parts[0][1]}
    copies = _copies(defn)
    if copies:                        # the rows of the points copied from another (_copies)
        sel = {d: data["point"] == src for d, src in copies.items()}
        data = {k: np.concatenate([v] + [np.full(int(m.sum()), d) if k == "point" else v[m]
                                         for d, m in sel.items()]) for k, v in data.items()}
    order = np.lexsort((data["realisation"], data["point"]))
    data = {k: v[order] for k, v in data.items()}
    metric_names = [k for k in data if k not in ("point", "realisation", "diverged", "diverged_step", "engine")]
    points = {p.index: p for p in defn.points}
    columns = point_columns(defn)
    rows = []
    for i in range(data["point"].size):
        rows.append(dict(**columns[int(data["point"][i])], realisation=int(data["realisation"][i]),
                         **{m: float(data[m][i]) for m in metric_names}, diverged=bool(data["diverged"][i]),
                         engine=str(data["engine"][i]), precision=defn.precision))
    # every file starts with the columns of every point (a passive point has no ctrl_c_sky, others do)
    point_header = list(dict.fromkeys(k for c in columns.values() for k in c))
    header = lambda table: list(dict.fromkeys(point_header + [k for r in table for k in r]))  # noqa: E731
    headers = {"results.csv": header(rows)}
    io.write_csv_atomic(os.path.join(out_dir, "results.csv"), rows, columns=headers["results.csv"])
    def key_hex(r):  # the realisation's road key, as jax.random.key_data words
        words = np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.PRNGKey(defn.seed), r)))
        return "".join(f"{int(w):08x}" for w in words.ravel())

    bad = [dict(**columns[int(data["point"][i])], realisation=int(data["realisation"][i]),
                seed=defn.seed, key_data=key_hex(int(data["realisation"][i])), step=int(data["diverged_step"][i]))
           for i in np.flatnonzero(data["diverged"] > 0)]
    # an empty file is this header alone
    headers["diverged.csv"] = point_header + ["realisation", "seed", "key_data", "step"]
    io.write_csv_atomic(os.path.join(out_dir, "diverged.csv"), bad, columns=headers["diverged.csv"])
    summary = []
    for idx, p in points.items():
        sel = data["point"] == idx
        ok = sel & (data["diverged"] == 0)
        row = dict(**columns[idx], n=int(np.sum(ok)), n_diverged=int(np.sum(sel) - np.sum(ok)),
                   engine="+".join(sorted(set(map(str, data["engine"][sel])))), precision=defn.precision)
        for m in metric_names:
            v = data[m][ok]
            n = v.size
            mean = float(np.mean(v)) if n else math.nan
            sd = float(np.std(v, ddof=1)) if n > 1 else math.nan
            half = 1.96 * sd / math.sqrt(n) if n > 1 else math.nan
            row.update({f"{m}_mean": mean, f"{m}_std": sd, f"{m}_ci95_lo": mean - half, f"{m}_ci95_hi": mean + half})
        summary.append(row)
    headers["summary.csv"] = header(summary)
    io.write_csv_atomic(os.path.join(out_dir, "summary.csv"), summary, columns=headers["summary.csv"])
    io.write_json_atomic(os.path.join(out_dir, tables.COLUMNS_FILE), tables.sweep_columns(headers))
    return summary


def point_columns(defn: SweepDefinition) -> dict[int, dict]:
    """Every grid point's columns in the CSV files: :meth:`GridPoint.columns` with ``config``, the
    label of its configuration (:func:`jaxsusp.tables.line_labels` over all the points), after
    ``controller``.

    Args:
        defn: the sweep (:func:`load_definition`).

    Returns:
        Point index -> its columns.
    """
    cols = [p.columns() for p in defn.points]
    labels = tables.line_labels(cols)
    out = {}
    for p, c, label in zip(defn.points, cols, labels):
        head = {k: c.pop(k) for k in ("point", "controller")}
        out[p.index] = dict(**head, config=label, **c)
    return out


def _save_traces(defn: SweepDefinition, out_dir, n: int):
    """Full trajectories of the first ``n`` realisations of every point (the same roads as the sweep)."""
    os.makedirs(os.path.join(out_dir, "traces"), exist_ok=True)
    dtype = jnp.float32 if defn.precision == "float32" else jnp.float64
    base = jax.random.PRNGKey(defn.seed)
    for p in defn.points:
        car = _vehicle(p.vehicle)
        ctrl = _controller(p, car)
        reals = list(range(min(n, defn.realisations)))
        q = jnp.stack([road.iso8608(jax.random.fold_in(base, r), p.gd, p.speed, defn.duration, defn.dt,
                                    layout=p.layout, wheelbase=float(car.a + car.b), dtype=dtype) for r in reals])
        tr = simulate(car, ctrl, q, defn.dt, control_dt=defn.control_dt)
        io.save_npz_atomic(os.path.join(out_dir, "traces", f"point{p.index:05d}.npz"),
                         dict(t=np.asarray(tr.t), x=np.asarray(tr.x), u=np.asarray(tr.u), command=np.asarray(tr.command),
                              q=np.asarray(tr.q),
                              body_accel=np.asarray(tr.body_accel), realisation=np.asarray(reals)))
