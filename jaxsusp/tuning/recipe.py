"""Tuning recipes (TOML): parsed, validated with the key and line of every error, and turned into a problem."""

from __future__ import annotations

import dataclasses
import math
import os
import re

from .. import config, limits, road
from ..config import Field, Spec
from ..controllers.make import is_import_path, make, resolve
from ..integrate import time_grid_problem
from ..params import VehicleParams
from .checks import check_problem, check_problem_memory, check_run_length, check_start, finite_numbers, fraction
from .loss import passive_reference
from .problem import FAMILIES, TUNABLE, LossWeights, TuningProblem, tunable_names

__all__ = ["load_recipe", "controller_from_recipe", "problem_from_recipe", "checked_recipe_problem",
           "check_recipe_length"]

def _names(v) -> str | None:
    """None for a non-empty list of distinct names, else the error."""
    if not v:
        return "an empty list; allowed: one or more parameter names"
    twice = [n for i, n in enumerate(v) if n in v[:i]]
    return f"{twice[0]!r} is listed twice; allowed: each parameter once" if twice else None


def _kind(v) -> str | None:
    """None for a built-in family or an import path, else the error."""
    if v in FAMILIES or is_import_path(v):
        return None
    return (f"{v!r}; allowed: {', '.join(FAMILIES)}, or an import path 'package.module:factory' to a user's "
            f"factory(car, **options)")


def _widths(v) -> str | None:
    """None for a non-empty list of integers >= 1 (a network's hidden layers), else the error."""
    ok = v and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in v)
    return None if ok else f"{v!r}; allowed: one or more integer widths >= 1, e.g. [32, 32]"


