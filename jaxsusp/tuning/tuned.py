"""The result of a tuning run as JSON: its start configuration written, and the tuned pair rebuilt from it."""

from __future__ import annotations

import dataclasses
import os

import jax.numpy as jnp
import numpy as np

from .. import controllers, io
from ..controllers.make import is_import_path, make
from ..params import ANTI_ROLL_FIELDS, VehicleParams
from .checks import finite_numbers
from .problem import FAMILIES, LossWeights, TuningProblem, parameter_value, tunable_names
from .transforms import apply

__all__ = ["start_configuration", "load_tuned"]

_CLASSES = {c.__name__: c for c in (VehicleParams, controllers.Skyhook, controllers.LQR, controllers.PSMC,
                                    controllers.Passive, controllers.PreviewLQR, controllers.Preview, controllers.Policy,
                                    controllers.PreviewPolicy)}


def _to_plain(x):
    """A vehicle or controller as JSON: ``{"class": name, field: value, ...}``, nested."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {"class": type(x).__name__, **{f.name: _to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if x is None or type(x) in (bool, str, int, float):
        return x
    if isinstance(x, tuple):            # a static sequence, possibly ragged (a policy's taps)
        return [_to_plain(v) for v in x]
    return np.asarray(x).tolist()


def _from_plain(d: dict, where: str = ""):
    """Inverse of :func:`_to_plain` (leaves as arrays of the default float dtype). A vehicle without the
    anti-roll bars' keys (written before them) has none.

    Raises:
        ValueError: naming the key (``where``, dotted) that is missing or of the wrong type.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where or 'the value'} is a JSON {type(d).__name__}, not an object")
    cls = _CLASSES.get(d.get("class"))
    if cls is None:
        raise ValueError(f"{where}.class = {d.get('class')!r}; allowed: {', '.join(_CLASSES)}")
    if cls is controllers.Preview:          # static configuration: its JSON values as they are
        try:
            return cls(**{k: v for k, v in d.items() if k != "class"})
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None
    kw = {}
    for f in dataclasses.fields(cls):
        key = f"{where}.{f.name}"
        if f.name not in d and cls is VehicleParams and f.name in ANTI_ROLL_FIELDS:
            # a file written before the anti-roll bars: the car without them (the default)
            kw[f.name] = jnp.asarray(f.default, dtype=jnp.result_type(float))
            continue
        if f.name not in d:
            raise ValueError(f"{key} is missing")
        v = d[f.name]
        if isinstance(v, dict):
            kw[f.name] = _from_plain(v, key)
        elif f.metadata.get("static", False) or v is None:
            kw[f.name] = _hashable(v)        # a static sequence stays hashable
        else:
            kw[f.name] = _json_array(v, key)
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


def _hashable(v):
    """A static field's JSON value with its lists, nested ones included, as tuples."""
    return tuple(_hashable(x) for x in v) if isinstance(v, list) else v


def _json_array(v, key: str):
    """A JSON number or (nested) list of numbers as an array of the default float dtype."""
    if finite_numbers(v) is not None:
        raise ValueError(f"{key} = {v!r:.60} is not a number or a list of numbers")
    try:
        return jnp.asarray(v, dtype=jnp.result_type(float))
    except (TypeError, ValueError):     # ragged lists
        raise ValueError(f"{key} = {v!r:.60} is not a rectangular list of numbers") from None


def start_configuration(problem: TuningProblem, recipe: dict | None = None) -> dict:
    """The start of a run as JSON, as ``tuned_parameters.json`` holds it.

    Args:
        problem: the tuning problem.
        recipe: the recipe it came from, if any.

    Returns:
        Family and kind (the same string: a built-in family or a user's import path), tuned names,
        every field of the start vehicle and controller, and the recipe's tables (``[controller]`` as
        written); with a recipe also ``options`` (its ``[controller]`` table: the keyword arguments of
        the kind's factory) and ``base_dir`` (the recipe's folder), from which :func:`load_tuned`
        rebuilds a user's controller.
    """
    out = dict(family=problem.family, kind=problem.family, parameters=list(problem.names),
               vehicle=_to_plain(problem.base_vehicle), controller=_to_plain(problem.base_controller))
    if recipe is not None:
        out.update(recipe_path=recipe["path"], tune=recipe["tune"], roads=recipe["roads"],
                   loss=dataclasses.asdict(recipe["loss"]), controller_table=recipe["controller"],
                   vehicle_table=recipe.get("vehicle", {}), options=recipe["controller"],
                   base_dir=recipe.get("base_dir"))
    return out


