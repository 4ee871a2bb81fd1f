"""Pareto fronts: every controller family tuned at several road-holding bounds, so families are
compared at equal tyre load and travel (the comparison the article does not make).

A front's families (:data:`PARETO_FAMILIES`), each a kind of :func:`jaxsusp.controllers.make`, the
options it starts from and the parameters tuned:

========================== ============= ========================================== ================================
family                     kind          start                                      tuned
========================== ============= ========================================== ================================
``passive``                passive       the recipe's car                           ``vehicle.c1``
``skyhook``                skyhook       ideal, ``c_sky`` 3000 N s/m, 3 kN          ``c_sky``, ``vehicle.c1``
``lqr``                    lqr           make's                                     ``w_acc, w_defl, w_tyre, w_force``
``psmc``                   psmc          ``groundhook`` 200 N s/m (tunable)         ``k1, k0, R, eps, ref_hz, groundhook``
``preview_lqr_wheelbase``  preview_lqr   the rear wheels previewed from the front   as ``lqr``
``preview_lqr_2m``         preview_lqr   wheelbase and a 2 m look-ahead sensor      as ``lqr``
``preview_lqr_5m``         preview_lqr   wheelbase and a 5 m look-ahead sensor      as ``lqr``
``preview_lqr_10m``        preview_lqr   wheelbase and a 10 m look-ahead sensor     as ``lqr``
``policy``                 policy        the untrained network, no preview          ``weights``
``policy_5m``              policy        wheelbase and a 5 m look-ahead sensor      ``weights``
========================== ============= ========================================== ================================

A previewing family is designed for the recipe's roads: its ``speed`` is their fastest speed (the
horizons and taps it fixes stay within what every road's preview reaches) and its ``dt`` their
step. The roads of a front are the tuning's, on the delayed layout (the rear wheels on the front
tracks), so the wheelbase preview sees the rear wheels' road.

A recipe's ``[pareto]`` table (optional) gives the families of the front (``families = [...]``,
default :data:`DEFAULT_FAMILIES`) and, per family, optimiser settings that replace ``[tune]``'s for
its points (``[pareto.policy]``: ``steps``, ``learning_rate``, ``mode``): a network's weights want
smaller steps than LQR's weights. A family's kind, start options and settings are part of its
points' identity.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import NamedTuple

import numpy as np

from . import config, io, plots
from ._progress import stages
from .config import Field, Spec
from .controllers.make import make
from .tuning.build import make_problem
from .tuning.checkpoint import digest, weights_identity
from .tuning.checks import fraction
from .tuning.optimiser import tune
from .tuning.problem import COMFORT_METRICS, TuningProblem
from .tuning.transforms import apply
from .tuning.recipe import load_recipe

__all__ = ["Family", "PARETO_FAMILIES", "DEFAULT_FAMILIES", "run_pareto", "pareto_front", "check_bounds",
           "check_families", "front_settings", "start_options", "point_problem", "load_point"]


class Family(NamedTuple):
    """A family of a front: a controller kind, the parameters tuned and the options it starts from."""

    kind: str           #: the kind of :func:`jaxsusp.controllers.make`
    names: tuple        #: the tuned parameters
    options: dict       #: ``make``'s options of the start (a previewing kind's speed and step added from the roads)


_LQR_WEIGHTS = ("w_acc", "w_defl", "w_tyre", "w_force")

#: the families a front may hold (module docstring): the passive damper alone, Skyhook, LQR, PSMC, preview
#: LQR and the learned policy with and without preview
PARETO_FAMILIES = {
    "passive": Family("passive", ("vehicle.c1",), {}),
    # the ideal Skyhook at a 3 kN limit; PSMC's groundhook > 0 so that it is tunable (multiplicatively)
    "skyhook": Family("skyhook", ("c_sky", "vehicle.c1"), {"c_sky": 3000.0, "ideal": True, "u_max": 3000.0}),
    "lqr": Family("lqr", _LQR_WEIGHTS, {}),
    "psmc": Family("psmc", ("k1", "k0", "R", "eps", "ref_hz", "groundhook"), {"groundhook": 200.0}),
    "preview_lqr_wheelbase": Family("preview_lqr", _LQR_WEIGHTS, {"wheelbase": True}),
    **{f"preview_lqr_{d:g}m": Family("preview_lqr", _LQR_WEIGHTS, {"wheelbase": True, "lookahead": d})
       for d in (2.0, 5.0, 10.0)},
    "policy": Family("policy", ("weights",), {}),
    "policy_5m": Family("policy", ("weights",), {"wheelbase": True, "lookahead": 5.0}),
}
#: the families of a front whose recipe names none (the command line's ``--families`` or ``[pareto] families``)
DEFAULT_FAMILIES = ("passive", "skyhook", "lqr", "psmc")
DEFAULT_BOUNDS = (0.25, 0.30, 0.35, 0.45, 0.60)

#: the optimiser settings a ``[pareto.<family>]`` table may replace
_FAMILY_SETTINGS = Spec({
    "steps": Field((int,), "optimiser steps per point", check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "learning_rate": Field((float,), "Adam learning rate", check=config.positive),
    "mode": Field((str,), "gradient mode", check=config.one_of("auto", "reverse", "forward")),
})


def check_families(families, name: str = "families") -> tuple:
    """Refuse an empty list of families, an unknown one, or one given twice.

    Args:
        families: family names of :data:`PARETO_FAMILIES`.
        name: the parameter named in the messages.

    Returns:
        ``families`` as a tuple.

    Raises:
        ValueError: naming ``name``, the family and the allowed ones.
    """
    if isinstance(families, str):
        families = (families,)
    families = tuple(families)
    if not families:
        raise ValueError(f"{name} is empty; allowed: one or more of {', '.join(PARETO_FAMILIES)}")
    for i, f in enumerate(families):
        if f not in PARETO_FAMILIES:
            raise ValueError(f"{name}: unknown family {f!r}; allowed: {', '.join(PARETO_FAMILIES)}")
        if f in families[:i]:
            raise ValueError(f"{name}: {f!r} is listed twice; allowed: each family once")
    return families


def front_settings(recipe: dict) -> dict:
    """The recipe's ``[pareto]`` table, checked: its families and each family's optimiser settings.

    Args:
        recipe: from :func:`~jaxsusp.tuning.recipe.load_recipe`.

    Returns:
        ``families`` (a tuple, :data:`DEFAULT_FAMILIES` where the table names none) and ``optimiser``
        (family -> the settings its table gives: ``steps``, ``learning_rate``, ``mode``).

    Raises:
        jaxsusp.config.ConfigError: an unknown key or family, or a bad value, with its line.
    """
    table, doc = recipe.get("pareto") or {}, recipe.get("doc")

    def error(path, message):
        return doc.error(path, message) if doc is not None else ValueError(f"{'.'.join(path)}: {message}")

    out = dict(families=DEFAULT_FAMILIES, optimiser={})
    for key, value in table.items():
        if key == "families":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise error(("pareto", key), f"{value!r} must be a list of family names, e.g. ['lqr', 'policy']")
            try:
                out["families"] = check_families(value, "pareto.families")
            except ValueError as e:
                raise error(("pareto", key), str(e)) from None
        elif key in PARETO_FAMILIES and isinstance(value, dict):
            given = _FAMILY_SETTINGS.check(doc, value, ("pareto", key)) if doc is not None else value
            out["optimiser"][key] = {k: given[k] for k in value}
        else:
            raise error(("pareto", key), f"unknown key; allowed: families, or a family's table [pareto.<family>] "
                                         f"of {', '.join(_FAMILY_SETTINGS.fields)} (families: "
                                         f"{', '.join(PARETO_FAMILIES)})")
    return out


def start_options(family: str, recipe: dict) -> dict:
    """The options of :func:`jaxsusp.controllers.make` that ``family``'s points start from.

    The family's own (:data:`PARETO_FAMILIES`); a previewing one's designed for the recipe's roads:
    ``speed`` their fastest speed and ``dt`` their step.

    Args:
        family: a family of :data:`PARETO_FAMILIES`.
        recipe: from :func:`~jaxsusp.tuning.recipe.load_recipe`.

    Returns:
        The options.
    """
    f = PARETO_FAMILIES[family]
    options = dict(f.options)
    if f.kind == "preview_lqr" or options.get("lookahead") or options.get("wheelbase"):
        r = recipe["roads"]
        options.update(speed=max(float(v) for v in r["speeds"]), dt=float(r["dt"]))
    return options


def pareto_front(recipe: dict, bounds=DEFAULT_BOUNDS, families=None, *, steps: int | None = None,
                 out_dir: str | None = None, progress: bool = True, allow_long: bool = False) -> list[dict]:
    """Tune each family at each tyre-load bound; one row per (family, bound).

    The recipe gives roads, steps, learning rate and the other loss weights; the tyre penalty is
    raised so the bound binds. Each row holds the validation comfort (Wk/We RMS over passive), tyre
    load ratio and peak travel. With ``out_dir``, each point keeps its tuning checkpoint and, once
    finished, its row (``row.json``, with the settings it was made with) in
    ``out_dir/points/<family>_tyre<bound>``: running the same front again resumes every unfinished
    point and takes the finished ones from their rows. A point's checkpoint of other settings
    (learning rate, mode, roads, ...) is refused, as by :func:`~jaxsusp.tuning.optimiser.tune`.

    Args:
        recipe: from :func:`~jaxsusp.tuning.recipe.load_recipe`.
        bounds: the tyre-load bounds, each in (0, 1).
        families: the families of :data:`PARETO_FAMILIES` (default the recipe's ``[pareto] families``,
            else :data:`DEFAULT_FAMILIES`).
        steps: optimiser steps per point (default the family's ``[pareto.<family>]`` steps, else ``[tune]``'s).
        out_dir: where the points are kept (None: nothing kept).
        progress: show the stages on stderr.
        allow_long: let a point run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps.

    Returns:
        The rows, family by family, bound by bound.

    Raises:
        ValueError: a bound out of range, an unknown family (named), or a point's checkpoint of other
            settings.
        jaxsusp.config.ConfigError: a bad ``[pareto]`` table (:func:`front_settings`).
    """
    check_bounds(bounds)
    settings = front_settings(recipe)
    families = settings["families"] if families is None else check_families(families)
    rows = []
    plan = [(f, b) for f in families for b in bounds]
    with stages([f"tune {f} at tyre-load bound {b:g}" for f, b in plan], disable=not progress) as st:
        for family, bound in plan:
            st.next()
            n_steps, learning_rate, mode, car, start, identity = _point_setup(recipe, settings, family, bound, steps)
            point_dir = os.path.join(out_dir, "points", f"{family}_tyre{bound:g}") if out_dir else None
            row_path = os.path.join(point_dir, "row.json") if point_dir else None
            if row_path and os.path.exists(row_path):
                saved = io.read_json(row_path, expect=dict, fix="delete it to take the point from its checkpoint")
                if saved.get("identity") == identity and isinstance(saved.get("row"), dict):   # else: tune again
                    rows.append(saved["row"])
                    continue
            problem = point_problem(recipe, family, bound, car, start)
            res = tune(problem, n_steps, point_dir, learning_rate=learning_rate, mode=mode,
                       eval_every=max(1, n_steps), progress=False, allow_long=allow_long)
            ref = problem.reference
            a = res["after"]
            heave, pitch, roll = (a[k] / np.mean(list(ref[axis].values())) for axis, k in COMFORT_METRICS)
            row = io.to_plain(dict(family=family, tyre_bound=float(bound),
                                   comfort_ratio=float(np.mean([heave, pitch, roll])), heave_wk_ratio=heave,
                                   tyre_load_ratio=a["tyre_load_ratio"], travel_peak=a["susp_defl_peak"],
                                   force_rms=a["force_rms"], force_rate_rms=a["force_rate_rms"], loss=a["loss"],
                                   mode=res["mode"]))
            if row_path:
                io.write_json_atomic(row_path, dict(identity=identity, row=row))
            rows.append(row)
    return rows


def _point_setup(recipe: dict, settings: dict, family: str, bound: float, steps: int | None) -> tuple:
    """A front point's steps, learning rate, mode, car, start controller and identity string."""
    t = recipe["tune"]
    own = settings["optimiser"].get(family, {})
    n_steps = steps or own.get("steps", t["steps"])
    learning_rate, mode = own.get("learning_rate", t["learning_rate"]), own.get("mode", t["mode"])
    car = config.vehicle_from_table(recipe.get("vehicle", {}))
    options = start_options(family, recipe)
    start = make(PARETO_FAMILIES[family].kind, car, **options)
    identity = _point_identity(recipe, family, bound, n_steps, digest((car, start)), learning_rate=learning_rate,
                               mode=mode, options=options)
    return n_steps, learning_rate, mode, car, start, identity


