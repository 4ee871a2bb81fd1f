"""Gradient-based tuning of controllers (and passive parameters) through whole rollouts.

A tuning problem is a controller family, a set of parameters to tune (selected by name), a loss
built from the metrics, and roads: every optimiser step draws fresh ISO 8608 realisations (generated
inside the rollout, at several speeds), and a fixed held-out set is evaluated every few steps.

The loss (dimensionless, 1 for the passive car with unit weights)::

    L = sum_a w_a * a_w,rms / a_w,rms(passive)          a = heave (Wk), pitch, roll (We)
        + w_travel * (travel_excess_rms / limit)^2 * 1e2
        + w_tyre   * (0.002 softplus((tyre_load_ratio - bound) / 0.002) / bound)^2 * 1e2
        + w_force  * (force_excess_rms / force_limit)^2 * 1e2
        + w_force_rate * (0.01 F softplus((force_rate_rms - F) / (0.01 F)) / F)^2 * 1e2,  F = force_rate_limit

with the smooth excess measures of :func:`jaxsusp.streaming.streaming_summary`.

Robust tuning: ``variants`` (a recipe's ``[variants]`` table) varies the plant - any
:class:`~jaxsusp.VehicleParams` leaf, a list of values each - while the controller keeps its design
for the nominal car. Every combination of the values (their product) drives an equal share of
each speed's roads, training and validation alike, and its comfort terms are normalised by the
passive car of the same variant, so the loss is the average over plants of each plant's own
comfort ratio plus the penalties. Parameters are
optimised in an unconstrained space: a positive parameter ``p = p0 softplus(r + c)`` (``r = 0``
at the start, ``softplus(c) = 1``), so every parameter moves on a relative scale and stays
positive; unconstrained ones (fuzzy centres) as ``p = p0 + s r``. The damper pair keeps
:meth:`VehicleParams.validate`'s ``c2 <= c1`` for every ``r``: ``c1 = c2 + (c1_0 - c2_0) softplus(r + c)``
(above c2, tuned or not), and ``c2`` alone below the fixed c1 as ``c1 sigmoid(r + logit(c2_0 / (c1 - c2_0)))``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import re
import sys
import time
import warnings
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from . import config, controllers, io, limits, road
from ._compile import jit
from ._progress import Progress
from ._tree import param, pytree_dataclass, static
from .config import Field, Spec
from .integrate import check_count, real_number, time_grid_problem
from .params import VehicleParams
from .simulate import simulate_metrics

__all__ = ["TuningProblem", "LossWeights", "make_problem", "start_controller", "check_start", "initial_raw", "apply",
           "loss_and_metrics", "Tuner", "tune", "TuningError", "NonFiniteError", "load_recipe", "problem_from_recipe",
           "run_recipe", "load_tuned", "gradient", "random_search", "forward_mode_can_win", "FAMILIES", "TUNABLE",
           "RisingLossWarning", "memory_estimate", "work_estimate", "check_problem_memory", "check_run_length",
           "check_recipe_length"]

_C0 = math.log(math.e - 1.0)          # softplus(_C0) = 1
#: the comfort axes of the loss and the ISO 2631 weighted metric each is measured by
COMFORT_METRICS = (("heave", "heave_acc_wk_rms"), ("pitch", "pitch_acc_we_rms"), ("roll", "roll_acc_we_rms"))
FAMILIES = ("passive", "skyhook", "lqr", "psmc")
#: parameters that may take any sign (tuned additively, on the scale of their span)
_UNCONSTRAINED = {"centres"}
#: tunable names per family (``vehicle.<field>`` tunes the passive car itself)
TUNABLE = {
    "passive": ("vehicle.c1", "vehicle.c2", "vehicle.c3", "vehicle.ks"),
    "skyhook": ("c_sky", "vehicle.c1"),
    "lqr": ("w_acc", "w_defl", "w_tyre", "w_force"),
    "psmc": ("k1", "k0", "T", "Q", "R", "eta", "eps", "rate", "centres", "widths", "ref_hz", "groundhook"),
}


class TuningError(ValueError):
    """A tuning run that cannot go on (the message names the step); a ``ValueError``, so the
    command line prints it as one line."""


class NonFiniteError(TuningError, FloatingPointError):
    """A non-finite loss or gradient (also a ``FloatingPointError``, as it was before)."""


class RisingLossWarning(UserWarning):
    """The validation loss rose for ``patience`` evaluations in a row, or tuning ended above its start."""


@pytree_dataclass
class LossWeights:
    """Weights of the loss terms and the limits they protect (see the module docstring).

    A pytree: the weights and the tyre-load bound are arguments of the compiled loss (problems that
    differ only in them share one compilation, as the points of a Pareto front do); the travel and
    force limits shape the streaming metrics and are static."""

    heave: float = param(1.0)
    pitch: float = param(1.0)
    roll: float = param(1.0)
    travel: float = param(1.0)
    tyre: float = param(1.0)
    force: float = param(1.0)
    # the order of the fields is that of the checkpoints' identity strings (dataclasses.astuple):
    # keep it, or the checkpoints and Pareto points written before no longer resume
    travel_limit: float = static(0.08, doc="suspension travel limit [m]")
    tyre_bound: float = param(1.0 / 3.0, doc="RMS dynamic tyre load / static load bound")
    force_limit: float = static(3000.0, doc="actuator force limit [N]")
    # appended (the identity order above): off by default, so the losses before it are unchanged
    force_rate: float = param(0.0)
    force_rate_limit: float = param(1e5, doc="bound on the RMS force rate force_rate_rms [N/s] (actuator bandwidth)")


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """Everything that defines a tuning run (static: part of the compiled programs)."""

    family: str
    names: tuple                      #: tuned parameter names
    base_vehicle: Any                 #: VehicleParams of the plant
    base_controller: Any              #: the starting controller
    weights: LossWeights
    road_class: Any = "C"
    speeds: tuple = (20.0,)
    duration: float = 10.0
    dt: float = 1e-3
    warmup: float = 2.0
    batch: int = 256                  #: roads per step (split across the speeds)
    n_val: int = 256                  #: held-out roads
    #: steps per checkpointed chunk of the scan. 200 measured best at 1024 roads x 10 s, dt = 1 ms
    #: (benchmarks/RESULTS.md): 0.27 GB more than the forward pass, where 100, 125, 250, 400 and 500
    #: all took 1.1 GB (XLA allocated ~0.8 GB beyond its own temp estimate); same time within noise
    checkpoint_every: int = 200
    truncate: bool = False
    fixed_roads: bool = False         #: every step on the same training roads (deterministic descent)
    seed: int = 0
    #: passive weighted RMS: {axis: {speed: value}}, and {axis: {speed: (value per variant)}} with variants
    reference: dict = dataclasses.field(default_factory=dict)
    #: plant variants (robust tuning): ((VehicleParams field, (value, ...)), ...); the plant runs
    #: every combination (:func:`variant_cells`), each on an equal share of each speed's roads
    variants: tuple = ()

    def __hash__(self):
        return hash((self.family, self.names, self.speeds, self.duration, self.dt, self.batch, self.seed,
                     self.variants))


def _get(problem_or_pair, name):
    vehicle, ctrl = problem_or_pair
    if name.startswith("vehicle."):
        return getattr(vehicle, name.split(".", 1)[1])
    return getattr(ctrl, name)


def initial_raw(problem: TuningProblem) -> dict:
    """The unconstrained starting point: zeros of each parameter's shape."""
    pair = (problem.base_vehicle, problem.base_controller)
    return {n: jnp.zeros(jnp.shape(_get(pair, n)), jnp.result_type(float)) for n in problem.names}


def _span(p0):
    return jnp.maximum(jnp.max(jnp.abs(p0)), 1e-12)


def _transformed(name: str, raw: dict, vehicle, ctrl):
    """The value of the tuned parameter ``name`` at the raw variables ``raw`` (module docstring)."""
    r = raw[name]
    p0 = jnp.asarray(_get((vehicle, ctrl), name))
    if name == "vehicle.c2" and "vehicle.c1" not in raw:       # below the fixed c1
        c1 = jnp.asarray(vehicle.c1)
        return c1 * jax.nn.sigmoid(r + jnp.log(p0 / (c1 - p0)))
    if name == "vehicle.c1":                                    # above c2, tuned or not
        c2_0 = jnp.asarray(vehicle.c2)
        c2 = _transformed("vehicle.c2", raw, vehicle, ctrl) if "vehicle.c2" in raw else c2_0
        return c2 + (p0 - c2_0) * jax.nn.softplus(r + _C0)
    if name.split(".", 1)[-1] in _UNCONSTRAINED:
        return p0 + _span(p0) * r
    return p0 * jax.nn.softplus(r + _C0)


def apply(problem: TuningProblem, raw: dict):
    """``(vehicle, controller)`` with the tuned parameters set from the unconstrained ``raw``."""
    vehicle, ctrl = problem.base_vehicle, problem.base_controller
    v_changes, c_changes = {}, {}
    for name in raw:
        base = name.split(".", 1)[-1]
        (v_changes if name.startswith("vehicle.") else c_changes)[base] = _transformed(name, raw, vehicle, ctrl)
    if v_changes:
        vehicle = vehicle.replace(**v_changes)
        if problem.family == "skyhook":          # the controller's model follows the plant's damper
            ctrl = ctrl.replace(model=ctrl.model.replace(**{k: v for k, v in v_changes.items()}))
    if c_changes:
        ctrl = ctrl.replace(**c_changes)
    return vehicle, ctrl


