"""Batch Monte Carlo sweeps: a grid over controllers, roads, speeds and vehicle variants, run in
jitted, device-sharded chunks with the roads and the metrics generated inside the rollout,
written atomically chunk by chunk so an interrupted sweep resumes without losing work.

A sweep file (TOML, see ``sweeps/README.md``)::

    [sweep]       name, seed, realisations, duration, dt, warmup, precision, metrics, bands
    [road]        classes = ["A", "C"], speeds = [10, 20], layouts = ["delayed"]
    [vehicle]     any VehicleParams field, a value or a list (a grid axis), e.g. m = [1280, 1600]
    [[controller]] kind = "passive" | "skyhook" | "lqr" | "psmc", with its parameters (a list of
                  scalars is a grid axis; vector parameters take a list, a list of lists is a grid),
                  or kind = "tuned", run = "runs/psmc": the result of a ``jaxsusp tune`` run

Every realisation's road noise derives from the sweep seed and the realisation index alone
(``fold_in(PRNGKey(seed), r)``): every grid point sees the same road realisations (common random
numbers, so differences between controllers are not blurred by different roads), and no result
depends on the chunk size, the device count or the order of execution.
"""

from __future__ import annotations

import dataclasses
import hashlib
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

from . import config, controllers, io, road
from ._progress import Progress
from .config import Field, Spec
from .metrics import SUMMARY_UNITS
from .params import VehicleParams
from .integrate import control_steps, time_grid_problem
from .simulate import simulate, simulate_metrics
from .streaming import band_name, bands_problem
from .tune import load_tuned

__all__ = ["SweepDefinition", "GridPoint", "load_sweep", "run_sweep", "summarise", "CONTROLLER_KINDS"]

CONTROLLER_KINDS = ("passive", "skyhook", "lqr", "psmc", "tuned")

