"""Checks of a tuning problem before anything is compiled: its start, weights, roads, plant variants and sizes."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .. import config, limits, road
from ..integrate import check_count, time_grid_problem
from ..params import VehicleParams
from .problem import FAMILIES, LossWeights, TuningProblem, is_kind, parameter_value, tunable_names, variant_cells
from .transforms import IDENTITY, UNCONSTRAINED

__all__ = ["check_start", "check_weights", "fraction", "finite_numbers", "check_problem", "memory_estimate",
           "work_estimate", "steps_per_road", "check_problem_memory", "check_run_length"]

def _fmt(v) -> str:
    v = np.asarray(v, float)
    return f"{float(v.reshape(())):g}" if v.size == 1 else f"array(shape={v.shape}, min={v.min():g}, max={v.max():g})"


def check_start(names, vehicle, controller) -> None:
    """Refuse a start that a tuned parameter's transform cannot move from or keep valid.

    A multiplicative parameter must start > 0 (it keeps its sign and never leaves 0),
    ``vehicle.c1`` above ``c2``, and ``vehicle.c2`` tuned without ``c1`` strictly between 0 and
    ``c1`` (:mod:`~jaxsusp.tuning.transforms`).

    Args:
        names: the tuned parameter names.
        vehicle: the start vehicle.
        controller: the start controller.

    Raises:
        ValueError: naming the first parameter whose start is refused.
    """
    for n in names:
        p0 = np.asarray(parameter_value((vehicle, controller), n), float)
        if not np.all(np.isfinite(p0)):
            raise ValueError(f"{n} = {_fmt(p0)} starts non-finite; allowed: a finite start")
        if n.rsplit(".", 1)[-1] in UNCONSTRAINED | IDENTITY:
            continue
        if n == "vehicle.c1":
            c2 = np.asarray(vehicle.c2, float)
            if np.any(p0 <= c2):
                raise ValueError(f"vehicle.c1 = {_fmt(p0)} starts at or below c2 = {_fmt(c2)}; allowed: a start "
                                 f"c1 > c2 (tuned as c2 + (c1 - c2) softplus(r), so that c1 >= c2 as VehicleParams "
                                 f"requires; from c1 = c2 it could never move)")
        elif n == "vehicle.c2" and "vehicle.c1" not in names:
            c1 = np.asarray(vehicle.c1, float)
            if np.any(p0 <= 0) or np.any(p0 >= c1):
                raise ValueError(f"vehicle.c2 = {_fmt(p0)} starts outside (0, c1 = {_fmt(c1)}); allowed: "
                                 f"0 < c2 < c1 (tuned below the fixed c1 as c1 sigmoid(r)); or tune vehicle.c1 too")
        elif np.any(p0 <= 0):
            raise ValueError(f"{n} starts at {_fmt(p0)}; allowed: a start > 0 (tuned on a relative scale, "
                             f"p0 softplus(r), it keeps its sign and could never leave 0)")


def check_weights(w: LossWeights) -> None:
    """Refuse loss weights out of range: weights finite >= 0, limits finite > 0, ``0 < tyre_bound < 1``.

    Args:
        w: the loss weights and limits.

    Raises:
        ValueError: naming the first field out of range, or every weight 0.
    """
    for f in dataclasses.fields(w):
        check = fraction if f.name == "tyre_bound" else config.positive if f.name.endswith("_limit") \
            else config.nonnegative
        for v in np.ravel(np.asarray(getattr(w, f.name), float)):      # Python floats or arrays
            problem = check(float(v))
            if problem:
                raise ValueError(f"LossWeights.{f.name} = {problem}")
    weights = [f.name for f in dataclasses.fields(w) if f.name != "tyre_bound" and not f.name.endswith("_limit")]
    if all(np.all(np.asarray(getattr(w, n), float) == 0) for n in weights):
        raise ValueError(f"LossWeights: every weight ({', '.join(weights)}) is 0, so the loss is identically 0; "
                         f"allowed: at least one weight > 0")


def fraction(v) -> str | None:
    """The error of a tyre-load bound that is not a number in (0, 1), or None.

    The bound is a fraction of the static load, which the RMS dynamic load of a wheel that stays on
    the road cannot reach.

    Args:
        v: the value.

    Returns:
        None for a number in (0, 1), else the error text.
    """
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 1
    return None if ok else f"{v!r} is out of range; allowed: 0 < bound < 1 (RMS dynamic tyre load / static load)"


def finite_numbers(v) -> str | None:
    """The error of a value that is not a finite number or a (nested) list of them, or None.

    Args:
        v: the value (as read from TOML or JSON).

    Returns:
        None for finite numbers, else the error text naming the first that is not.
    """
    flat = [v]
    while any(isinstance(x, list) for x in flat):
        flat = [y for x in flat for y in (x if isinstance(x, list) else [x])]
    bad = [x for x in flat if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)]
    return f"{bad[0]!r} is not a finite number; allowed: a number or a list of numbers" if bad else None


def check_problem(p: TuningProblem) -> None:
    """Refuse a problem that cannot be tuned, before anything is compiled.

    Args:
        p: the tuning problem.

    Raises:
        ValueError: a field out of range (named), or a kind that is neither a family nor an import path.
        TypeError: a controller of another family (a user's kind: not a ``Controller``).
        jaxsusp.limits.LimitError: a size beyond the machine's memory or the allowed ranges.
    """
    from ..controllers import Controller

    if not is_kind(p.family):
        raise ValueError(f"family = {p.family!r}; allowed: {', '.join(FAMILIES)}, or a user's import path "
                         f"'package.module:factory'")
    kind = getattr(p.base_controller, "name", None)
    if p.family not in FAMILIES:
        if not isinstance(p.base_controller, Controller):
            raise TypeError(f"controller = {type(p.base_controller).__name__} is not a jaxsusp.controllers.Controller; "
                            f"allowed: the controller of {p.family!r} (jaxsusp.controllers.make)")
    elif not isinstance(kind, str) or kind.split("-")[0] != p.family:
        raise TypeError(f"controller = {type(p.base_controller).__name__} does not belong to family {p.family!r}; "
                        f"allowed: a {p.family} controller (start_controller({p.family!r}, ...)) or None")
    check_count("seed", p.seed, 0)
    allowed = tunable_names(p.family, p.base_controller)
    if not p.names:
        raise ValueError(f"names is empty; allowed: one or more of {', '.join(allowed)}")
    for i, n in enumerate(p.names):
        if n not in allowed:
            raise ValueError(f"cannot tune {n!r} for {p.family}; allowed: {', '.join(allowed)}")
        if n in p.names[:i]:
            raise ValueError(f"{n!r} is named twice in names; allowed: each parameter once")
    if not p.speeds or not all(isinstance(s, (int, float, np.integer, np.floating)) and not isinstance(s, bool)
                               and math.isfinite(s) and s > 0 for s in p.speeds):
        raise ValueError(f"speeds = {p.speeds!r}; allowed: one or more finite speeds > 0 [m/s]")
    if len(set(map(float, p.speeds))) < len(p.speeds):
        raise ValueError(f"speeds = {p.speeds!r} names a speed twice; allowed: each speed once")
    limits.check_speed(p.speeds, "speeds")
    for what in ("batch", "n_val"):
        n = getattr(p, what)
        if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= len(p.speeds)):
            raise ValueError(f"{what} = {n!r} must be an integer >= {len(p.speeds)}, the number of speeds "
                             f"(every speed needs roads)")
    check_weights(p.weights)
    limits.check_dt(p.dt, "dt")
    p.base_vehicle.validate(p.dt)
    _check_variants(p)
    problem = time_grid_problem(p.duration, p.dt, p.warmup)
    if problem:
        raise ValueError(f"{problem[0]} = {problem[1]}")
    for what in ("batch", "n_val"):
        check_problem_memory(p, what)
    p.base_controller.validate()
    check_start(p.names, p.base_vehicle, p.base_controller)


def _check_variants(p: TuningProblem) -> None:
    """Raise ``ValueError`` for plant variants that cannot be tuned against (before compiling)."""
    if not p.variants:
        return
    leaves = [f.name for f in dataclasses.fields(VehicleParams) if not f.metadata.get("static")]
    for i, item in enumerate(p.variants):
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], tuple)):
            raise ValueError(f"variants[{i}] = {item!r}; allowed: a (field, (value, ...)) pair")
        k, values = item
        if k not in leaves:
            raise ValueError(f"variants: {k!r} is not a VehicleParams leaf; allowed: {', '.join(leaves)}")
        if any(k == q for q, _ in p.variants[:i]):
            raise ValueError(f"variants: {k!r} is given twice; allowed: each field once")
        if f"vehicle.{k}" in p.names:
            raise ValueError(f"variants: {k!r} is also tuned (vehicle.{k}); allowed: a field that is not tuned")
        if not values:
            raise ValueError(f"variants: {k} has no values; allowed: one or more")
        problem = config.repeated(list(values))
        if problem:
            raise ValueError(f"variants: {k}: {problem}")
    n_cells = len(p.speeds) * len(variant_cells(p))
    for what in ("batch", "n_val"):
        if getattr(p, what) < n_cells:
            raise ValueError(f"{what} = {getattr(p, what)} must be >= {n_cells}, the number of speeds x plant "
                             f"variants (every speed needs roads on every variant)")
    for cell in variant_cells(p):
        try:
            p.base_vehicle.replace(**{k: jnp.asarray(v) for k, v in cell.items()}).validate(p.dt)
        except ValueError as e:
            raise ValueError(f"variants: the plant {cell}: {e}") from None


#: bytes per number in the estimates (float64, the command line's precision: the larger case)
_FLOAT_BYTES = 8


#: numbers one car's rollout holds besides its road history (states, controller memory, streaming
#: sums, and the compiled program's per-car temporaries), an upper bound over the families
_CAR_FLOATS = 4096


#: numbers a reverse-mode gradient keeps per car and integration step (chunk checkpoints and the
#: residuals of one chunk), with a margin over every family
_GRADIENT_FLOATS_PER_STEP = 8


def memory_estimate(n_roads: int, n_steps: int, history: int, kind: str = "reverse", tangents: int = 0) -> float:
    """About the memory one compiled call of the tuning needs, so that sizes are refused before allocating.

    Args:
        n_roads: roads of the call (a training batch or the validation set).
        n_steps: integration steps per road.
        history: front-track samples each car keeps for its rear wheels (:func:`road.stream_history`).
        kind: ``"reverse"`` (a reverse-mode gradient: its checkpoints grow with ``n_steps``),
            ``"forward"`` (a forward-mode gradient: one tangent per tuned scalar) or ``"loss"``
            (the loss alone, as the validation).
        tangents: tuned scalars, the tangents of forward mode.

    Returns:
        The estimate [bytes].
    """
    car = _CAR_FLOATS + 2 * history         # two tracks of history
    per_road = {"reverse": car + _GRADIENT_FLOATS_PER_STEP * n_steps, "forward": (1 + tangents) * car,
                "loss": car}[kind]
    return float(_FLOAT_BYTES) * n_roads * per_road


def work_estimate(steps: int, batch: int, n_val: int, n_steps: int, eval_every: int) -> float:
    """Roads times integration steps a tuning run simulates.

    Every step's training batch, the validations (every ``eval_every`` steps, the last, before and
    after) and the passive reference on the validation roads.

    Args:
        steps: optimiser steps.
        batch: roads per step.
        n_val: validation roads.
        n_steps: integration steps per road.
        eval_every: steps between validations.

    Returns:
        The estimate [car-steps], compared with :data:`jaxsusp.limits.MAX_CAR_STEPS`.
    """
    validations = steps // max(int(eval_every), 1) + 4
    return float(n_steps) * (float(steps) * batch + float(validations) * n_val)


def steps_per_road(p: TuningProblem) -> int:
    """The integration steps of each of the problem's roads.

    Args:
        p: the tuning problem.

    Returns:
        ``duration / dt``, rounded.
    """
    return int(round(p.duration / p.dt))


def _history(p: TuningProblem) -> int:
    """The front-track history of the problem's slowest car with its longest wheelbase (variants included)."""
    v = p.base_vehicle
    longest = lambda c, k: float(np.max(np.asarray(c.get(k, getattr(v, k)), float)))  # noqa: E731
    wheelbase = max(longest(c, "a") + longest(c, "b") for c in variant_cells(p))
    return int(road.stream_history(np.asarray(min(map(float, p.speeds))), np.asarray(wheelbase), p.dt))