def checked_apply(problem: TuningProblem, raw: dict, step: int):
    """:func:`apply` on concrete ``raw``, validated: the tuned car (with the problem's ``dt``: the
    integration bounds move with ``ks``, ``c1``, ``c3``) and controller must be ones that
    :func:`~jaxsusp.simulate` accepts. Raises :class:`TuningError` naming ``step``."""
    vehicle, ctrl = apply(problem, raw)
    try:
        if any(n.startswith("vehicle.") for n in problem.names):
            vehicle.validate(problem.dt)
        ctrl.validate()
    except ValueError as e:
        raise TuningError(f"step {step}: the tuned parameters left their valid range: {e}; lower the "
                          f"learning rate or tune fewer parameters") from None
    return vehicle, ctrl


def road_speeds(speeds, n: int) -> np.ndarray:
    """The speed of each of ``n`` roads: ``speeds`` in blocks as even as possible (the first
    ``n mod len(speeds)`` speeds get one road more; equal blocks when ``n`` is a multiple)."""
    k = len(speeds)
    return np.repeat(np.asarray(speeds, float), [n // k + (i < n % k) for i in range(k)])


def variant_cells(problem: TuningProblem) -> list[dict]:
    """The plant variants' combinations in order, ``{field: value}`` each (the last field varies
    fastest); one empty combination where the problem has no variants."""
    fields = [k for k, _ in problem.variants]
    return [dict(zip(fields, values)) for values in itertools.product(*(v for _, v in problem.variants))]


def road_cells(problem: TuningProblem, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The speed and the plant variant (index into :func:`variant_cells`) of each of ``n`` roads:
    the (speed, variant) cells in blocks as even as possible, as :func:`road_speeds` (without
    variants the speeds are exactly ``road_speeds(problem.speeds, n)``)."""
    n_var = len(variant_cells(problem))
    cell = road_speeds(tuple(range(len(problem.speeds) * n_var)), n).astype(int)
    return np.asarray(problem.speeds, float)[cell // n_var], cell % n_var


def plant(problem: TuningProblem, vehicle, n: int):
    """The plant of each of ``n`` roads: ``vehicle`` with the variant fields of :func:`road_cells`
    as (n,) leaves (``vehicle`` itself without variants)."""
    if not problem.variants:
        return vehicle
    cells, (_, variant) = variant_cells(problem), road_cells(problem, n)
    dtype = jnp.result_type(vehicle.m)
    return vehicle.replace(**{k: jnp.asarray(np.array([cells[j][k] for j in variant]), dtype)
                              for k, _ in problem.variants})


def _roads(problem: TuningProblem, key, n: int, with_scale: bool = True):
    """``n`` fresh roads split over the problem's speeds and plant variants (:func:`road_cells`),
    generated in the rollout, and the passive reference of each road's speed and variant (the
    loss's normalisation)."""
    keys = jax.random.split(key, n)
    speeds, variant = road_cells(problem, n)
    car = plant(problem, problem.base_vehicle, n)
    wheelbase = np.asarray(car.a + car.b, float)
    stream = road.iso8608_stream(keys, problem.road_class, speeds, problem.duration, problem.dt,
                                 wheelbase=wheelbase if wheelbase.ndim else float(wheelbase))
    if not with_scale:
        return stream, (speeds, variant)
    ref = problem.reference
    pick = (lambda r, s, j: r[float(s)][j]) if problem.variants else (lambda r, s, j: r[float(s)])  # noqa: E731
    scale = {a: jnp.asarray([pick(ref[a], s, j) for s, j in zip(speeds, variant)]) for a in ("heave", "pitch", "roll")}
    return stream, scale


def evaluate(problem: TuningProblem, vehicle, ctrl, stream, engine: str = "auto"):
    """Streaming metrics of (vehicle, controller) on ``stream``'s roads (batch of cars), each road
    driven by its plant variant (:func:`plant`); ``engine`` as :func:`~jaxsusp.simulate_metrics`'s
    (values and reverse-mode derivatives on the native kernel where it can run them)."""
    car = plant(problem, vehicle, int(stream.speed.shape[0]))
    return simulate_metrics(car, ctrl, stream, problem.dt, warmup=problem.warmup, bands=(),
                            checkpoint_every=problem.checkpoint_every, truncate=problem.truncate,
                            travel_limit=problem.weights.travel_limit,
                            force_limit=problem.weights.force_limit, engine=engine)


def loss_from_metrics(problem: TuningProblem, m: dict, scale: dict) -> jax.Array:
    """The loss of the module docstring, averaged over the roads (``scale``: the passive
    reference per road, from :func:`_roads`)."""
    w = problem.weights
    comfort = (w.heave * m["heave_acc_wk_rms"] / scale["heave"] + w.pitch * m["pitch_acc_we_rms"] / scale["pitch"]
               + w.roll * m["roll_acc_we_rms"] / scale["roll"])
    travel = w.travel * 1e2 * (m["travel_excess_rms"] / w.travel_limit) ** 2
    # softplus with a 0.002 corner: the excess over the bound, smooth where it starts
    tyre_excess = 0.002 * jax.nn.softplus((m["tyre_load_ratio"] - w.tyre_bound) / 0.002)
    tyre = w.tyre * 1e2 * (tyre_excess / w.tyre_bound) ** 2
    force = w.force * 1e2 * (m["force_excess_rms"] / w.force_limit) ** 2
    # the force an actuator of finite bandwidth can follow: RMS rate over its bound, smooth (1 % corner)
    corner = 0.01 * w.force_rate_limit
    rate_excess = corner * jax.nn.softplus((m["force_rate_rms"] - w.force_rate_limit) / corner)
    rate = w.force_rate * 1e2 * (rate_excess / w.force_rate_limit) ** 2
    return jnp.mean(comfort + travel + tyre + force + rate)


def loss_and_metrics(problem: TuningProblem, raw: dict, stream, scale, engine: str = "auto"):
    vehicle, ctrl = apply(problem, raw)
    m = evaluate(problem, vehicle, ctrl, stream, engine)
    return loss_from_metrics(problem, m, scale), m


def gradient(problem: TuningProblem, raw: dict, stream, scale, mode: str = "reverse", engine: str = "auto"):
    """``(loss, grad)`` by reverse mode or forward mode (one tangent per tuned scalar, pushed through
    the rollout beside a single primal pass: no stored trajectory, cost ~ one pass plus one tangent
    pass per scalar). ``engine`` as :func:`~jaxsusp.simulate_metrics`'s: on the native kernel (the
    default where it runs) reverse mode is the kernel's own adjoint (checkpoints every
    ``native.ADJOINT_CHECKPOINT`` samples) and forward mode the XLA engine's JVP; with ``"xla"`` both
    are the XLA engine's (reverse mode through its checkpointed scan)."""
    f = lambda r: loss_and_metrics(problem, r, stream, scale, engine)[0]  # noqa: E731
    if mode == "reverse":
        return jax.value_and_grad(f)(raw)
    if mode == "forward":
        flat, unravel = jax.flatten_util.ravel_pytree(raw)
        g = lambda v: f(unravel(v))  # noqa: E731
        # vmap of jvp over the basis tangents, the primal unbatched: the loss is computed once, where
        # ``g(flat)`` beside ``jacfwd(g)`` computed it twice (passive, 1 scalar, float64: 3.2x -> 2.4x
        # the loss, RESULTS.md)
        value, jac = jax.vmap(lambda t: jax.jvp(g, (flat,), (t,)), out_axes=(None, 0))(
            jnp.eye(flat.size, dtype=flat.dtype))
        return value, unravel(jac)
    raise ValueError(f"mode = {mode!r}; allowed: 'reverse', 'forward' or 'auto'")


def start_controller(family: str, vehicle: VehicleParams | None = None, **overrides):
    """The starting controller of ``family`` for the plant ``vehicle``: the family's factory with
    ``overrides`` (its keyword arguments) on top of these defaults: ideal Skyhook with
    ``c_sky = 3000``, ``u_max = 3000`` and the plant as its model; ``lqr(vehicle)``;
    ``psmc(vehicle)``; the passive car (no overrides). A recipe's ``[controller]`` table is
    ``overrides``, so a table that sets ``c_sky`` alone keeps the ideal form and the force limit."""
    vehicle = VehicleParams.paper() if vehicle is None else vehicle
    if family == "passive":
        if overrides:
            raise ValueError(f"the passive family has no controller parameters (got {', '.join(sorted(overrides))}); "
                             f"allowed: none")
        return controllers.passive()
    if family == "skyhook":
        return controllers.skyhook(**{"c_sky": 3000.0, "ideal": True, "u_max": 3000.0, "model": vehicle, **overrides})
    if family == "lqr":
        return controllers.lqr(vehicle, **overrides)
    if family == "psmc":
        return controllers.psmc(vehicle, **overrides)
    raise ValueError(f"family = {family!r}; allowed: {', '.join(FAMILIES)}")


def _fmt(v) -> str:
    v = np.asarray(v, float)
    return f"{float(v.reshape(())):g}" if v.size == 1 else f"array(shape={v.shape}, min={v.min():g}, max={v.max():g})"


def check_start(names, vehicle, controller) -> None:
    """Raise ``ValueError`` naming the first of ``names`` whose start its transform (module
    docstring) cannot move from or keep valid: a multiplicative parameter must start > 0 (it
    keeps its sign and never leaves 0), ``vehicle.c1`` above ``c2``, and ``vehicle.c2`` tuned
    without ``c1`` strictly between 0 and ``c1``."""
    for n in names:
        p0 = np.asarray(_get((vehicle, controller), n), float)
        if not np.all(np.isfinite(p0)):
            raise ValueError(f"{n} = {_fmt(p0)} starts non-finite; allowed: a finite start")
        if n.split(".", 1)[-1] in _UNCONSTRAINED:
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
    """Raise ``ValueError`` naming the first out-of-range field of ``w``: weights finite >= 0,
    limits finite > 0, ``0 < tyre_bound < 1``."""
    for f in dataclasses.fields(w):
        check = _fraction if f.name == "tyre_bound" else config.positive if f.name.endswith("_limit") \
            else config.nonnegative
        for v in np.ravel(np.asarray(getattr(w, f.name), float)):      # Python floats or arrays
            problem = check(float(v))
            if problem:
                raise ValueError(f"LossWeights.{f.name} = {problem}")
    weights = [f.name for f in dataclasses.fields(w) if f.name != "tyre_bound" and not f.name.endswith("_limit")]
    if all(np.all(np.asarray(getattr(w, n), float) == 0) for n in weights):
        raise ValueError(f"LossWeights: every weight ({', '.join(weights)}) is 0, so the loss is identically 0; "
                         f"allowed: at least one weight > 0")


def _fraction(v) -> str | None:
    """None if ``v`` is a number in (0, 1), else the error (the tyre-load bound: a fraction of the
    static load, which the RMS dynamic load of a wheel that stays on the road cannot reach)."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 1
    return None if ok else f"{v!r} is out of range; allowed: 0 < bound < 1 (RMS dynamic tyre load / static load)"


def _check_problem(p: TuningProblem) -> None:
    """Raise ``ValueError`` for a problem that cannot be tuned (before anything is compiled)."""
    kind = getattr(p.base_controller, "name", None)
    if not isinstance(kind, str) or kind.split("-")[0] != p.family:
        raise TypeError(f"controller = {type(p.base_controller).__name__} does not belong to family {p.family!r}; "
                        f"allowed: a {p.family} controller (start_controller({p.family!r}, ...)) or None")
    check_count("seed", p.seed, 0)
    if not p.names:
        raise ValueError(f"names is empty; allowed: one or more of {', '.join(TUNABLE[p.family])}")
    for i, n in enumerate(p.names):
        if n not in TUNABLE[p.family]:
            raise ValueError(f"cannot tune {n!r} for {p.family}; allowed: {', '.join(TUNABLE[p.family])}")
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
    """Roads times integration steps a :func:`tune` run simulates: every step's training batch,
    the validations (every ``eval_every`` steps, the last, before and after) and the passive
    reference on the validation roads.

    Returns:
        The estimate [car-steps], compared with :data:`jaxsusp.limits.MAX_CAR_STEPS`.
    """
    validations = steps // max(int(eval_every), 1) + 4
    return float(n_steps) * (float(steps) * batch + float(validations) * n_val)


def _steps_per_road(p: TuningProblem) -> int:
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
    n, steps = int(getattr(p, what)), _steps_per_road(p)
    kind = kind or ("reverse" if what == "batch" else "loss")
    tangents = sum(int(np.size(_get((p.base_vehicle, p.base_controller), k))) for k in p.names)
    pass_ = {"reverse": "a reverse-mode gradient", "forward": f"a forward-mode gradient ({tangents} tangents)",
             "loss": "the loss"}[kind]
    limits.check_memory(memory_estimate(n, steps, _history(p), kind, tangents),
                        f"{pass_} on {n} roads x {steps} steps", name or what)


def check_run_length(steps: int, batch: int, n_val: int, n_steps: int, eval_every: int, *, name: str = "steps",
                     allow_long: bool = False) -> None:
    """Refuse a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (:func:`work_estimate`)
    unless ``allow_long``.

    Raises:
        jaxsusp.limits.LimitError: naming ``name``, the estimate and the override.
    """
    limits.check_work(work_estimate(steps, batch, n_val, n_steps, eval_every), name, allow_long=allow_long)


def make_problem(family: str, names=None, *, vehicle: VehicleParams | None = None, controller=None,
                 weights: LossWeights | None = None, **kw) -> TuningProblem:
    """A :class:`TuningProblem` (``names``: the tuned parameters, default the family's first;
    ``controller``: the start, default :func:`start_controller`); the passive car's weighted RMS
    at each speed (on the held-out roads) normalises the comfort terms. Everything is validated
    (``ValueError`` naming the parameter) before the reference is compiled."""
    if family not in FAMILIES:
        raise ValueError(f"family = {family!r}; allowed: {', '.join(FAMILIES)}")
    vehicle = VehicleParams.paper() if vehicle is None else vehicle
    controller = start_controller(family, vehicle) if controller is None else controller
    if isinstance(names, str):       # tuple("c_sky") would be its letters
        raise TypeError(f"names = {names!r} must be a sequence of parameter names, e.g. [{names!r}]")
    if not isinstance(kw.get("speeds", ()), (tuple, list)):
        raise TypeError(f"speeds = {kw['speeds']!r} must be a sequence of speeds [m/s], e.g. ({kw['speeds']!r},)")
    kw = {k: tuple(v) if k == "speeds" else v for k, v in kw.items()}
    names = TUNABLE[family][:1] if names is None else tuple(names)
    problem = TuningProblem(family=family, names=names, base_vehicle=vehicle, base_controller=controller,
                            weights=LossWeights() if weights is None else weights, **kw)
    _check_problem(problem)
    return dataclasses.replace(problem, reference=_passive_reference(problem))


def _passive_reference(problem: TuningProblem) -> dict:
    stream, (speeds, variant) = _roads(problem, _val_key(problem), problem.n_val, with_scale=False)
    m = evaluate(problem, problem.base_vehicle, controllers.passive(), stream)
    out, n_var = {}, len(variant_cells(problem))
    for a, k in COMFORT_METRICS:
        v = np.asarray(m[k])
        per_cell = {float(s): tuple(float(np.mean(v[(speeds == s) & (variant == j)])) for j in range(n_var))
                    for s in problem.speeds}
        out[a] = per_cell if problem.variants else {s: c[0] for s, c in per_cell.items()}
    return out


def _val_key(problem):
    return jax.random.fold_in(jax.random.PRNGKey(problem.seed), 2 ** 31 - 1)


def _train_key(problem, step):
    step = 0 if problem.fixed_roads else step
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(problem.seed), 1), step)


class _ProgramKey:
    """A tuning problem as a static ``jit`` argument. Two keys are equal when their problems build
    the same compiled programs: every field equal (arrays by value) except the values of the loss
    weights, which are arguments of the programs. Tuners, random searches and Pareto points on such
    problems then share one compilation instead of compiling their own."""

    def __init__(self, problem: TuningProblem):
        self.problem = problem
        fields = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem) if f.name != "weights"}
        fields["weights"] = jax.tree_util.tree_structure(problem.weights)    # the static limits
        leaves, self._treedef = jax.tree_util.tree_flatten(fields)
        self._leaves = tuple(np.asarray(x) if isinstance(x, (jax.Array, np.ndarray)) else x for x in leaves)
        # arrays hash by shape and dtype only (0.0 and -0.0 are equal, their bytes are not); their
        # values are compared in __eq__
        self._hash = hash((self._treedef,) + tuple(
            (x.shape, str(x.dtype)) if isinstance(x, np.ndarray) else x for x in self._leaves))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        if not isinstance(other, _ProgramKey) or other._treedef != self._treedef:
            return False
        for a, b in zip(self._leaves, other._leaves):
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                        and np.array_equal(a, b)):
                    return False
            elif type(a) is not type(b) or a != b:
                return False
        return True


@functools.partial(jit, static_argnames=("key",))
def _loss_program(weights, raw, stream, scale, *, key):
    """``loss_and_metrics`` of ``key``'s problem with ``weights`` (compiled per key)."""
    return loss_and_metrics(dataclasses.replace(key.problem, weights=weights), raw, stream, scale)


@functools.partial(jit, static_argnames=("key", "mode"))
def _gradient_program(weights, raw, stream, scale, *, key, mode):
    """``gradient`` of ``key``'s problem with ``weights`` in ``mode`` (compiled per key and mode)."""
    return gradient(dataclasses.replace(key.problem, weights=weights), raw, stream, scale, mode)


def forward_mode_can_win(n_scalars: int, t_loss: float, t_reverse: float) -> bool:
    """Whether a forward-mode gradient of ``n_scalars`` tuned scalars can beat a reverse-mode one
    that took ``t_reverse`` s, where the loss alone takes ``t_loss`` s: forward mode evaluates the
    loss and one tangent per scalar, each tangent at least one more pass of the rollout."""
    return (1 + n_scalars) * t_loss < t_reverse


def _check_tuner_arguments(problem, learning_rate, clip, mode, eval_every) -> None:
    """The optimiser settings of :class:`Tuner` and :func:`tune`, checked before anything compiles."""
    if not isinstance(problem, TuningProblem):
        raise TypeError(f"problem = {problem!r:.60} must be a TuningProblem; build one with "
                        f"tune.make_problem(family, names, ...)")
    if not callable(learning_rate):       # an optax schedule is a callable of the step
        lr = real_number(learning_rate)
        if lr is None or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"learning_rate = {learning_rate!r} must be a finite number > 0 (or an optax schedule)")
    c = real_number(clip)
    if c is None or not (math.isfinite(c) and c > 0):
        raise ValueError(f"clip = {clip!r} must be a finite number > 0 (the global norm the gradient is clipped to)")
    if mode not in ("auto", "reverse", "forward"):
        raise ValueError(f"mode = {mode!r}; allowed: 'auto', 'reverse' or 'forward'")
    check_count("eval_every", eval_every, 1)


class Tuner:
    """An optax optimisation of ``problem``, resumable from its checkpoint file."""

    def __init__(self, problem: TuningProblem, *, learning_rate: float = 0.05, clip: float = 1.0,
                 optimizer: optax.GradientTransformation | None = None, mode: str = "auto",
                 eval_every: int = 5):
        _check_tuner_arguments(problem, learning_rate, clip, mode, eval_every)
        if mode == "forward":
            check_problem_memory(problem, "batch", kind="forward")
        self.problem = problem
        self.opt = optimizer or optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
        #: the optimiser's settings in the checkpoint identity (a custom optimiser: only its state's structure)
        lr = float(learning_rate) if isinstance(learning_rate, (int, float, np.number)) else \
            f"schedule {getattr(learning_rate, '__name__', type(learning_rate).__name__)}"
        self.settings = (dict(optimizer="adam", learning_rate=lr, clip=float(clip), mode=mode)
                         if optimizer is None else dict(optimizer="custom", mode=mode))
        self.mode = mode
        self.eval_every = eval_every
        self.val_stream, self.val_scale = _roads(problem, _val_key(problem), problem.n_val)
        # compiled once per problem: every step reuses the programs (new roads are new values
        # only), and so do other tuners on an equal problem or one with other loss weights
        key, weights = _ProgramKey(problem), problem.weights
        self.value = functools.partial(_loss_program, weights, key=key)
        self.grads = {m: functools.partial(_gradient_program, weights, key=key, mode=m)
                      for m in ("reverse", "forward")}
        self.timings = None      #: seconds per gradient mode, as timed by choose_mode ('auto')
        self.skipped = None      #: why choose_mode did not try forward mode, if it did not

    def init(self):
        raw = initial_raw(self.problem)
        opt_state = self.opt.init(raw)
        settings = dict(self.settings)
        if settings["optimizer"] == "custom":
            settings["state"] = str(jax.tree_util.tree_structure(opt_state))
        identity = json.dumps(run_identity(self.problem, settings), sort_keys=True, default=str)
        return dict(step=0, raw=raw, opt_state=opt_state, history=[], identity=identity, mode=None)

    def validation(self, raw) -> tuple[float, dict]:
        loss, m = self.value(raw, self.val_stream, self.val_scale)
        return float(loss), {k: float(np.nanmean(np.asarray(v))) for k, v in m.items()}

    def validation_by_variant(self, raw) -> list[dict]:
        """Per plant variant (:func:`variant_cells`, in order): its fields, its loss and the means
        of its metrics on its share of the validation roads, and its ISO-weighted comfort as a ratio
        to its own passive car (``heave_ratio``, ``pitch_ratio``, ``roll_ratio``)."""
        _, m = self.value(raw, self.val_stream, self.val_scale)
        m = {k: np.asarray(v) for k, v in m.items()}
        scale = {a: np.asarray(v) for a, v in self.val_scale.items()}
        _, variant = road_cells(self.problem, self.problem.n_val)
        rows = []
        for j, cell in enumerate(variant_cells(self.problem)):
            sel = variant == j
            mj = {k: v[sel] for k, v in m.items()}
            row = dict(cell, loss=float(loss_from_metrics(self.problem, mj, {a: v[sel] for a, v in scale.items()})))
            for a, k in COMFORT_METRICS:
                row[f"{a}_ratio"] = float(np.mean(mj[k] / scale[a][sel]))
            row.update({k: float(np.nanmean(v)) for k, v in mj.items()})
            rows.append(row)
        return rows

    def choose_mode(self, raw, stream, scale) -> str:
        """'auto': time one reverse-mode gradient (after compiling) and, where it can win, one in
        forward mode; keep the faster.

        Forward mode carries one tangent per tuned scalar, and a tangent costs at least one more
        pass of the rollout (measured 1.2-3.5 passes each, ``benchmarks/RESULTS.md``): ``(1 + n)``
        loss evaluations is its floor. Where that floor is already slower than the reverse-mode
        gradient (PSMC with a dozen scalars: ~12 passes against ~5), forward mode is not compiled
        or run (``self.skipped`` says why); its gradient would cost 15-30 s per call at 256 roads. Nor is
        it where its tangents would not fit in memory (:func:`check_problem_memory`)."""
        if self.mode != "auto":
            return self.mode
        times = {}

        def timed(f, *args):
            jax.block_until_ready(f(*args))      # compile and warm up
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            return time.perf_counter() - t

        times["reverse"] = timed(self.grads["reverse"], raw, stream, scale)
        n = sum(int(np.size(v)) for v in raw.values())
        # the loss on the validation roads (compiled already), scaled down to the batch where that
        # is smaller (never up: a fixed cost per call would be scaled too, and the floor overstated)
        t_val = timed(self.value, raw, self.val_stream, self.val_scale)
        t_loss = t_val * min(1.0, self.problem.batch / self.problem.n_val)
        self.skipped = None
        try:                 # its tangents multiply the memory of a pass: where they cannot fit, it is not tried
            check_problem_memory(self.problem, "batch", kind="forward")
        except limits.LimitError as e:
            self.skipped = f"forward mode not tried: {e}"
        if self.skipped is None and forward_mode_can_win(n, t_loss, times["reverse"]):
            times["forward"] = timed(self.grads["forward"], raw, stream, scale)
        elif self.skipped is None:
            self.skipped = (f"forward mode not tried: {n} tangents cost at least {(1 + n) * t_loss:.3g} s "
                            f"(1 + {n} loss evaluations) against {times['reverse']:.3g} s in reverse mode")
        self.timings = times
        return min(times, key=times.get)

    def step(self, state, mode: str):
        p = self.problem
        stream, scale = _roads(p, _train_key(p, state["step"]), p.batch)
        loss, grads = self.grads[mode](state["raw"], stream, scale)
        loss = float(loss)
        bad = [n for n, g in grads.items() if not bool(jnp.all(jnp.isfinite(g)))]
        if not math.isfinite(loss) or bad:
            raise NonFiniteError(
                f"step {state['step'] + 1}: non-finite {'loss ' + repr(loss) if not math.isfinite(loss) else ''}"
                f"{' gradient of ' + ', '.join(bad) if bad else ''}; lower the learning rate, tune fewer "
                f"parameters, or shorten the horizon (truncate = true)")
        updates, opt_state = self.opt.update(grads, state["opt_state"], state["raw"])
        raw = optax.apply_updates(state["raw"], updates)
        return dict(state, step=state["step"] + 1, raw=raw, opt_state=opt_state), loss


def _digest(tree) -> str:
    """A digest of a pytree: its structure (static fields included) and every leaf's shape, dtype
    and bytes."""
    h = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


#: what each component of a checkpoint's identity is, for the message that refuses another run's
_IDENTITY_DOC = {"start": "start controller and vehicle (digest of their values: [controller], the car)",
                 "optimizer": "optimiser", "state": "optimiser state", "names": "tuned parameters", "n_val": "validation roads",
                 "weights": "loss weights and limits", "variants": "plant variants ([variants])"}


#: LossWeights' fields before the force-rate term; identities of weights with that term at its
#: defaults are written as before it existed, so those runs' checkpoints still resume
_WEIGHTS_V1 = 9


def weights_identity(w: LossWeights) -> tuple:
    """``dataclasses.astuple(w)``, without the appended fields where they hold their defaults (the
    identity of checkpoints and Pareto points: the field order is part of it, keep it)."""
    t, default = dataclasses.astuple(w), dataclasses.astuple(LossWeights())
    return t[:_WEIGHTS_V1] if t[_WEIGHTS_V1:] == default[_WEIGHTS_V1:] else t


def run_identity(problem: TuningProblem, settings: dict) -> dict:
    """Everything a tuning run's steps depend on (a checkpoint resumes only into an equal one):
    the problem (its start values as a digest) and the optimiser ``settings`` (learning rate,
    clipping, gradient mode: :attr:`Tuner.settings`). The loss weights
    as :func:`weights_identity` (in :class:`LossWeights`' field order, as before)."""
    p = problem
    num = lambda v: v if isinstance(v, str) else float(v)  # noqa: E731  (2 and 2.0 are one setting)
    return dict(family=p.family, names=list(p.names), road_class=num(p.road_class),
                speeds=[float(s) for s in p.speeds], duration=float(p.duration), dt=float(p.dt),
                batch=int(p.batch), n_val=int(p.n_val), seed=int(p.seed), weights=str(weights_identity(p.weights)),
                warmup=float(p.warmup), checkpoint_every=int(p.checkpoint_every), truncate=bool(p.truncate),
                fixed_roads=bool(p.fixed_roads), start=_digest((p.base_vehicle, p.base_controller)),
                # absent without variants: the checkpoints written before robust tuning still resume
                **({"variants": [[k, [float(v) for v in vals]] for k, vals in p.variants]} if p.variants else {}),
                **settings)


def identity_differences(found: str, wanted: str) -> list[str] | None:
    """What differs between two checkpoint identities, one line each (``None``: ``found`` is of
    the format before the identity recorded start values, warmup, chunking and optimiser)."""
    try:
        f = json.loads(found)
    except ValueError:
        return None
    if not isinstance(f, dict):
        return None
    w = json.loads(wanted)
    return [f"{_IDENTITY_DOC.get(k, k)}: {f.get(k, 'not recorded')} there, {w.get(k, 'not recorded')} here"
            for k in sorted(set(f) | set(w)) if f.get(k) != w.get(k)]


def save_checkpoint(path, state):
    """Write a tuning state as a checksummed plain ``.npz`` (no pickle), atomically.

    Args:
        path: the checkpoint file.
        state: the state of :meth:`Tuner.init` / :meth:`Tuner.step`: raw parameters, optimiser state,
            step, history, identity and the gradient mode chosen (``mode``: a dict with ``mode``,
            ``timings`` and ``note``, or None before it is chosen).
    """
    leaves = jax.tree_util.tree_leaves(state["opt_state"])
    arrays = {f"raw/{k}": np.asarray(v) for k, v in state["raw"].items()}
    arrays.update({f"opt/{i:04d}": np.asarray(v) for i, v in enumerate(leaves)})
    hist = state["history"]
    arrays["step"] = np.asarray(state["step"])
    arrays["identity"] = np.frombuffer(state.get("identity", "").encode(), dtype=np.uint8)
    arrays["history"] = np.asarray([[h["step"], h["train"], h.get("val", np.nan)] for h in hist], float).reshape(-1, 3)
    if state.get("mode"):
        arrays["mode"] = np.frombuffer(json.dumps(state["mode"], sort_keys=True).encode(), dtype=np.uint8)
    io.save_npz_atomic(path, arrays)


#: what to do with a checkpoint that cannot be resumed
_CHECKPOINT_FIX = "delete it to start this run again from step 0, or use a fresh --out directory"


def _text_array(z: dict, key: str, broken) -> str:
    """The UTF-8 text stored as the uint8 array ``z[key]``."""
    a = z[key]
    if a.dtype != np.uint8 or a.ndim != 1:
        raise broken(f"its {key!r} array is {a.dtype}{list(a.shape)}, not the uint8 text of a checkpoint")
    try:
        return bytes(a).decode()
    except UnicodeDecodeError:
        raise broken(f"its {key!r} array is not UTF-8 text") from None


def _check_mode_record(text: str, settings_mode, broken) -> dict:
    """The gradient-mode record of a checkpoint, checked against the run's ``mode`` setting."""
    try:
        rec = json.loads(text)
    except ValueError:
        rec = None
    if not (isinstance(rec, dict) and rec.get("mode") in ("reverse", "forward")
            and (rec.get("timings") is None or isinstance(rec.get("timings"), dict))):
        raise broken(f"its gradient-mode record {text[:80]!r} is not a mode, timings and note")
    if settings_mode in ("reverse", "forward") and rec["mode"] != settings_mode:
        raise broken(f"records gradient mode {rec['mode']} for a run whose mode is {settings_mode}")
    return dict(mode=rec["mode"], timings=rec.get("timings"), note=rec.get("note"))


def load_checkpoint(path, template):
    """The state saved by :func:`save_checkpoint`, checked and rebuilt on ``template``'s structure.

    Args:
        path: the checkpoint file.
        template: a fresh state of the run (:meth:`Tuner.init`): its identity, raw parameters and
            optimiser state say what the file must hold.

    Returns:
        The state: ``step``, ``raw``, ``opt_state``, ``history``, ``identity`` and ``mode`` (the
        gradient mode chosen, its timings and note; None where the file does not record one).

    Raises:
        jaxsusp.io.BrokenFileError: the file is empty, truncated, corrupt (fails its checksum) or
            foreign, lacks an array of this run's state, holds one of another shape, or its step
            disagrees with its history or its optimiser's step count; the message names the file
            and says to delete it.
        ValueError: the checkpoint of another tuning run (saying what differs).
    """
    path = os.fspath(path)
    z = io.load_npz(path, fix=_CHECKPOINT_FIX)

    def broken(problem: str) -> io.BrokenFileError:
        return io.BrokenFileError(path, problem, _CHECKPOINT_FIX)

    if "identity" not in z:
        raise broken("has no 'identity' array (not a jaxsusp tuning checkpoint)")
    found = _text_array(z, "identity", broken)
    wanted = template.get("identity", "")
    if found != wanted:
        fresh = f"use a fresh --out directory, or delete {path} to start this run over"
        diffs = identity_differences(found, wanted)
        if diffs is None:
            raise ValueError(f"{path} was written by an earlier jaxsusp, whose checkpoints do not record the start "
                             f"values, warmup, chunking and optimiser settings, so it cannot be checked against "
                             f"this run: {fresh}")
        raise ValueError(f"{path} is the checkpoint of another tuning run ({'; '.join(diffs)}); resuming it "
                         f"would mix the two runs: {fresh}")
    settings = json.loads(wanted) if wanted else {}
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(template["opt_state"])
    need = (["step", "history"] + [f"raw/{k}" for k in template["raw"]]
            + [f"opt/{i:04d}" for i in range(len(paths_leaves))])
    missing = [k for k in need if k not in z]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise broken(f"has no {missing[0]!r} array{more} (an incomplete checkpoint, or one of another optimiser)")
    extra = sorted(k for k in z if k.startswith(("opt/", "raw/")) and k not in need)
    if extra:
        raise broken(f"holds {extra[0]!r}, which this run's parameters and optimiser state do not have")
    step_a = z["step"]
    if step_a.shape != () or step_a.dtype.kind not in "iu" or int(step_a) < 0:
        raise broken(f"its step is {step_a.dtype}{list(step_a.shape)} = {step_a!r:.40}, not a count >= 0")
    step = int(step_a)
    expected = [(f"raw/{k}", np.shape(v), "f") for k, v in template["raw"].items()]
    expected += [(f"opt/{i:04d}", np.shape(leaf), np.asarray(leaf).dtype.kind)
                 for i, (_, leaf) in enumerate(paths_leaves)]
    for key, shape, kind in expected:
        a = z[key]
        if a.shape != shape or a.dtype.kind != kind:
            raise broken(f"its {key!r} array is {a.dtype}{list(a.shape)}, where this run's is of shape {list(shape)}")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise broken(f"its {key!r} array holds non-finite values")
    hist_a = z["history"]
    if hist_a.ndim != 2 or hist_a.shape[1] != 3 or hist_a.dtype.kind != "f":
        raise broken(f"its history is {hist_a.dtype}{list(hist_a.shape)}, not rows of (step, train, val)")
    if hist_a.shape[0] != step or not np.array_equal(hist_a[:, 0], np.arange(1, step + 1)):
        raise broken(f"its step ({step}) disagrees with its history ({hist_a.shape[0]} rows, steps "
                     f"{_fmt_steps(hist_a[:, 0])}): it was changed after it was written")
    if not np.all(np.isfinite(hist_a[:, 1])):
        raise broken("its history holds a non-finite training loss")
    if settings.get("optimizer") == "adam":        # optax's counters count the updates: one per step
        for i, (keypath, _) in enumerate(paths_leaves):
            if getattr(keypath[-1], "name", None) == "count" and int(z[f"opt/{i:04d}"]) != step:
                raise broken(f"its step ({step}) disagrees with its optimiser state, which has taken "
                             f"{int(z[f'opt/{i:04d}'])} steps: it was changed after it was written")
    mode = _check_mode_record(_text_array(z, "mode", broken), settings.get("mode"), broken) if "mode" in z else None
    raw = {k: jnp.asarray(z[f"raw/{k}"]) for k in template["raw"]}
    opt_leaves = [jnp.asarray(z[f"opt/{i:04d}"]) for i in range(len(paths_leaves))]
    hist = [dict(step=int(r[0]), train=float(r[1]), **({"val": float(r[2])} if np.isfinite(r[2]) else {}))
            for r in hist_a]
    return dict(step=step, raw=raw, opt_state=jax.tree_util.tree_unflatten(treedef, opt_leaves),
                history=hist, identity=found, mode=mode)


def _fmt_steps(steps: np.ndarray) -> str:
    """A short text of a history's step column (``1..6``, or the first values)."""
    if steps.size == 0:
        return "none"
    if np.array_equal(steps, np.arange(steps[0], steps[0] + steps.size)):
        return f"{steps[0]:g}..{steps[-1]:g}"
    return ", ".join(f"{v:g}" for v in steps[:4]) + (", ..." if steps.size > 4 else "")


def _streak(points: list) -> int:
    """How many evaluations in a row the validation loss has risen at the end of ``points``
    (``(step, loss)`` pairs, the start first)."""
    n = 0
    while n + 1 < len(points) and points[-1 - n][1] > points[-2 - n][1]:
        n += 1
    return n


def _rising_warnings(points: list, patience: int) -> list[str]:
    """One message per evaluation of ``points`` (``(step, loss)``, the start first) where the
    validation loss has just risen ``patience`` times in a row."""
    out, run = [], 0
    for i in range(1, len(points)):
        run = run + 1 if points[i][1] > points[i - 1][1] else 0
        if run == patience:
            seq = " -> ".join(f"{v:.4g}" for _, v in points[i - patience:i + 1])
            out.append(f"step {points[i][0]}: the validation loss rose {patience} evaluations in a row ({seq}); "
                       f"the learning rate may be too high")
    return out


def _say(bar: Progress, text: str) -> None:
    """A warning as a line of the progress output (below the bar on a terminal)."""
    if not bar.disable:
        bar.stream.write(("\n" if bar.tty else "") + f"warning: {text}\n")
        bar.stream.flush()


def tune(problem: TuningProblem, steps: int, out_dir: str | None = None, *, learning_rate: float = 0.05,
         mode: str = "auto", eval_every: int = 5, checkpoint_every_steps: int = 5, progress: bool = True,
         optimizer=None, patience: int = 3, on_rising: str = "warn", allow_long: bool = False) -> dict:
    """Run (or resume from ``out_dir/checkpoint.npz``) ``steps`` optimiser steps.

    A checkpoint resumes only into the run that wrote it (:func:`run_identity`: the problem, its
    start values, the learning rate, clipping and mode); another run's, or one already past
    ``steps``, is refused (``ValueError`` saying what differs), and a broken one
    (:class:`jaxsusp.io.BrokenFileError`: corrupt, truncated, or its step not that of its history)
    too. The gradient mode ``auto`` chose is recorded in the checkpoint and reused on resume. The
    tuned parameters are validated at every validation step and at the end (:class:`TuningError`
    naming the step). ``out_dir`` is locked for the run (:func:`jaxsusp.io.output_lock`).

    Args:
        problem: the tuning problem (:func:`make_problem`).
        steps: optimiser steps in all (a resumed run continues to it).
        out_dir: where the checkpoint is kept (None: no checkpoint).
        learning_rate: Adam's learning rate (or an optax schedule).
        mode: ``"auto"``, ``"reverse"`` or ``"forward"``.
        eval_every: steps between validations (the last step is always validated).
        checkpoint_every_steps: steps between checkpoints (the last, and a stop, always write one).
        progress: show a progress bar (and warnings as lines of it) on stderr.
        optimizer: an optax optimiser in place of Adam with clipping.
        patience: validations in a row (counting the start) whose loss rises before a
            :class:`RisingLossWarning`.
        on_rising: ``"warn"``, or ``"stop"``: end the run at that validation (``stopped`` says so).
        allow_long: accept a run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (:func:`work_estimate`).

    Returns:
        A dict with the tuned raw parameters, the tuned (vehicle, controller), the loss history
        (train every step, validation every ``eval_every``), the validation metrics before and after,
        the gradient ``mode`` with its ``timings`` and ``mode_note``, ``stopped`` (None, or
        ``{"step", "reason"}`` where ``on_rising = "stop"`` ended the run) and ``warnings`` (the
        messages of the run's :class:`RisingLossWarning`); with plant variants also ``before_by_variant``
        and ``after_by_variant`` (:meth:`Tuner.validation_by_variant`).

    Raises:
        jaxsusp.limits.LimitError: the run is longer than the limit (without ``allow_long``).
        jaxsusp.io.OutputLocked: another process is writing into ``out_dir``.
    """
    check_count("steps", steps, 0)
    _check_tuner_arguments(problem, learning_rate, 1.0, mode, eval_every)
    check_run_length(steps, problem.batch, problem.n_val, _steps_per_road(problem), eval_every, allow_long=allow_long)
    kw = dict(learning_rate=learning_rate, mode=mode, eval_every=eval_every,
              checkpoint_every_steps=checkpoint_every_steps, progress=progress, optimizer=optimizer,
              patience=patience, on_rising=on_rising)
    if not out_dir:
        return _tune(problem, steps, None, **kw)
    with io.output_lock(out_dir, "jaxsusp tune"):
        return _tune(problem, steps, out_dir, **kw)


def _tune(problem: TuningProblem, steps: int, out_dir, *, learning_rate, mode, eval_every, checkpoint_every_steps,
          progress, optimizer, patience, on_rising, stacklevel: int = 3) -> dict:
    """:func:`tune` once its size is checked and ``out_dir`` locked (``stacklevel``: the warnings'
    frame, the caller of the public function)."""
    check_count("checkpoint_every_steps", checkpoint_every_steps, 1)
    check_count("patience", patience, 1)
    if on_rising not in ("warn", "stop"):
        raise ValueError(f"on_rising = {on_rising!r}; allowed: 'warn' or 'stop'")
    tuner = Tuner(problem, learning_rate=learning_rate, mode=mode, eval_every=eval_every, optimizer=optimizer)
    state = tuner.init()
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    ckpt = os.path.join(out_dir, "checkpoint.npz") if out_dir else None
    if ckpt and os.path.exists(ckpt):
        state = load_checkpoint(ckpt, state)
        if state["step"] > steps:
            raise TuningError(f"{ckpt} is at step {state['step']}, past the {steps} steps asked for: a run cannot be "
                              f"shortened (the parameters of step {steps} are not kept); ask for at least "
                              f"{state['step']} steps to take its result, or use a fresh --out directory (or delete "
                              f"{ckpt}) for a {steps}-step run")
    before_loss, before = tuner.validation(initial_raw(problem))
    if state["mode"]:            # chosen when the run started: a resume keeps it without timing again
        chosen, tuner.timings, tuner.skipped = state["mode"]["mode"], state["mode"]["timings"], state["mode"]["note"]
    else:
        stream, scale = _roads(problem, _train_key(problem, state["step"]), problem.batch)
        chosen = tuner.choose_mode(state["raw"], stream, scale)
        state["mode"] = dict(mode=chosen, timings=tuner.timings, note=tuner.skipped)
    points = [(0, before_loss)] + [(h["step"], h["val"]) for h in state["history"] if "val" in h]

    def stop_reason():
        return (f"the validation loss rose {_streak(points)} evaluations in a row by step {points[-1][0]} "
                f"(on_rising = 'stop', patience = {patience})")

    stopped = None
    if on_rising == "stop" and _streak(points) >= patience and state["step"] < steps:
        stopped = dict(step=state["step"], reason=stop_reason())
    with Progress(steps, f"tune {problem.family}", unit="step", disable=not progress) as bar:
        bar.update(min(state["step"], steps))
        while state["step"] < steps and stopped is None:
            state, loss = tuner.step(state, chosen)
            entry = dict(step=state["step"], train=loss)
            if state["step"] % eval_every == 0 or state["step"] == steps:
                checked_apply(problem, state["raw"], state["step"])
                entry["val"], _ = tuner.validation(state["raw"])
                points.append((state["step"], entry["val"]))
                if _streak(points) == patience:
                    text = _rising_warnings(points, patience)[-1]
                    warnings.warn(text, RisingLossWarning, stacklevel=stacklevel)
                    _say(bar, text)
                if on_rising == "stop" and _streak(points) >= patience and state["step"] < steps:
                    stopped = dict(step=state["step"], reason=stop_reason())
            state["history"].append(entry)
            bar.update(1, train=loss, **({"val": entry["val"]} if "val" in entry else {}))
            if ckpt and (state["step"] % checkpoint_every_steps == 0 or state["step"] == steps or stopped):
                save_checkpoint(ckpt, state)
        if stopped:
            _say(bar, f"stopped at step {stopped['step']}: {stopped['reason']}")
    vehicle, ctrl = checked_apply(problem, state["raw"], state["step"])
    after_loss, after = tuner.validation(state["raw"])
    notes = _rising_warnings(points, patience)     # from the history: the same for a resumed run
    if after_loss > before_loss:
        text = (f"the validation loss after tuning ({after_loss:.4g}) is above the start's ({before_loss:.4g}): the "
                f"tuned parameters are worse than the start; lower the learning rate")
        warnings.warn(text, RisingLossWarning, stacklevel=stacklevel)
        if progress:
            print(f"warning: {text}", file=sys.stderr, flush=True)
        notes.append(text)
    by_variant = {}
    if problem.variants:
        by_variant = dict(before_by_variant=tuner.validation_by_variant(initial_raw(problem)),
                          after_by_variant=tuner.validation_by_variant(state["raw"]))
    return dict(raw=state["raw"], vehicle=vehicle, controller=ctrl, history=state["history"], mode=chosen,
                before=dict(loss=before_loss, **before), after=dict(loss=after_loss, **after),
                timings=tuner.timings, mode_note=tuner.skipped, stopped=stopped, warnings=notes, **by_variant)


def random_search(problem: TuningProblem, n_candidates: int, *, spread: float = 1.0, seed: int = 1) -> dict:
    """Gradient-free baseline: ``n_candidates`` points around the start (raw ~ N(0, spread^2)), each
    evaluated on a fresh training batch like one gradient step (same number of rollouts), the best
    kept by its training loss; returns its raw parameters, its validation loss and the running best
    *training* loss per candidate (``history``). Each candidate meets a different batch, as each
    gradient step does."""
    tuner = Tuner(problem)
    key = jax.random.PRNGKey(seed)
    best, best_loss, curve = initial_raw(problem), math.inf, []
    for i in range(n_candidates):
        cand = {n: spread * jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, i), j), jnp.shape(v))
                for j, (n, v) in enumerate(initial_raw(problem).items())} if i else initial_raw(problem)
        stream, scale = _roads(problem, _train_key(problem, i), problem.batch)
        loss = float(tuner.value(cand, stream, scale)[0])
        if loss < best_loss:
            best, best_loss = cand, loss
        curve.append(dict(step=i + 1, train=best_loss))
    val, _ = tuner.validation(best)
    return dict(raw=best, val=val, history=curve)