_SWEEP = Spec({
    "name": Field((str,), "sweep name", default="sweep"),
    "seed": Field((int,), "PRNG seed of the roads", default=0,
                  check=lambda v: None if 0 <= v < 2 ** 32 else f"{v} must be in [0, 2^32)"),
    "realisations": Field((int,), "road realisations per grid point", required=True,
                          check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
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
_CONTROLLERS = {
    "passive": Spec({"kind": Field((str,)), "label": _LABEL}),
    "skyhook": Spec({"kind": Field((str,)), "label": _LABEL,
                     "c_sky": Field((float,), "skyhook damping [N s/m]", default=3000.0, list_ok=True,
                                    check=config.nonnegative),
                     "ideal": Field((bool,), "ideal form (cancel c1)", default=False, list_ok=True),
                     "u_max": Field((float,), "force limit [N]", list_ok=True, check=config.positive)}),
    "lqr": Spec({"kind": Field((str,)), "label": _LABEL,
                 **{w: Field((float,), f"LQR weight on {w}", list_ok=True, check=config.nonnegative)
                    for w in ("heave", "pitch", "roll", "susp_defl", "tyre_defl")},
                 "force": Field((float,), "LQR weight on force", list_ok=True, check=config.positive),
                 **{w: Field((float,), w, list_ok=True, check=config.positive)
                    for w in ("travel", "force_scale", "speed", "u_max")},
                 "model_actuator_tau": Field((float,), "actuator lag the design assumes [s] (default: the car's; "
                                             "0: ideal actuators)", list_ok=True, check=config.nonnegative)}),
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
_STATIC = {"skyhook": ("ideal",), "psmc": ("reference", "robust"), "lqr": (), "passive": (), "tuned": ("run",)}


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

    def group(self) -> tuple:
        statics = tuple((k, v) for k, v in self.ctrl_params if k in _STATIC[self.kind])
        vehicle = dict(self.vehicle)   # static structure: the tyre model, and whether the actuator lags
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
    #: the content of every tuned run's tuned_parameters.json the sweep reads ("" without one)
    tuned_text: str = ""

    @property
    def digest(self) -> str:
        """Identifies the results: the file's content and that of the tuned runs it reads (so a
        changed sweep, or a run tuned again, never mixes results)."""
        return hashlib.sha256((self.text + self.tuned_text).encode()).hexdigest()[:16]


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
        if not config._is(x, (float,)):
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


def _controller_problem(kind: str, cp: tuple) -> tuple | None:
    """``(key or None, message)`` if the configuration's controller (built for the paper's car)
    fails its own validation, else None: every range check the controller makes, before compiling."""
    try:
        _controller_of(kind, dict(cp), VehicleParams.paper(), speed=20.0).validate()
    except ValueError as e:
        m = re.match(rf"{kind}\.(\w+)", str(e))
        key = m.group(1) if m and m.group(1) in dict(cp) else None
        return key, str(e)
    return None


def load_sweep(path) -> SweepDefinition:
    """Parse and validate a sweep file; every error names the key and the line."""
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
    ctrl_points, seen, tuned = [], {}, {}
    for i, t in enumerate(ctrl_tables):
        where = ("controller", i)
        kind = t.get("kind") if isinstance(t, dict) else None
        if kind not in CONTROLLER_KINDS:
            raise doc.error(where + ("kind",), f"{kind!r}; allowed: {', '.join(CONTROLLER_KINDS)}")
        t = _CONTROLLERS[kind].check(doc, t, where)
        params = {k: (_check_vector(doc, where + (k,), v, _VEC[k], k in _VEC_ZERO_OK)
                      if kind == "psmc" and k in _VEC else _grid_values(v))
                  for k, v in t.items() if k not in ("kind", "label") and v is not None}
        if kind == "tuned":
            params["run"] = [_tuned_run(doc, where + ("run",), r, vh, tuned) for r in params["run"]]
        names = sorted(params)
        for combo in itertools.product(*(params[k] for k in names)):
            cp = tuple(zip(names, combo))
            label = t.get("label") or (os.path.basename(dict(cp)["run"]) if kind == "tuned" else
                                       kind + ("-ideal" if dict(cp).get("ideal") else ""))
            problem = _controller_problem(kind, cp)
            if problem:
                raise doc.error(where + ((problem[0],) if problem[0] else ()), problem[1])
            same = seen.setdefault(repr((label, kind, cp)), i)
            if same != i:
                raise doc.error(where, f"repeats a configuration of controller[{same}] under the same label "
                                       f"{label!r}; remove it, or give it a label of its own")
            ctrl_points.append((label, kind, cp))
    classes = _road_classes(doc, rd["classes"])
    speeds = [float(s) for s in _grid_values(rd["speeds"])]
    layouts = _grid_values(rd["layouts"])
    v_names = sorted(k for k, v in vh.items() if v is not None)
    v_combos = list(itertools.product(*(_grid_values(vh[k]) for k in v_names))) or [()]
    points = []
    for (label, kind, cp), c, s, lay, vc in itertools.product(ctrl_points, classes, speeds, layouts, v_combos):
        vehicle = tuple((k, v if isinstance(v, bool) else float(v)) for k, v in zip(v_names, vc))
        if kind == "tuned":             # the run's tuned vehicle fields (a tuned damper) join the plant
            vehicle = tuple(sorted(vehicle + tuned[dict(cp)["run"]][1]))
        try:
            _vehicle(vehicle).validate(sw["dt"])
        except ValueError as e:
            m = re.match(r"VehicleParams\.(\w+)", str(e))     # a field's own error: that key's line
            raise doc.error(("vehicle", m.group(1)) if m and m.group(1) in vh else ("vehicle",), str(e)) from None
        points.append(GridPoint(index=len(points), controller=label, kind=kind, ctrl_params=cp, road_class=c,
                                gd=float(road.gd_n0(c)), speed=s, layout=lay, vehicle=vehicle))
    with open(path) as f:
        text = f.read()
    return SweepDefinition(path=str(path), text=text, name=sw["name"], seed=sw["seed"],
                           realisations=sw["realisations"], duration=float(sw["duration"]), dt=float(sw["dt"]),
                           warmup=float(sw["warmup"]), control_dt=sw["control_dt"], precision=sw["precision"],
                           metrics=metrics, bands=tuple(bands), chunk_steps=sw["chunk_steps"], points=tuple(points),
                           tuned_text="".join(tuned[r][0] for r in sorted(tuned)))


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
    try:
        vehicle, _ = load_tuned(path)
    except (ValueError, KeyError, TypeError) as e:
        raise doc.error(where, f"{run!r}: {e}") from None
    with open(file, encoding="utf-8") as f:
        text = f.read()
    fields = [n.split(".", 1)[1] for n in json.loads(text)["start_configuration"]["parameters"]
              if n.startswith("vehicle.")]
    seen[path] = (text, tuple((k, float(getattr(vehicle, k))) for k in fields))
    both = sorted(k for k in fields if vehicle_table.get(k) is not None)
    if both:
        raise doc.error(where, f"{run!r} tuned vehicle.{both[0]}, which the [vehicle] table also sets; allowed: "
                               f"a [vehicle] table without the run's tuned fields")
    return path


def _vehicle(fields: tuple) -> VehicleParams:
    return config.vehicle_from_table(dict(fields))


def _controller(point: GridPoint, car: VehicleParams):
    return _controller_of(point.kind, dict(point.ctrl_params), car, point.speed)


def _controller_of(kind: str, p: dict, car: VehicleParams, speed: float):
    """The controller of one configuration ``p`` (parameter name -> value), designed for ``car``
    (an LQR without its own ``speed`` is designed for the grid point's ``speed``)."""
    if kind == "passive":
        return controllers.passive()
    if kind == "tuned":                 # the tuned controller as it was tuned: its design car is its own
        return load_tuned(p["run"])[1]
    if kind == "skyhook":
        return controllers.skyhook(p.get("c_sky", 3000.0), ideal=bool(p.get("ideal", False)),
                                   u_max=p.get("u_max"), model=car)
    if kind == "lqr":
        kw = {k: v for k, v in p.items()}
        kw.setdefault("speed", speed)
        return controllers.lqr(car, **kw)
    scale = p.pop("model_scale_m", None)
    model = car.linear() if scale is None else car.linear().replace(m=car.m * scale)
    return controllers.psmc(car, model=model, **p)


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


def _plan(defn: SweepDefinition, chunk_size: int):
    """Chunks: (group id, chunk index, [(point, realisation), ...]) in a fixed order."""
    plan = []
    for g, pts in enumerate(_computed_groups(defn)):
        elements = [(p, r) for p in pts for r in range(defn.realisations)]
        for c in range(0, len(elements), chunk_size):
            plan.append((g, c // chunk_size, elements[c:c + chunk_size]))
    return plan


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


def effective_chunk_size(defn: SweepDefinition, size: int, n_devices: int) -> int:
    """The chunk size a run uses (and its manifest records): ``size`` rounded up to whole shards
    per device, but no more than the largest group's element count (a chunk never spans groups,
    so a larger size only simulates padding). The cap does not depend on the device count: a
    small sweep resumes on any machine."""
    return min(max(n_devices, _round_up(size, n_devices)), _largest_group(defn))


def _largest_group(defn: SweepDefinition) -> int:
    return max(len(pts) for pts in _computed_groups(defn)) * defn.realisations


def _manifest_conflict(old: dict, new: dict, largest: int) -> str | None:
    """What makes an output directory's manifest ``old`` incompatible with this run's, or None.
    Chunk sizes of at least the ``largest`` group's element count give the same chunks (one per
    group): they agree (a directory written before the chunk size was capped resumes)."""
    problems = []
    if old.get("digest") != new["digest"]:
        problems.append(f"of a different sweep definition (digest {old.get('digest')}; this file's is "
                        f"{new['digest']}): use another --out directory")
    same = lambda a, b: a == b or (isinstance(a, int) and min(a, largest) == min(b, largest))  # noqa: E731
    if old.get("copied_points", 0) != new.get("copied_points", 0):
        problems.append(f"planned with {old.get('copied_points', 0)} passive point(s) copied from the same car "
                        f"at another actuator_tau (this run copies {new.get('copied_points', 0)}: its chunks hold "
                        f"other elements): use another --out directory")
    if not same(old.get("chunk_size"), new["chunk_size"]):
        problems.append(f"computed at chunk size {old.get('chunk_size')} (this run's is {new['chunk_size']}): "
                        f"use --chunk-size {old.get('chunk_size')}, or another --out directory")
    return "; and ".join(problems) or None


def chunk_size_for(defn: SweepDefinition, max_memory: float, n_devices: int) -> int:
    """Elements per chunk so that one chunk's working set stays under ``max_memory`` bytes: per car,
    the road chunk and its noise, the rear-wheel history, the carried state and metric accumulators.
    On CPU devices at most 512 cars per device: beyond that a step's arrays leave the cache
    (benchmarks/RESULTS.md, pipeline scaling: 62 ns per car-step at 512 cars per device, 77 at 2048,
    105 at 8192; the article grid ran in 1 min 26 s in chunks of 1024 cars on 2 devices, 1 min 56 s
    in chunks of 8000). Elsewhere (accelerators want large batches) at most 8192."""
    item = 4 if defn.precision == "float32" else 8
    steps = min(defn.chunk_steps, int(round(defn.duration / defn.dt)))
    history = max(int(math.ceil(3.1 / (min(p.speed for p in defn.points) * defn.dt))) + 3, 2)
    per_car = item * (steps * (4 + 4 + 8) + 2 * history + 600)
    n = max(1, int(max_memory // per_car))
    n = min(n, 512 * n_devices if jax.default_backend() == "cpu" else 8192)
    return max(n_devices, n - n % n_devices)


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
    matrix for every car, and the rollout's small matrix products stay dots (measured, passive car,
    1024 x 4 s, float32: 0.37 s against 0.88 s with the same car given per element). Decided per
    group, so the results do not depend on the chunking."""
    designs = {}
    for p in pts:
        car = _vehicle(p.vehicle)
        designs[p.index] = (car, controllers.designed(_controller(p, car)))
    cars, ctrls = zip(*designs.values())
    return (designs, cars[0] if len({p.vehicle for p in pts}) == 1 else None,
            ctrls[0] if _same_trees(ctrls) else None)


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
    out = simulate_metrics(car_b, ctrl_b, stream, defn.dt, warmup=defn.warmup, bands=defn.bands,
                           control_dt=defn.control_dt, chunk_steps=min(defn.chunk_steps, stream.n_steps))
    n = len(elements)
    arrays = {k: np.asarray(v)[:n] for k, v in out.items() if defn.metrics is None or k in defn.metrics
              or k in ("diverged", "diverged_step")}
    arrays["point"] = np.array([p.index for p, _ in elements])
    arrays["realisation"] = np.array([r for _, r in elements])
    return arrays


def run_sweep(path, out_dir, *, max_memory: float = 2e9, chunk_size: int | None = None,
              save_traces: int = 0, shard: tuple[int, int] = (0, 1), progress: bool = True) -> list[dict] | None:
    """Run (or resume) the sweep in ``path``, writing into ``out_dir``.

    Finished chunks are files ``out_dir/chunks/*.npz`` written atomically; a rerun of the same sweep
    skips them, so an interrupted sweep resumes where it stopped and ends with the same results.
    ``shard = (i, n)`` runs only every n-th chunk starting at i (one process of a multi-host run);
    the results are assembled by whichever run finds every chunk done. Returns the summary rows, or
    None when chunks of other shards are still missing.
    """
    defn = load_sweep(path)
    if defn.precision == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(f"{path}: precision = 'float64' needs 64-bit JAX: call "
                         f"jax.config.update('jax_enable_x64', True) before creating any array (the "
                         f"jaxsusp command line does), or set precision = 'float32'")
    n_dev = jax.local_device_count()
    size = chunk_size or chunk_size_for(defn, max_memory, n_dev)
    if size < 1:
        raise ValueError(f"chunk_size = {size} must be >= 1")
    size = effective_chunk_size(defn, size, n_dev)
    if not (0 <= shard[0] < shard[1]):
        raise ValueError(f"shard = {shard[0]}/{shard[1]} must satisfy 0 <= i < n")
    os.makedirs(os.path.join(out_dir, "chunks"), exist_ok=True)
    manifest = dict(sweep=defn.name, digest=defn.digest, chunk_size=size, points=len(defn.points),
                    realisations=defn.realisations)
    copies = _copies(defn)
    if copies:        # recorded only where there are any: other sweeps' directories resume as before
        manifest["copied_points"] = len(copies)
    mpath = os.path.join(out_dir, "manifest.json")
    conflict = None
    if os.path.exists(mpath):
        with open(mpath) as f:
            conflict = _manifest_conflict(json.load(f), manifest, _largest_group(defn))
    finished = [f for f in os.listdir(os.path.join(out_dir, "chunks")) if f.endswith(".npz")]
    if conflict and finished:
        raise ValueError(f"{out_dir} holds {len(finished)} finished chunk(s) {conflict}")
    if conflict or not os.path.exists(mpath):     # a directory without finished chunks is reused
        io.write_json_atomic(mpath, manifest)
    plan = _plan(defn, size)
    groups = _computed_groups(defn)
    pad = [_round_up(min(size, len(pts) * defn.realisations), n_dev) for pts in groups]
    history = [_group_history(defn, pts) for pts in groups]   # one program per group and pad
    designs = {}                                                # per group, on its first chunk to run
    mine = [c for i, c in enumerate(plan) if i % shard[1] == shard[0]]
    veh_s = lambda chunk: len(chunk[2]) * defn.duration  # noqa: E731
    total = sum(veh_s(c) for c in mine)
    done_files = set(os.listdir(os.path.join(out_dir, "chunks")))
    name_of = lambda g, c: f"g{g:03d}-c{c:05d}.npz"  # noqa: E731
    # counted in simulated vehicle-seconds (cars x seconds of road): chunks differ in duration
    with Progress(int(total), f"sweep {defn.name}", unit="vehicle-s", disable=not progress) as bar:
        t0 = time.perf_counter()
        for g, c, elements in mine:
            fname = name_of(g, c)
            if fname in done_files:
                bar.skip(int(veh_s((g, c, elements))))
                continue
            if g not in designs:
                designs[g] = _group_designs(groups[g])
            arrays = _run_chunk(defn, elements, pad[g], history[g], designs[g])
            arrays["digest"] = np.frombuffer(defn.digest.encode(), dtype=np.uint8)
            io.save_npz_atomic(os.path.join(out_dir, "chunks", fname), arrays)
            bar.update(int(veh_s((g, c, elements))), diverged=int(np.sum(arrays["diverged"])))
        elapsed = time.perf_counter() - t0
    done_files = set(os.listdir(os.path.join(out_dir, "chunks")))
    if any(name_of(g, c) not in done_files for g, c, _ in plan):
        return None
    rows = summarise(defn, out_dir, [name_of(g, c) for g, c, _ in plan])
    if save_traces:
        _save_traces(defn, out_dir, save_traces)
    io.write_text_atomic(os.path.join(out_dir, "sweep.toml"), defn.text)
    io.write_json_atomic(os.path.join(out_dir, "versions.json"), dict(io.versions(), devices=n_dev,
                                                                      last_run_seconds=elapsed))
    return rows


def summarise(defn: SweepDefinition, out_dir, files) -> list[dict]:
    """Assemble the chunks into ``results.csv`` (one row per grid point x realisation),
    ``summary.csv`` (mean, std, 95% CI per point; diverged elements excluded and counted) and
    ``diverged.csv`` (grid point, realisation, road key, step of every diverged element)."""
    parts = [io.load_npz(os.path.join(out_dir, "chunks", f)) for f in files]
    for f, p in zip(files, parts):
        if bytes(p.pop("digest")).decode() != defn.digest:
            raise ValueError(f"chunk {f} belongs to another sweep definition")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    copies = _copies(defn)
    if copies:                        # the rows of the points copied from another (_copies)
        sel = {d: data["point"] == src for d, src in copies.items()}
        data = {k: np.concatenate([v] + [np.full(int(m.sum()), d) if k == "point" else v[m]
                                         for d, m in sel.items()]) for k, v in data.items()}
    order = np.lexsort((data["realisation"], data["point"]))
    data = {k: v[order] for k, v in data.items()}
    metric_names = [k for k in data if k not in ("point", "realisation", "diverged", "diverged_step")]
    points = {p.index: p for p in defn.points}
    rows = []
    for i in range(data["point"].size):
        p = points[int(data["point"][i])]
        rows.append(dict(**p.columns(), realisation=int(data["realisation"][i]),
                         **{m: float(data[m][i]) for m in metric_names}, diverged=int(data["diverged"][i])))
    io.write_csv_atomic(os.path.join(out_dir, "results.csv"), rows)
    def key_hex(r):  # the realisation's road key, as jax.random.key_data words
        words = np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.PRNGKey(defn.seed), r)))
        return "".join(f"{int(w):08x}" for w in words.ravel())

    bad = [dict(**points[int(data["point"][i])].columns(), realisation=int(data["realisation"][i]),
                seed=defn.seed, key_data=key_hex(int(data["realisation"][i])), step=int(data["diverged_step"][i]))
           for i in np.flatnonzero(data["diverged"] > 0)]
    io.write_csv_atomic(os.path.join(out_dir, "diverged.csv"),
                        bad or [dict(point="", realisation="", seed="", key_data="", step="")])
    summary = []
    for idx, p in points.items():
        sel = data["point"] == idx
        ok = sel & (data["diverged"] == 0)
        row = dict(**p.columns(), n=int(np.sum(ok)), n_diverged=int(np.sum(sel) - np.sum(ok)))
        for m in metric_names:
            v = data[m][ok]
            n = v.size
            mean = float(np.mean(v)) if n else math.nan
            sd = float(np.std(v, ddof=1)) if n > 1 else math.nan
            half = 1.96 * sd / math.sqrt(n) if n > 1 else math.nan
            row.update({f"{m}_mean": mean, f"{m}_std": sd, f"{m}_ci95_lo": mean - half, f"{m}_ci95_hi": mean + half})
        summary.append(row)
    io.write_csv_atomic(os.path.join(out_dir, "summary.csv"), summary)
    return summary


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