def load_point(recipe: dict, out_dir, family: str, bound: float, *, steps: int | None = None) -> dict | None:
    """A finished front point: its row and its tuned controller, rebuilt from its checkpoint.

    The point is ``out_dir/points/<family>_tyre<bound>`` of :func:`pareto_front` run on ``recipe``;
    it is finished when its ``row.json`` holds the row of these settings (the identity a resumed
    front compares). That identity includes the start's digest, which depends on the float
    precision: read a front at the precision it ran at (float64, ``jax_enable_x64``, for the
    command line's).

    Args:
        recipe: from :func:`~jaxsusp.tuning.recipe.load_recipe`, the front's.
        out_dir: the front's output folder.
        family: a family of :data:`PARETO_FAMILIES`.
        bound: the tyre-load bound of the point, in (0, 1).
        steps: the front's optimiser steps per point, where its command gave them (default the recipe's).

    Returns:
        None where the point is not finished (no row, or the row of other settings); else ``row``
        (as :func:`pareto_front`'s), ``vehicle`` and ``controller`` (the tuned pair, validated) and
        ``steps`` (the optimiser steps it was tuned with).

    Raises:
        ValueError: an unknown family or a bound out of range, naming it.
        jaxsusp.io.BrokenFileError: a finished point's checkpoint is broken or lacks a tuned parameter.
    """
    check_bounds((bound,))
    family = check_families((family,), "family")[0]
    n_steps, _, _, car, start, identity = _point_setup(recipe, front_settings(recipe), family, bound, steps)
    point_dir = os.path.join(os.fspath(out_dir), "points", f"{family}_tyre{bound:g}")
    row_path, ckpt = os.path.join(point_dir, "row.json"), os.path.join(point_dir, "checkpoint.npz")
    if not os.path.exists(row_path):
        return None
    saved = io.read_json(row_path, expect=dict, fix="delete it and run the front again")
    if saved.get("identity") != identity or not isinstance(saved.get("row"), dict):
        return None
    fix = "delete the point's folder and run the front again"
    z = io.load_npz(ckpt, fix=fix)
    f = PARETO_FAMILIES[family]
    problem = TuningProblem(family=f.kind, names=f.names, base_vehicle=car, base_controller=start,
                            weights=recipe["loss"])
    raw = {}
    for n in f.names:
        value = z.get(f"raw/{n}")
        if value is None or int(z["step"]) != n_steps:
            raise io.BrokenFileError(ckpt, f"holds no tuned {n} of step {n_steps}", fix)
        raw[n] = value
    vehicle, controller = apply(problem, raw)
    return dict(row=saved["row"], vehicle=vehicle.validate(), controller=controller.validate(), steps=n_steps)


