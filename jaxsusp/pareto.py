"""Pareto fronts: every controller family tuned at several road-holding bounds, so families are
compared at equal tyre load and travel (the comparison the article does not make)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from . import config, io, plots
from ._progress import stages
from .controllers.make import make
from .tuning.build import make_problem
from .tuning.checkpoint import digest, weights_identity
from .tuning.checks import fraction
from .tuning.optimiser import tune
from .tuning.problem import COMFORT_METRICS
from .tuning.recipe import load_recipe

__all__ = ["PARETO_FAMILIES", "PARETO_STARTS", "run_pareto", "pareto_front", "check_bounds"]

#: what each family may tune on the front: the passive damper alone, Skyhook, LQR and PSMC
PARETO_FAMILIES = {
    "passive": ("vehicle.c1",),
    "skyhook": ("c_sky", "vehicle.c1"),
    "lqr": ("w_acc", "w_defl", "w_tyre", "w_force"),
    "psmc": ("k1", "k0", "R", "eps", "ref_hz", "groundhook"),
}
#: each family's start on the front: the options of :func:`jaxsusp.controllers.make` for the plant (the
#: ideal Skyhook at a 3 kN limit; PSMC's groundhook > 0 so that it is tunable, by a multiplicative transform)
PARETO_STARTS = {
    "passive": {},
    "skyhook": {"c_sky": 3000.0, "ideal": True, "u_max": 3000.0},
    "lqr": {},
    "psmc": {"groundhook": 200.0},
}
DEFAULT_BOUNDS = (0.25, 0.30, 0.35, 0.45, 0.60)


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
        families: the families (default every one of :data:`PARETO_FAMILIES`).
        steps: optimiser steps per point (default the recipe's).
        out_dir: where the points are kept (None: nothing kept).
        progress: show the stages on stderr.
        allow_long: let a point run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps.

    Returns:
        The rows, family by family, bound by bound.

    Raises:
        ValueError: a bound out of range, or a point's checkpoint of other settings.
    """
    t, r = recipe["tune"], recipe["roads"]
    check_bounds(bounds)
    families = families or tuple(PARETO_FAMILIES)
    rows = []
    plan = [(f, b) for f in families for b in bounds]
    with stages([f"tune {f} at tyre-load bound {b:g}" for f, b in plan], disable=not progress) as st:
        for family, bound in plan:
            st.next()
            n_steps = steps or t["steps"]
            point_dir = os.path.join(out_dir, "points", f"{family}_tyre{bound:g}") if out_dir else None
            row_path = os.path.join(point_dir, "row.json") if point_dir else None
            car = config.vehicle_from_table(recipe.get("vehicle", {}))
            start = make(family, car, **PARETO_STARTS[family])
            identity = _point_identity(recipe, family, bound, n_steps, digest((car, start)))
            if row_path and os.path.exists(row_path):
                saved = io.read_json(row_path, expect=dict, fix="delete it to take the point from its checkpoint")
                if saved.get("identity") == identity and isinstance(saved.get("row"), dict):   # else: tune again
                    rows.append(saved["row"])
                    continue
            weights = dataclasses.replace(recipe["loss"], tyre_bound=float(bound), tyre=10.0)
            problem = make_problem(family, PARETO_FAMILIES[family], vehicle=car, controller=start, weights=weights,
                                   road_class=r["road_class"],
                                   speeds=tuple(float(s) for s in r["speeds"]), duration=float(r["duration"]),
                                   dt=float(r["dt"]), warmup=float(r["warmup"]), batch=r["batch"],
                                   n_val=r["validation"], checkpoint_every=r["checkpoint_every"],
                                   truncate=r["truncate"], seed=t["seed"],
                                   variants=tuple((k, tuple(v)) for k, v in recipe.get("variants", {}).items()))
            res = tune(problem, n_steps, point_dir, learning_rate=t["learning_rate"], mode=t["mode"],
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


def _point_identity(recipe: dict, family: str, bound: float, steps: int, start: str) -> str:
    """Everything a front point's result depends on, as a string (compared on resume): the
    settings, and ``start``, the digest of the start car and controller (a changed default or
    ``[vehicle]`` table is another point)."""
    t = recipe["tune"]
    return json.dumps(dict(family=family, names=list(PARETO_FAMILIES[family]), bound=float(bound), steps=int(steps),
                           roads=recipe["roads"], loss=weights_identity(recipe["loss"]),
                           learning_rate=t["learning_rate"], mode=t["mode"], seed=t["seed"], start=start,
                           row_format=_ROW_FORMAT,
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
        families: the families (default every one).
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