# ------------------------------------------------------------------------------- recipes (TOML)


def _names(v) -> str | None:
    """None for a non-empty list of distinct names, else the error."""
    if not v:
        return "an empty list; allowed: one or more parameter names"
    twice = [n for i, n in enumerate(v) if n in v[:i]]
    return f"{twice[0]!r} is listed twice; allowed: each parameter once" if twice else None


def _numbers(v) -> str | None:
    """None for a finite number or a (nested) list of them, else the error."""
    flat = [v]
    while any(isinstance(x, list) for x in flat):
        flat = [y for x in flat for y in (x if isinstance(x, list) else [x])]
    bad = [x for x in flat if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)]
    return f"{bad[0]!r} is not a finite number; allowed: a number or a list of numbers" if bad else None


_RECIPE = Spec({
    "name": Field((str,), "recipe name", default="tune"),
    "family": Field((str,), "controller family", required=True, check=config.one_of(*FAMILIES)),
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
                       check=(_fraction if k == "tyre_bound" else config.positive if k.endswith("_limit")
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
    "psmc": Spec({**{k: Field((float, list), f"PSMC {k}", check=_numbers) for k in _PSMC_LEAVES},
                  "reference": Field((str,), "reference of the sliding surface", check=config.one_of("lowpass", "zero")),
                  "robust": Field((str,), "robust term", check=config.one_of("sat", "sign")),
                  "stats_after": Field((float,), "start of the sigma statistics [s]", check=config.nonnegative),
                  "model_actuator_tau": Field((float,), "actuator lag the prediction assumes [s] (default: the "
                                              "[vehicle] table's; 0: the article's law)", check=config.nonnegative)}),
}
#: LQR's tuned fields and the factory keywords that set them
_LQR_KEYS = {"w_acc": ("heave", "pitch", "roll"), "w_defl": ("susp_defl",), "w_tyre": ("tyre_defl",),
             "w_force": ("force",)}


def _controller_key(family: str, field: str, table: dict, fallback: tuple) -> tuple:
    """The recipe key that sets the controller's ``field`` (``fallback`` where the table does not)."""
    for k in _LQR_KEYS.get(field, (field,)) if family == "lqr" else (field,):
        if k in table:
            return ("controller", k)
    return fallback


def load_recipe(path) -> dict:
    """Parse and validate a tuning recipe; errors name the key and the line."""
    doc = config.load(path)
    for key in doc.data:
        if key not in ("tune", "roads", "loss", "controller", "vehicle", "variants"):
            raise doc.error((key,), "unknown table; allowed: tune, roads, loss, controller, vehicle, variants")
    if "tune" not in doc.data:
        raise doc.error((), "missing table [tune]")
    t = _RECIPE.check(doc, doc.data["tune"], ("tune",))
    r = _ROADS.check(doc, doc.data.get("roads", {}), ("roads",))
    w = _LOSS.check(doc, doc.data.get("loss", {}), ("loss",))
    for n in t["parameters"]:
        if n not in TUNABLE[t["family"]]:
            raise doc.error(("tune", "parameters"), f"cannot tune {n!r} for {t['family']}; allowed: "
                                                    f"{', '.join(TUNABLE[t['family']])}")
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
    if t["family"] == "passive" and isinstance(ctrl, dict) and ctrl:
        raise doc.error(("controller", next(iter(ctrl))), "the passive family has no controller parameters; "
                                                           "allowed: no [controller] table")
    _CONTROLLER[t["family"]].check(doc, ctrl, ("controller",))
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
                path=str(path), doc=doc)


def controller_from_recipe(recipe: dict):
    """``(vehicle, controller)`` at the start of ``recipe`` (:func:`start_controller` with the
    ``[controller]`` table), validated; errors name the key and the line. Nothing is compiled."""
    doc, family, table = recipe["doc"], recipe["tune"]["family"], recipe["controller"]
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
        controller = start_controller(family, car, **table)
        controller.validate()
    except (TypeError, ValueError) as e:
        m = re.match(r"(\w+)\.(\w+)", str(e))            # "skyhook.u_max = ...": the field
        key = _controller_key(family, m.group(2), table, ("controller",)) if m else ("controller",)
        raise doc.error(key, str(e)) from None
    for n in recipe["tune"]["parameters"]:
        try:
            check_start((n,), car, controller)
        except ValueError as e:
            key = ("tune", "parameters") if n.startswith("vehicle.") else \
                _controller_key(family, n, table, ("tune", "parameters"))
            raise doc.error(key, str(e)) from None
    return car, controller


def problem_from_recipe(recipe: dict) -> tuple[TuningProblem, dict]:
    """The :class:`TuningProblem` of a loaded recipe and its ``[tune]`` table (every check with
    the key and line before the passive reference is compiled)."""
    problem = _checked_recipe_problem(recipe)
    return dataclasses.replace(problem, reference=_passive_reference(problem)), recipe["tune"]


def _checked_recipe_problem(recipe: dict) -> TuningProblem:
    """The recipe's :class:`TuningProblem` without its passive reference, checked (sizes first),
    errors with the key and line; nothing is compiled."""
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
        _check_problem(problem)
    except ValueError as e:
        text = str(e)
        if text.startswith("variants: the plant "):        # a variant's car: its key, else the table
            m = re.match(r"variants: the plant .*VehicleParams\.(\w+)", text)
            key = ("variants", m.group(1)) if m and m.group(1) in recipe["variants"] else ("variants",)
            raise recipe["doc"].error(key, text[len("variants: "):]) from None
        raise recipe["doc"].error(("tune",), text) from None
    return problem


#: Values below this share of a metric's scale are shown as 0: ``travel_excess_rms`` (and
#: ``force_excess_rms``) add 1e-30 inside their square root for a smooth gradient, so "none"
#: reads 1e-15.
ZERO_SHARE = 1e-12
BEFORE_AFTER_METRICS = ("loss", "heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "heave_acc_rms",
                        "pitch_acc_rms", "roll_acc_rms", "susp_defl_peak", "tyre_load_ratio", "force_rms",
                        "force_rate_rms", "travel_excess_rms")


def before_after_rows(before: dict, after: dict, *, travel_limit: float) -> list[dict]:
    """Rows ``metric, before, after, ratio`` of before_after.{csv,md}. ``travel_excess_rms`` below
    :data:`ZERO_SHARE` of ``travel_limit`` [m] is 0 (the smoothing floor, not an excess); the ratio
    is None where ``before`` is 0."""
    floor = {"travel_excess_rms": ZERO_SHARE * travel_limit}
    rows = []
    for k in BEFORE_AFTER_METRICS:
        if k not in after:
            continue
        b, a = (0.0 if abs(v) < floor.get(k, 0.0) else v for v in (float(before[k]), float(after[k])))
        rows.append(dict(metric=k, before=b, after=a, ratio=a / b if b else None))
    return rows


def before_after_markdown(rows: list[dict]) -> str:
    """before_after.md from :func:`before_after_rows` (a missing ratio shown as "-")."""
    shown = [dict(r, ratio="-" if r["ratio"] is None else r["ratio"]) for r in rows]
    return io.markdown_table(shown, ["metric", "before", "after", "ratio"])


#: the columns of ``variants.csv``: per plant variant, before and after tuning
_VARIANT_COLUMNS = ("loss", "heave_ratio", "pitch_ratio", "roll_ratio", "tyre_load_ratio", "susp_defl_peak",
                    "force_rms")


def variant_rows(before: list, after: list, fields: list) -> list[dict]:
    """One row per plant variant: its fields, then each of :data:`_VARIANT_COLUMNS` before and after
    tuning (``heave_ratio``: ISO-weighted RMS over that variant's passive car)."""
    rows = []
    for b, a in zip(before, after):
        row = {k: b[k] for k in fields}
        for c in _VARIANT_COLUMNS:
            row[f"{c}_before"], row[f"{c}_after"] = b[c], a[c]
        rows.append(row)
    return rows


def check_recipe_length(recipe: dict, *, allow_long: bool = False) -> None:
    """Refuse a recipe whose run would simulate more than :data:`jaxsusp.limits.MAX_CAR_STEPS`
    car-steps (:func:`work_estimate`) unless ``allow_long``; nothing is compiled.

    Raises:
        jaxsusp.config.ConfigError: naming ``tune.steps`` and its line, the estimate and the override.
    """
    t, r = recipe["tune"], recipe["roads"]
    try:
        check_run_length(t["steps"], r["batch"], r["validation"], int(round(r["duration"] / r["dt"])), t["eval_every"],
                         name="steps (or roads.batch, roads.duration)", allow_long=allow_long)
    except limits.LimitError as e:
        raise recipe["doc"].error(("tune", "steps"), str(e)) from None


def run_recipe(path, out_dir, *, progress: bool = True, allow_long: bool = False) -> dict:
    """``jaxsusp tune FILE --out DIR``: tune, then write params JSON, loss curves and the table.

    Args:
        path: the recipe (TOML, tuning/README.md).
        out_dir: the output folder, locked for the run (:func:`jaxsusp.io.output_lock`).
        progress: show progress (and warnings) on stderr.
        allow_long: accept a run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (``--allow-long``).

    Returns:
        :func:`tune`'s result, with ``tables``: the text of each markdown file written
        (``before_after.md``, and ``variants.md`` with plant variants), as this run wrote them.

    Raises:
        jaxsusp.config.ConfigError: the recipe is invalid or too large (key and line named).
        jaxsusp.io.OutputLocked: another process is writing into ``out_dir`` (its pid named).
        jaxsusp.io.BrokenFileError: the folder's checkpoint is corrupt or inconsistent.
    """
    recipe = load_recipe(path)
    problem = _checked_recipe_problem(recipe)      # the sizes the machine cannot hold, then the run's length
    check_recipe_length(recipe, allow_long=allow_long)
    with io.output_lock(out_dir, "jaxsusp tune"):
        return _run_recipe(recipe, dataclasses.replace(problem, reference=_passive_reference(problem)), out_dir,
                           progress)


def _run_recipe(recipe: dict, problem: TuningProblem, out_dir, progress: bool) -> dict:
    """:func:`run_recipe` with the recipe's problem built and ``out_dir`` locked."""
    from . import plots

    t = recipe["tune"]
    os.makedirs(out_dir, exist_ok=True)
    res = _tune(problem, t["steps"], out_dir, learning_rate=t["learning_rate"], mode=t["mode"],
                eval_every=t["eval_every"], checkpoint_every_steps=5, progress=progress, optimizer=None,
                patience=t["patience"], on_rising=t["on_rising"], stacklevel=4)
    tuned = {n: np.asarray(_get((res["vehicle"], res["controller"]), n)).tolist() for n in problem.names}
    start = {n: np.asarray(_get((problem.base_vehicle, problem.base_controller), n)).tolist() for n in problem.names}
    io.write_json_atomic(os.path.join(out_dir, "tuned_parameters.json"),
                         dict(recipe=recipe["tune"]["name"], family=problem.family, mode=res["mode"],
                              mode_timings=res["timings"], mode_note=res["mode_note"], start=start,
                              tuned=tuned, raw={n: np.asarray(v).tolist() for n, v in res["raw"].items()},
                              start_configuration=start_configuration(problem, recipe),
                              validation_before=res["before"], validation_after=res["after"],
                              steps_done=res["history"][-1]["step"] if res["history"] else 0,
                              stopped_early=res["stopped"], warnings=res["warnings"],
                              versions=io.versions()))
    rows = before_after_rows(res["before"], res["after"], travel_limit=problem.weights.travel_limit)
    io.write_csv_atomic(os.path.join(out_dir, "before_after.csv"), rows)
    res["tables"] = {"before_after.md": before_after_markdown(rows) + "\n"}
    if problem.variants:
        rows = variant_rows(res["before_by_variant"], res["after_by_variant"], [k for k, _ in problem.variants])
        io.write_csv_atomic(os.path.join(out_dir, "variants.csv"), rows)
        res["tables"]["variants.md"] = io.markdown_table(rows, list(rows[0]))
    for name, text in res["tables"].items():
        io.write_text_atomic(os.path.join(out_dir, name), text)
    hist = res["history"]
    fig = plots.loss_curves([h["step"] for h in hist], [h["train"] for h in hist],
                            [(h["step"], h["val"]) for h in hist if "val" in h],
                            title=f"{recipe['tune']['name']}: {problem.family}, tuning {', '.join(problem.names)}")
    io.save_figure_atomic(fig, os.path.join(out_dir, "loss_curves.png"))
    return res


# ------------------------------------------------------------------------- the tuned result, reloaded

_CLASSES = {c.__name__: c for c in (VehicleParams, controllers.Skyhook, controllers.LQR, controllers.PSMC,
                                    controllers.Passive)}


def _to_plain(x):
    """A vehicle or controller as JSON: ``{"class": name, field: value, ...}``, nested."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {"class": type(x).__name__, **{f.name: _to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if x is None or type(x) in (bool, str, int, float):
        return x
    return np.asarray(x).tolist()


def _from_plain(d: dict, where: str = ""):
    """Inverse of :func:`_to_plain` (leaves as arrays of the default float dtype).

    Raises:
        ValueError: naming the key (``where``, dotted) that is missing or of the wrong type.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where or 'the value'} is a JSON {type(d).__name__}, not an object")
    cls = _CLASSES.get(d.get("class"))
    if cls is None:
        raise ValueError(f"{where}.class = {d.get('class')!r}; allowed: {', '.join(_CLASSES)}")
    kw = {}
    for f in dataclasses.fields(cls):
        key = f"{where}.{f.name}"
        if f.name not in d:
            raise ValueError(f"{key} is missing")
        v = d[f.name]
        if isinstance(v, dict):
            kw[f.name] = _from_plain(v, key)
        elif f.metadata.get("static", False) or v is None:
            kw[f.name] = v
        else:
            kw[f.name] = _json_array(v, key)
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