def point_problem(recipe: dict, family: str, bound: float, car, start):
    """The tuning problem of one front point: the recipe's roads and loss, the tyre penalty raised to bind.

    Args:
        recipe: from :func:`~jaxsusp.tuning.recipe.load_recipe`.
        family: a family of :data:`PARETO_FAMILIES`.
        bound: the tyre-load bound, in (0, 1).
        car: the plant (the recipe's ``[vehicle]``).
        start: the start controller (``make(kind, car, **start_options(family, recipe))``).

    Returns:
        The checked problem, its passive reference computed (:func:`~jaxsusp.tuning.build.make_problem`).
    """
    t, r = recipe["tune"], recipe["roads"]
    weights = dataclasses.replace(recipe["loss"], tyre_bound=float(bound), tyre=10.0)
    return make_problem(PARETO_FAMILIES[family].kind, PARETO_FAMILIES[family].names, vehicle=car, controller=start,
                        weights=weights, road_class=r["road_class"], speeds=tuple(float(s) for s in r["speeds"]),
                        duration=float(r["duration"]), dt=float(r["dt"]), warmup=float(r["warmup"]),
                        batch=r["batch"], n_val=r["validation"], checkpoint_every=r["checkpoint_every"],
                        truncate=r["truncate"], seed=t["seed"],
                        variants=tuple((k, tuple(v)) for k, v in recipe.get("variants", {}).items()))