_RECIPE = Spec({
    "name": Field((str,), "recipe name", default="tune"),
    "kind": Field((str,), "controller kind: a family or a user's import path", check=_kind),
    "family": Field((str,), "controller kind (a synonym of kind)", check=_kind),
    "parameters": Field((list,), "names of the tuned parameters", required=True, check=_names),
    "steps": Field((int,), "optimiser steps", default=50, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "learning_rate": Field((float,), "Adam learning rate", default=0.05, check=config.positive),
    "mode": Field((str,), "gradient mode", default="auto", check=config.one_of("auto", "reverse", "forward")),
    "eval_every": Field((int,), "steps between validations", default=5,
                        check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "seed": Field((int,), "PRNG seed", default=0, check=lambda v: None if v >= 0 else f"{v} must be >= 0"),
    "patience": Field((int,), "validations in a row with a rising loss before a warning", default=3,
                      check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "on_rising": Field((str,), "what a rising validation loss does", default="warn",
                       check=config.one_of("warn", "stop")),
})


_ROADS = Spec({
    "road_class": Field((str, float), "ISO 8608 class or Gd(n0)", default="C"),
    "speeds": Field((list,), "speeds [m/s]", default=[20.0],
                    check=lambda v: None if v else "an empty list; allowed: one or more speeds > 0 [m/s]"),
    "duration": Field((float,), "seconds per road", default=10.0, check=config.positive),
    "dt": Field((float,), "step [s]", default=1e-3, check=config.positive),
    "warmup": Field((float,), "dropped from the metrics [s]", default=2.0, check=config.nonnegative),
    "batch": Field((int,), "roads per step", default=256, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "validation": Field((int,), "held-out roads", default=256, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "checkpoint_every": Field((int,), "steps per checkpointed scan chunk", default=200,
                              check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "truncate": Field((bool,), "truncated backpropagation at chunk boundaries", default=False),
})


_VEHICLE = config.vehicle_spec(list_ok=False)


#: [variants]: the plant's leaves, a value or a list each (tyre_liftoff is static: one compiled
#: program per tyre model, so it is a [vehicle] setting, or a sweep axis)
_VARIANTS = Spec({k: f for k, f in config.vehicle_spec(list_ok=True).fields.items() if k != "tyre_liftoff"})


_LOSS = Spec({k: Field((float,), f"loss weight/limit {k}", default=getattr(LossWeights(), k),
                       check=(fraction if k == "tyre_bound" else config.positive if k.endswith("_limit")
                              else config.nonnegative))
              for k in (f.name for f in dataclasses.fields(LossWeights))})


#: the keys of [controller] per family: the factory's keyword arguments (ranges the factory or the
#: controller's validate() does not check are checked here)
_PSMC_LEAVES = ("k1", "k0", "T", "Q", "R", "eta", "eps", "rate", "M0", "centres", "widths", "ref_hz", "ref_zeta",
                "groundhook", "u_max")


_CONTROLLER = {
    "passive": Spec({}),
    "skyhook": Spec({"c_sky": Field((float,), "skyhook damping [N s/m]", check=config.nonnegative),
                     "ideal": Field((bool,), "cancel the passive damper's linear term"),
                     "u_max": Field((float,), "actuator force limit [N]", check=config.positive)}),
    "lqr": Spec({**{k: Field((float,), f"LQR weight {k}", check=config.nonnegative)
                    for k in ("heave", "pitch", "roll", "susp_defl", "tyre_defl")},
                 **{k: Field((float,), f"LQR {k}", check=config.positive)
                    for k in ("force", "travel", "force_scale", "speed", "f0", "u_max")},
                 "model_actuator_tau": Field((float,), "actuator lag the design assumes [s] (default: the "
                                             "[vehicle] table's; 0: ideal actuators)", check=config.nonnegative)}),
    "preview_lqr": Spec({**{k: Field((float,), f"preview LQR weight {k}", check=config.nonnegative)
                            for k in ("heave", "pitch", "roll", "susp_defl", "tyre_defl")},
                         **{k: Field((float,), f"preview LQR {k}", check=config.positive)
                            for k in ("force", "travel", "force_scale", "speed", "f0", "u_max", "dt")},
                         "lookahead": Field((float,), "look-ahead sensor's distance ahead of the front wheels [m]",
                                            check=config.nonnegative),
                         "noise": Field((float,), "measurement noise of the preview [m]", check=config.nonnegative),
                         "wheelbase": Field((bool,), "preview the rear wheels from the front tracks"),
                         "model_actuator_tau": Field((float,), "actuator lag the design assumes [s] (default: the "
                                                     "[vehicle] table's; 0: ideal actuators)",
                                                     check=config.nonnegative)}),
    "psmc": Spec({**{k: Field((float, list), f"PSMC {k}", check=finite_numbers) for k in _PSMC_LEAVES},
                  "reference": Field((str,), "reference of the sliding surface", check=config.one_of("lowpass", "zero")),
                  "robust": Field((str,), "robust term", check=config.one_of("sat", "sign")),
                  "stats_after": Field((float,), "start of the sigma statistics [s]", check=config.nonnegative),
                  "model_actuator_tau": Field((float,), "actuator lag the prediction assumes [s] (default: the "
                                              "[vehicle] table's; 0: the article's law)", check=config.nonnegative)}),
    "policy": Spec({"key": Field((int,), "seed of the initial weights",
                                 check=lambda v: None if v >= 0 else f"{v} must be >= 0"),
                    "hidden": Field((list,), "hidden layers' widths", check=_widths),
                    "u_max": Field((float,), "actuator force limit [N]", check=config.positive),
                    "output_scale": Field((float,), "initial output layer relative to LeCun's", check=config.positive),
                    "lookahead": Field((float,), "look-ahead sensor's distance ahead of the front wheels [m]",
                                       check=config.nonnegative),
                    "wheelbase": Field((bool,), "preview the rear wheels from the front tracks"),
                    "noise": Field((float,), "measurement noise of the preview [m]", check=config.nonnegative),
                    **{k: Field((float,), f"policy {k}", check=config.positive)
                       for k in ("speed", "dt", "preview_spacing")}}),
}


#: LQR's tuned fields and the factory keywords that set them
_LQR_KEYS = {"w_acc": ("heave", "pitch", "roll"), "w_defl": ("susp_defl",), "w_tyre": ("tyre_defl",),
             "w_force": ("force",)}


def _controller_key(family: str, field: str, table: dict, fallback: tuple) -> tuple:
    """The recipe key that sets the controller's ``field`` (``fallback`` where the table does not)."""
    for k in _LQR_KEYS.get(field, (field,)) if family in ("lqr", "preview_lqr") else (field,):
        if k in table:
            return ("controller", k)
    return fallback


def load_recipe(path) -> dict:
    """Parse and validate a tuning recipe (tuning/README.md); nothing is compiled.

    Args:
        path: the TOML file.

    Returns:
        ``tune`` (its ``kind`` and ``family`` both set to the kind given), ``roads``, ``loss``
        (:class:`~jaxsusp.tuning.problem.LossWeights`), ``controller``, ``vehicle`` and ``variants``
        tables, ``pareto`` (as written: :mod:`jaxsusp.pareto` checks it), ``path`` and ``doc`` (for errors with the line), ``base_dir`` (the recipe's folder,
        where a user's kind is looked up first) and ``kind_key`` (``"kind"`` or ``"family"``, the key
        the recipe wrote).

    Raises:
        jaxsusp.config.ConfigError: naming the key and its line.
    """
    doc = config.load(path)
    for key in doc.data:
        if key not in ("tune", "roads", "loss", "controller", "vehicle", "variants", "pareto"):
            raise doc.error((key,), "unknown table; allowed: tune, roads, loss, controller, vehicle, variants, "
                                    "pareto")
    if not isinstance(doc.data.get("pareto", {}), dict):
        raise doc.error(("pareto",), "must be a table; allowed: [pareto] (read by jaxsusp tune --pareto)")
    if "tune" not in doc.data:
        raise doc.error((), "missing table [tune]")
    t = _RECIPE.check(doc, doc.data["tune"], ("tune",))
    given = [k for k in ("kind", "family") if t[k] is not None]
    if not given:
        raise doc.error(("tune",), "missing required key 'kind' (the controller: a family or a user's import path; "
                                   "'family' is a synonym)")
    if len(given) == 2 and t["kind"] != t["family"]:
        raise doc.error(("tune", "family"), f"{t['family']!r} differs from kind = {t['kind']!r}; allowed: one of "
                                            f"the two keys (family is a synonym of kind)")
    kind_key = given[0]
    kind = t["kind"] = t["family"] = t[kind_key]
    base_dir = os.path.dirname(os.path.abspath(os.fspath(path)))
    if kind not in FAMILIES:                # a user's factory: its module found before anything else is read
        try:
            resolve(kind, base_dir)
        except (ValueError, TypeError, ImportError) as e:
            raise doc.error(("tune", kind_key), str(e)) from None
    r = _ROADS.check(doc, doc.data.get("roads", {}), ("roads",))
    w = _LOSS.check(doc, doc.data.get("loss", {}), ("loss",))
    for n in t["parameters"] if kind in FAMILIES else ():   # a user's: checked on its start controller
        if n not in TUNABLE[kind]:
            raise doc.error(("tune", "parameters"), f"cannot tune {n!r} for {kind}; allowed: "
                                                    f"{', '.join(TUNABLE[kind])}")
    for s in r["speeds"]:
        if not (isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s > 0):
            raise doc.error(("roads", "speeds"), f"{s!r} must be a finite number > 0 [m/s]")
        if not limits.SPEED_MIN <= s <= limits.SPEED_MAX:
            raise doc.error(("roads", "speeds"), f"{s!r} m/s is outside the allowed {limits.SPEED_MIN:g}-"
                                                 f"{limits.SPEED_MAX:g} m/s")
    try:
        limits.check_dt(r["dt"], "dt")
    except limits.LimitError as e:
        raise doc.error(("roads", "dt"), str(e)) from None
    problem = config.repeated(r["speeds"])     # a repeated speed would get its roads twice over
    if problem:
        raise doc.error(("roads", "speeds"), problem)
    for key in ("batch", "validation"):
        if r[key] < len(r["speeds"]):
            raise doc.error(("roads", key), f"{r[key]} roads for {len(r['speeds'])} speeds; allowed: at least one "
                                            f"road per speed (>= {len(r['speeds'])})")
    try:
        road.gd_n0(r["road_class"])
        VehicleParams.paper().validate(r["dt"])
    except ValueError as e:
        raise doc.error(("roads",), str(e)) from None
    problem = time_grid_problem(r["duration"], r["dt"], r["warmup"])
    if problem:
        raise doc.error(("roads", problem[0]), problem[1])
    ctrl = doc.data.get("controller", {})
    if kind == "passive" and isinstance(ctrl, dict) and ctrl:
        raise doc.error(("controller", next(iter(ctrl))), "the passive family has no controller parameters; "
                                                           "allowed: no [controller] table")
    # a user's factory takes any keyword arguments it declares: the factory checks them
    _CONTROLLER.get(kind, Spec({}, allow_extra=True)).check(doc, ctrl, ("controller",))
    given = doc.data.get("vehicle", {})
    vh = _VEHICLE.check(doc, given, ("vehicle",))
    vehicle = {k: vh[k] for k in given}
    given = doc.data.get("variants", {})
    va = _VARIANTS.check(doc, given, ("variants",))
    variants = {k: [float(x) for x in (va[k] if isinstance(va[k], list) else [va[k]])] for k in given}
    for k in variants:
        if f"vehicle.{k}" in t["parameters"]:
            raise doc.error(("variants", k), f"vehicle.{k} is tuned; allowed: a field that is not tuned")
    n_cells = len(r["speeds"]) * math.prod(len(v) for v in variants.values())
    for key in ("batch", "validation"):
        if variants and r[key] < n_cells:
            raise doc.error(("roads", key), f"{r[key]} roads for {len(r['speeds'])} speeds x "
                                            f"{n_cells // len(r['speeds'])} plant variants; allowed: at least one "
                                            f"road per speed and variant (>= {n_cells})")
    return dict(tune=t, roads=r, loss=LossWeights(**w), controller=dict(ctrl), vehicle=vehicle, variants=variants,
                pareto=dict(doc.data.get("pareto", {})), path=str(path), doc=doc, base_dir=base_dir,
                kind_key=kind_key)


def controller_from_recipe(recipe: dict):
    """The vehicle and controller at the start of ``recipe``, validated; nothing is compiled.

    ``jaxsusp.controllers.make(kind, car, **table)`` with the ``[controller]`` table, a user's kind
    looked up in the recipe's folder first.

    Args:
        recipe: from :func:`load_recipe`.

    Returns:
        ``(vehicle, controller)``.

    Raises:
        jaxsusp.config.ConfigError: naming the key and its line.
    """
    doc, family, table = recipe["doc"], recipe["tune"]["family"], recipe["controller"]
    kind_key = ("tune", recipe.get("kind_key", "family"))
    car = config.vehicle_from_table(recipe.get("vehicle", {}))
    try:
        car.validate(recipe["roads"]["dt"])
    except ValueError as e:
        # the first field the message names that the [vehicle] table sets ("c2 = 350 must be <= c1 = 300"
        # with c1 in the table points at c1); else the time step, the only other input of the check
        named = [k for k in re.findall(r"(?:VehicleParams\.)?(\w+) =", str(e)) if k in recipe.get("vehicle", {})]
        if named:
            raise doc.error(("vehicle", named[0]), str(e)) from None
        raise doc.error(("roads", "dt"), f"{e} for the car of the [vehicle] table") from None
    try:
        controller = make(family, car, base_dir=recipe.get("base_dir"), **table)
        controller.validate()
    except (TypeError, ValueError) as e:
        text = " ".join(str(e).split()) or type(e).__name__
        m = re.match(r"(\w+)\.(\w+)", text)              # "skyhook.u_max = ...": the field
        key = _controller_key(family, m.group(2), table, ("controller",)) if m else ("controller",)
        m = re.search(r"keyword argument '(\w+)'|option '(\w+)' is unknown", text)   # an option not taken
        if m and (m.group(1) or m.group(2)) in table:
            key = ("controller", m.group(1) or m.group(2))
        elif text.startswith("kind = "):                  # the user's factory returned no controller
            key = kind_key
        raise doc.error(key, text) from None
    if family not in FAMILIES:                              # a user's kind: its names are its leaves
        allowed = tunable_names(family, controller)
        for n in recipe["tune"]["parameters"]:
            if n not in allowed:
                raise doc.error(("tune", "parameters"), f"cannot tune {n!r} for {family}; allowed: "
                                                        f"{', '.join(allowed)} (the controller's array leaves, by "
                                                        f"their dotted paths, and the vehicle's)")
    for n in recipe["tune"]["parameters"]:
        try:
            check_start((n,), car, controller)
        except ValueError as e:
            key = ("tune", "parameters") if n.startswith("vehicle.") else \
                _controller_key(family, n, table, ("tune", "parameters"))
            raise doc.error(key, str(e)) from None
    return car, controller


def problem_from_recipe(recipe: dict) -> tuple[TuningProblem, dict]:
    """The tuning problem of a loaded recipe, with its passive reference.

    Every check with the key and line comes before the passive reference is compiled.

    Args:
        recipe: from :func:`load_recipe`.

    Returns:
        ``(problem, tune)``: the problem and the recipe's ``[tune]`` table.

    Raises:
        jaxsusp.config.ConfigError: naming the key and its line.
    """
    problem = checked_recipe_problem(recipe)
    return dataclasses.replace(problem, reference=passive_reference(problem)), recipe["tune"]


def checked_recipe_problem(recipe: dict) -> TuningProblem:
    """The recipe's tuning problem without its passive reference, checked (sizes first); nothing is compiled.

    Args:
        recipe: from :func:`load_recipe`.

    Returns:
        The problem (its ``reference`` empty).

    Raises:
        jaxsusp.config.ConfigError: naming the key and its line.
    """
    t, r = recipe["tune"], recipe["roads"]
    car, controller = controller_from_recipe(recipe)
    kw = dict(road_class=r["road_class"], speeds=tuple(float(s) for s in r["speeds"]), duration=float(r["duration"]),
              dt=float(r["dt"]), warmup=float(r["warmup"]), batch=r["batch"], n_val=r["validation"],
              checkpoint_every=r["checkpoint_every"], truncate=r["truncate"], seed=t["seed"])
    variants = tuple((k, tuple(v)) for k, v in recipe.get("variants", {}).items())
    problem = TuningProblem(family=t["family"], names=tuple(t["parameters"]), base_vehicle=car,
                            base_controller=controller, weights=recipe["loss"], variants=variants, **kw)
    for what, key in (("batch", "batch"), ("n_val", "validation")):     # before any road is drawn
        try:
            check_problem_memory(problem, what, key, kind="forward" if what == "batch" and t["mode"] == "forward"
                                 else None)
        except limits.LimitError as e:
            raise recipe["doc"].error(("roads", key), str(e)) from None
    try:
        check_problem(problem)
    except ValueError as e:
        text = str(e)
        if text.startswith("variants: the plant "):        # a variant's car: its key, else the table
            m = re.match(r"variants: the plant .*VehicleParams\.(\w+)", text)
            key = ("variants", m.group(1)) if m and m.group(1) in recipe["variants"] else ("variants",)
            raise recipe["doc"].error(key, text[len("variants: "):]) from None
        raise recipe["doc"].error(("tune",), text) from None
    return problem


def check_recipe_length(recipe: dict, *, allow_long: bool = False) -> None:
    """Refuse a recipe whose run would simulate more than :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps.

    The estimate is :func:`~jaxsusp.tuning.checks.work_estimate`'s; nothing is compiled.

    Args:
        recipe: from :func:`load_recipe`.
        allow_long: accept a longer run (``--allow-long``).

    Raises:
        jaxsusp.config.ConfigError: naming ``tune.steps`` and its line, the estimate and the override.
    """
    t, r = recipe["tune"], recipe["roads"]
    try:
        check_run_length(t["steps"], r["batch"], r["validation"], int(round(r["duration"] / r["dt"])), t["eval_every"],
                         name="steps (or roads.batch, roads.duration)", allow_long=allow_long)
    except limits.LimitError as e:
        raise recipe["doc"].error(("tune", "steps"), str(e)) from None