def _json_array(v, key: str):
    """A JSON number or (nested) list of numbers as an array of the default float dtype."""
    if _numbers(v) is not None:
        raise ValueError(f"{key} = {v!r:.60} is not a number or a list of numbers")
    try:
        return jnp.asarray(v, dtype=jnp.result_type(float))
    except (TypeError, ValueError):     # ragged lists
        raise ValueError(f"{key} = {v!r:.60} is not a rectangular list of numbers") from None


def start_configuration(problem: TuningProblem, recipe: dict | None = None) -> dict:
    """The start of a run as JSON (``tuned_parameters.json``): family, tuned names, every field of
    the start vehicle and controller, and the recipe's tables (``[controller]`` as written)."""
    out = dict(family=problem.family, parameters=list(problem.names), vehicle=_to_plain(problem.base_vehicle),
               controller=_to_plain(problem.base_controller))
    if recipe is not None:
        out.update(recipe_path=recipe["path"], tune=recipe["tune"], roads=recipe["roads"],
                   loss=dataclasses.asdict(recipe["loss"]), controller_table=recipe["controller"],
                   vehicle_table=recipe.get("vehicle", {}))
    return out


def load_tuned(out_dir) -> tuple:
    """The tuned ``(vehicle, controller)`` of a ``jaxsusp tune FILE --out DIR`` run, rebuilt from
    ``DIR/tuned_parameters.json`` (its start configuration and the raw variables, through
    :func:`apply`): the same values as the run's ``res["vehicle"], res["controller"]``, validated.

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
    if family not in FAMILIES:
        raise ValueError(f"start_configuration.family = {family!r}; allowed: {', '.join(FAMILIES)}")
    bad = [n for n in names if not isinstance(n, str) or n not in TUNABLE[family]]
    if bad or not names:
        raise ValueError(f"start_configuration.parameters = {names!r:.80}; allowed: one or more of "
                         f"{', '.join(TUNABLE[family])}")
    vehicle = _from_plain(start["vehicle"], "start_configuration.vehicle")
    controller = _from_plain(start["controller"], "start_configuration.controller")
    if not isinstance(vehicle, VehicleParams):
        raise ValueError(f"start_configuration.vehicle.class = {start['vehicle']['class']!r}; allowed: VehicleParams")
    problem = TuningProblem(family=family, names=tuple(names), base_vehicle=vehicle, base_controller=controller,
                            weights=LossWeights())
    raw = {}
    for n in problem.names:
        if n not in saved["raw"]:
            raise ValueError(f"raw.{n} is missing (the optimiser's variable of the tuned parameter {n})")
        raw[n] = _json_array(saved["raw"][n], f"raw.{n}")
        shape = jnp.shape(_get((vehicle, controller), n))
        if raw[n].shape != shape:
            raise ValueError(f"raw.{n} has shape {list(raw[n].shape)}, where {n} has shape {list(shape)}")
    try:
        vehicle, controller = apply(problem, raw)
        return vehicle.validate(), controller.validate()
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"its tuned values are refused: {e}") from None