def check_bounds(bounds) -> None:
    """Refuse tyre-load bounds that are not numbers in (0, 1).

    Args:
        bounds: the bounds (RMS dynamic tyre load / static load).

    Raises:
        ValueError: ``bounds`` is empty, or naming the first bound out of range.
    """
    if not len(bounds):
        raise ValueError("bounds is empty; allowed: one or more tyre-load bounds in (0, 1)")
    for b in bounds:
        problem = fraction(float(b))
        if problem:
            raise ValueError(f"bounds: {problem}")


#: version of a front point's row (2: force_rate_rms, start digest): rows of another are redone
_ROW_FORMAT = 2


def _point_identity(recipe: dict, family: str, bound: float, steps: int, start: str, *, learning_rate=None,
                    mode=None, options=None) -> str:
    """Everything a front point's result depends on, as a string (compared on resume): the
    settings (the learning rate and mode default to ``[tune]``'s), and ``start``, the digest of the
    start car and controller (a changed default or ``[vehicle]`` table is another point); a family
    whose kind is not its name also its kind and start ``options`` (default :func:`start_options`),
    its preview among them."""
    t = recipe["tune"]
    f = PARETO_FAMILIES[family]
    # absent for the families named after their kind: the rows written before the others are still taken
    own = {} if f.kind == family else dict(kind=f.kind, options=start_options(family, recipe) if options is None
                                           else options)
    return json.dumps(dict(family=family, names=list(f.names), bound=float(bound), steps=int(steps),
                           roads=recipe["roads"], loss=weights_identity(recipe["loss"]),
                           learning_rate=t["learning_rate"] if learning_rate is None else learning_rate,
                           mode=t["mode"] if mode is None else mode, seed=t["seed"], start=start,
                           row_format=_ROW_FORMAT, **own,
                           # absent without variants: rows written before robust tuning are still taken
                           **({"variants": recipe["variants"]} if recipe.get("variants") else {})),
                      sort_keys=True, default=str)