def check_problem_memory(p: TuningProblem, what: str, name: str | None = None, kind: str | None = None) -> None:
    """Refuse a training batch (``what = "batch"``) or validation set (``"n_val"``) whose compiled
    calls would not fit the machine's memory (:func:`memory_estimate`), before anything is allocated.

    Args:
        p: the problem (its speeds, duration and ``dt`` already checked).
        what: ``"batch"`` or ``"n_val"``.
        name: the parameter named in the message (default ``what``).
        kind: :func:`memory_estimate`'s kind (default: a reverse-mode gradient for the batch, the loss
            for the validation set).

    Raises:
        jaxsusp.limits.LimitError: naming ``name`` and the estimate.
    """
    n, steps = int(getattr(p, what)), steps_per_road(p)
    kind = kind or ("reverse" if what == "batch" else "loss")
    tangents = sum(int(np.size(parameter_value((p.base_vehicle, p.base_controller), k))) for k in p.names)
    pass_ = {"reverse": "a reverse-mode gradient", "forward": f"a forward-mode gradient ({tangents} tangents)",
             "loss": "the loss"}[kind]
    limits.check_memory(memory_estimate(n, steps, _history(p), kind, tangents),
                        f"{pass_} on {n} roads x {steps} steps", name or what)


def check_run_length(steps: int, batch: int, n_val: int, n_steps: int, eval_every: int, *, name: str = "steps",
                     allow_long: bool = False) -> None:
    """Refuse a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps unless ``allow_long``.

    Args:
        steps: optimiser steps.
        batch: roads per step.
        n_val: validation roads.
        n_steps: integration steps per road.
        eval_every: steps between validations.
        name: the parameter named in the message.
        allow_long: accept a longer run.

    Raises:
        jaxsusp.limits.LimitError: naming ``name``, the estimate (:func:`work_estimate`) and the override.
    """
    limits.check_work(work_estimate(steps, batch, n_val, n_steps, eval_every), name, allow_long=allow_long)