def load_tuned(out_dir) -> tuple:
    """The tuned ``(vehicle, controller)`` of a ``jaxsusp tune FILE --out DIR`` run, rebuilt from
    ``DIR/tuned_parameters.json`` (its start configuration and the raw variables, through
    :func:`apply`): the same values as the run's ``res["vehicle"], res["controller"]``, validated.

    A built-in family's start controller is rebuilt from its saved fields; a user's kind's from
    the saved kind, options and folder, ``jaxsusp.controllers.make(kind, vehicle, base_dir=...,
    **options)`` (its module looked up in the recipe's folder first, then on ``sys.path``).

    Args:
        out_dir: the run's output folder.

    Returns:
        ``(VehicleParams, controller)``.

    Raises:
        jaxsusp.io.BrokenFileError: the file is missing, not JSON, not an object, lacks a key or
            holds a value of the wrong type or shape, or values the vehicle or controller refuse;
            the message names the file and the key, and says to run the recipe again.
    """
    path = os.path.join(os.fspath(out_dir), "tuned_parameters.json")
    fix = "run the recipe again into this --out (jaxsusp tune FILE --out DIR) to write it afresh"
    if not os.path.isfile(path):
        raise io.BrokenFileError(path, "does not exist (not the output folder of a finished jaxsusp tune run)", fix)
    saved = io.read_json(path, expect=dict, fix=fix)
    try:
        return _tuned_from_saved(saved)
    except ValueError as e:
        raise io.BrokenFileError(path, str(e), fix) from None


def _tuned_from_saved(saved: dict) -> tuple:
    """:func:`load_tuned` on the parsed file; ``ValueError`` naming the key that is wrong."""
    for key in ("start_configuration", "raw"):
        if key not in saved:
            raise ValueError(f"has no {key!r} (written by an earlier jaxsusp, or not by jaxsusp tune)")
        if not isinstance(saved[key], dict):
            raise ValueError(f"{key} is a JSON {type(saved[key]).__name__}, not an object")
    start = saved["start_configuration"]
    for key, kind in (("family", str), ("parameters", list), ("vehicle", dict), ("controller", dict)):
        if key not in start:
            raise ValueError(f"start_configuration.{key} is missing")
        if not isinstance(start[key], kind):
            raise ValueError(f"start_configuration.{key} is a JSON {type(start[key]).__name__}, not a "
                             f"{'string' if kind is str else 'list' if kind is list else 'object'}")
    family, names = start["family"], start["parameters"]
    if family not in FAMILIES and not is_import_path(family):
        raise ValueError(f"start_configuration.family = {family!r}; allowed: {', '.join(FAMILIES)}, or a user's "
                         f"import path 'package.module:factory'")
    vehicle = _from_plain(start["vehicle"], "start_configuration.vehicle")
    if not isinstance(vehicle, VehicleParams):
        raise ValueError(f"start_configuration.vehicle.class = {start['vehicle']['class']!r}; allowed: VehicleParams")
    controller = (_from_plain(start["controller"], "start_configuration.controller") if family in FAMILIES
                  else _user_start(start, family, vehicle))
    allowed = tunable_names(family, controller)
    bad = [n for n in names if not isinstance(n, str) or n not in allowed]
    if bad or not names:
        raise ValueError(f"start_configuration.parameters = {names!r:.80}; allowed: one or more of "
                         f"{', '.join(allowed)}")
    problem = TuningProblem(family=family, names=tuple(names), base_vehicle=vehicle, base_controller=controller,
                            weights=LossWeights())
    raw = {}
    for n in problem.names:
        if n not in saved["raw"]:
            raise ValueError(f"raw.{n} is missing (the optimiser's variable of the tuned parameter {n})")
        raw[n] = _json_array(saved["raw"][n], f"raw.{n}")
        shape = jnp.shape(parameter_value((vehicle, controller), n))
        if raw[n].shape != shape:
            raise ValueError(f"raw.{n} has shape {list(raw[n].shape)}, where {n} has shape {list(shape)}")
    try:
        vehicle, controller = apply(problem, raw)
        return vehicle.validate(), controller.validate()
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"its tuned values are refused: {e}") from None


def _user_start(start: dict, kind: str, vehicle: VehicleParams):
    """A user's kind's start controller, rebuilt by :func:`jaxsusp.controllers.make` from the saved
    options and folder; ``ValueError`` naming the key that is wrong."""
    options, base_dir = start.get("options"), start.get("base_dir")
    if not isinstance(options, dict):
        raise ValueError(f"start_configuration.options is {'missing' if options is None else 'not an object'}: the "
                         f"keyword arguments of {kind!r}, which a user's controller is rebuilt from")
    if base_dir is not None and not isinstance(base_dir, str):
        raise ValueError(f"start_configuration.base_dir = {base_dir!r:.60} is not a folder's path")
    try:
        return make(kind, vehicle, base_dir=base_dir, **options)
    except (TypeError, ValueError, ImportError) as e:
        raise ValueError(f"start_configuration.kind = {kind!r} cannot be rebuilt: {' '.join(str(e).split())}") from None