def run_pareto(path, out_dir, *, bounds=None, families=None, steps: int | None = None,
               progress: bool = True, allow_long: bool = False) -> list[dict]:
    """``jaxsusp tune FILE --pareto``: the fronts as pareto.csv and two figures (resumable: :func:`pareto_front`).

    Args:
        path: the recipe.
        out_dir: the output folder, locked for the run (:func:`jaxsusp.io.output_lock`).
        bounds: the tyre-load bounds (default :data:`DEFAULT_BOUNDS`).
        families: the families (default as :func:`pareto_front`'s).
        steps: optimiser steps per point (default the recipe's).
        progress: show the stages on stderr.
        allow_long: as :func:`pareto_front`'s (``--allow-long``).

    Returns:
        The rows of :func:`pareto_front`.

    Raises:
        jaxsusp.io.OutputLocked: another process is writing into ``out_dir`` (its holder named).
        jaxsusp.config.ConfigError: the recipe is invalid.
    """
    recipe = load_recipe(path)
    with io.output_lock(out_dir, "jaxsusp tune --pareto"):      # one writer per folder, as a single run
        return _write_pareto(recipe, out_dir, bounds, families, steps, progress, allow_long)


def _write_pareto(recipe: dict, out_dir, bounds, families, steps, progress: bool, allow_long: bool) -> list[dict]:
    """:func:`run_pareto` with ``out_dir`` locked."""
    rows = pareto_front(recipe, tuple(bounds or DEFAULT_BOUNDS), families, steps=steps, out_dir=out_dir,
                        progress=progress, allow_long=allow_long)
    io.write_csv_atomic(os.path.join(out_dir, "pareto.csv"), rows)
    for x, xlabel, fname, xline in (("tyre_load_ratio", "RMS dynamic tyre load / static load", "pareto_tyre_load.png", 1 / 3),
                                    ("travel_peak", "peak suspension travel [m]", "pareto_travel.png",
                                     recipe["loss"].travel_limit)):
        fronts = {}
        for row in rows:
            fronts.setdefault(row["family"], []).append((row[x], row["comfort_ratio"]))
        fig = plots.fronts({k: sorted(v) for k, v in fronts.items()}, xlabel=xlabel,
                           ylabel="comfort: weighted RMS / passive (mean of 3)",
                           title="controllers tuned at equal road holding", xline=xline)
        io.save_figure_atomic(fig, os.path.join(out_dir, fname))
    return rows

