"""The unconstrained variables the optimiser moves, and the tuned parameters they map to.

A positive parameter is ``p = p0 softplus(r + c)`` (``r = 0`` at the start, ``softplus(c) = 1``),
so every parameter moves on a relative scale and stays positive; unconstrained ones (fuzzy centres)
are ``p = p0 + s r`` with ``s`` the largest magnitude of ``p0``; a network's weights are tuned as they
are, ``p = p0 + r`` (Adam's steps in the weights' own units). The damper pair keeps
:meth:`VehicleParams.validate`'s ``c2 <= c1`` for every ``r``: ``c1 = c2 + (c1_0 - c2_0) softplus(r + c)``
(above c2, tuned or not), and ``c2`` alone below the fixed c1 as ``c1 sigmoid(r + logit(c2_0 / (c1 - c2_0)))``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from .problem import TuningError, TuningProblem, parameter_value

__all__ = ["C0", "UNCONSTRAINED", "IDENTITY", "initial_raw", "apply", "checked_apply"]

#: the offset ``c`` with ``softplus(c) = 1``: a raw variable of 0 is the start
C0 = math.log(math.e - 1.0)
#: parameters that may take any sign (tuned additively, on the scale of their span)
UNCONSTRAINED = {"centres"}
#: parameters tuned as they are, ``p = p0 + r``: a network's weights (any sign, their own scale)
IDENTITY = {"weights"}


def initial_raw(problem: TuningProblem) -> dict:
    """The unconstrained starting point of the optimiser.

    Args:
        problem: the tuning problem.

    Returns:
        ``{name: zeros}``, one array of each tuned parameter's shape (a raw variable of 0 is the start).
    """
    pair = (problem.base_vehicle, problem.base_controller)
    return {n: jnp.zeros(jnp.shape(parameter_value(pair, n)), jnp.result_type(float)) for n in problem.names}


def _span(p0):
    return jnp.maximum(jnp.max(jnp.abs(p0)), 1e-12)


def _transformed(name: str, raw: dict, vehicle, ctrl):
    """The value of the tuned parameter ``name`` at the raw variables ``raw`` (this module's docstring)."""
    r = raw[name]
    p0 = jnp.asarray(parameter_value((vehicle, ctrl), name))
    if name == "vehicle.c2" and "vehicle.c1" not in raw:       # below the fixed c1
        c1 = jnp.asarray(vehicle.c1)
        return c1 * jax.nn.sigmoid(r + jnp.log(p0 / (c1 - p0)))
    if name == "vehicle.c1":                                    # above c2, tuned or not
        c2_0 = jnp.asarray(vehicle.c2)
        c2 = _transformed("vehicle.c2", raw, vehicle, ctrl) if "vehicle.c2" in raw else c2_0
        return c2 + (p0 - c2_0) * jax.nn.softplus(r + C0)
    if name.rsplit(".", 1)[-1] in IDENTITY:
        return p0 + r
    if name.rsplit(".", 1)[-1] in UNCONSTRAINED:
        return p0 + _span(p0) * r
    return p0 * jax.nn.softplus(r + C0)


def apply(problem: TuningProblem, raw: dict):
    """The vehicle and controller at the raw variables ``raw`` (this module's transforms).

    Args:
        problem: the tuning problem (its start vehicle and controller).
        raw: ``{name: array}``, the unconstrained variables of the tuned parameters, each of its parameter's shape.

    Returns:
        ``(vehicle, controller)`` with the tuned parameters set; a Skyhook controller's model follows the
        plant's tuned damper (a user's controller keeps its own: tune ``model.<field>`` to move it).
    """
    vehicle, ctrl = problem.base_vehicle, problem.base_controller
    v_changes, c_changes = {}, {}
    for name in raw:
        if name.startswith("vehicle."):
            v_changes[name.split(".", 1)[1]] = _transformed(name, raw, vehicle, ctrl)
        else:
            c_changes[name] = _transformed(name, raw, vehicle, ctrl)
    if v_changes:
        vehicle = vehicle.replace(**v_changes)
        if problem.family == "skyhook":          # the controller's model follows the plant's damper
            ctrl = ctrl.replace(model=ctrl.model.replace(**{k: v for k, v in v_changes.items()}))
    for name, value in c_changes.items():        # a dotted path: the nested field replaced
        ctrl = _replaced(ctrl, name.split("."), value)
    return vehicle, ctrl


def _replaced(obj, path: list, value):
    """``obj`` with the field at ``path`` (a list of names) replaced by ``value``."""
    inner = value if len(path) == 1 else _replaced(getattr(obj, path[0]), path[1:], value)
    return dataclasses.replace(obj, **{path[0]: inner})


def checked_apply(problem: TuningProblem, raw: dict, step: int):
    """:func:`apply` on concrete ``raw``, the tuned car and controller validated.

    The car is validated with the problem's ``dt``, since the integration bounds move with ``ks``,
    ``c1`` and ``c3``: the pair must be one that :func:`~jaxsusp.simulate` accepts.

    Args:
        problem: the tuning problem.
        raw: the unconstrained variables (concrete arrays).
        step: the optimiser step, named in the error.

    Returns:
        ``(vehicle, controller)``, validated.

    Raises:
        TuningError: the tuned parameters left their valid range (the step named).
    """
    vehicle, ctrl = apply(problem, raw)
    try:
        if any(n.startswith("vehicle.") for n in problem.names):
            vehicle.validate(problem.dt)
        ctrl.validate()
    except ValueError as e:
        raise TuningError(f"step {step}: the tuned parameters ({', '.join(problem.names)}) left their valid "
                          f"range: {e}; lower the "
                          f"learning rate or tune fewer parameters") from None
    return vehicle, ctrl
