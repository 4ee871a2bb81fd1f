"""Fixed-step RK4 with a first-order-hold input, and the run's time grid (steps, control periods,
warm-up) with the one set of checks every entry point makes; the scan lives in :mod:`jaxsusp.simulate`."""

from __future__ import annotations

import math
from typing import Callable

import jax
import numpy as np

__all__ = ["rk4_step", "control_steps", "control_dt_problem", "warmup_steps", "warmup_problem",
           "time_grid_problem", "is_traced", "static_error", "real_number", "check_count"]


def is_traced(value) -> bool:
    """Whether ``value`` or any leaf of it is a JAX tracer (inside jit, vmap, grad)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value))


def static_error(name: str, fn: str = "simulate", what: str = "a static Python number") -> ValueError:
    """The error for a traced value where the compiled program needs a static one (a step, a
    control period, a warm-up, a chunk length: they fix the time grid and the program's shape)."""
    return ValueError(
        f"{name} is traced (a JAX tracer), but it must be {what}: it fixes the time grid and the "
        f"shape of the compiled program. Under jax.jit mark it static, e.g. "
        f"jax.jit(js.{fn}, static_argnames=({name!r},)), or close over it "
        f"(jax.jit(lambda q: js.{fn}(car, controller, q, dt)))")


def real_number(value) -> float | None:
    """``value`` as a float if it is a concrete real scalar (a Python or NumPy number or a 0-d
    integer/float array; not a bool, not a string), else None."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None or is_traced(value):
        return None
    if not isinstance(value, (int, float, np.integer, np.floating)):
        if not hasattr(value, "dtype") or np.ndim(value) != 0 or np.dtype(value.dtype).kind not in "iuf":
            return None
    return float(value)


def check_count(name: str, value, low: int) -> None:
    """``ValueError`` unless ``value`` is an integer (not a bool) ``>= low``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} = {value!r} must be an integer >= {low}")


def control_dt_problem(dt: float, control_dt) -> str | None:
    """Why ``control_dt`` [s] is not a period of a whole number (>= 1) of steps of ``dt`` [s] (the
    message starts with the value, so a caller prefixes the parameter's name), else None."""
    if control_dt is None:
        return None
    v = real_number(control_dt)
    if v is None or not (math.isfinite(v) and v > 0):
        return (f"{control_dt!r} must be a positive finite number of seconds, a whole multiple of "
                f"dt = {dt:g} s (or None: dt)")
    ratio = v / dt
    n = int(round(ratio))
    # 1e-6: a float32 period (np.float32(2e-3) / 1e-3 = 2.0000001) is still the whole multiple meant
    if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
        return f"{v:g} s must be a whole multiple (>= 1) of dt = {dt:g} s"
    return None


def control_steps(dt: float, control_dt: float | None) -> int:
    """Integration steps per control period; ``control_dt`` must be a whole multiple of ``dt``."""
    if control_dt is None:
        return 1
    if is_traced(control_dt):
        raise static_error("control_dt")
    problem = control_dt_problem(dt, control_dt)
    if problem:
        raise ValueError(f"control_dt = {problem}")
    return int(round(float(control_dt) / dt))


def warmup_steps(warmup: float, dt: float) -> int:
    """The steps of ``dt`` [s] that a ``warmup`` [s] drops from the statistics."""
    return int(round(warmup / dt))


def warmup_problem(warmup: float, dt: float, n_steps: int) -> str | None:
    """Why ``warmup`` [s] leaves no sample of a run of ``n_steps`` steps of ``dt`` to measure
    (the message starts with the value, so a caller prefixes the parameter's name), else None."""
    if is_traced(warmup):
        return "(traced) must be a static Python number of seconds >= 0, not a JAX tracer"
    v = real_number(warmup)
    if v is None or not math.isfinite(v):
        return f"{warmup!r} must be a finite number of seconds >= 0"
    warmup = v
    k0 = warmup_steps(warmup, dt)
    if warmup < 0:
        return f"{warmup:g} s must be >= 0"
    if k0 >= n_steps:
        return (f"{warmup:g} s leaves no sample after the warm-up: it is {k0} steps of dt = {dt:g} s, "
                f"and the run has {n_steps} ({n_steps * dt:g} s)")
    return None


def time_grid_problem(duration: float, dt: float, warmup: float = 0.0,
                      control_dt: float | None = None) -> tuple[str, str] | None:
    """``(parameter, message)`` if a run of ``duration`` [s] in steps of ``dt`` [s] with a
    ``warmup`` [s] and a control period ``control_dt`` [s] does not fit together, else None.

    The checks of every entry point (CLI options, sweep files, tuning recipes), made before
    anything is compiled: the duration is a whole number (>= 1) of steps, the control period a
    whole multiple of ``dt`` that divides the run, and the warm-up leaves samples to measure.
    ``parameter`` is ``"duration"``, ``"control_dt"`` or ``"warmup"``; the message starts with
    the offending value, so a caller prefixes the name in its own vocabulary (``--warmup``,
    ``sweep.warmup``).
    """
    n_steps = int(round(duration / dt))
    if n_steps < 1:
        return "duration", f"{duration:g} s is shorter than one step of dt = {dt:g} s"
    if abs(n_steps * dt - duration) > 1e-9 * duration:
        return "duration", (f"{duration:g} s is not a whole number of steps of dt = {dt:g} s "
                            f"(e.g. {n_steps * dt:g} s)")
    problem = control_dt_problem(dt, control_dt)
    if problem:
        return "control_dt", problem
    n_sub = control_steps(dt, control_dt)
    if n_steps % n_sub:
        return "control_dt", (f"{control_dt:g} s does not divide duration = {duration:g} s ({n_steps} steps "
                              f"of dt) into whole control periods of {n_sub} steps")
    problem = warmup_problem(warmup, dt, n_steps)
    return ("warmup", problem) if problem else None


def _axpy(x, k, s):
    return jax.tree_util.tree_map(lambda xi, ki: xi + s * ki, x, k)


def rk4_step(f: Callable, x, q0, q1, dt: float, mid=None):
    """One classical RK4 step of ``dx/dt = f(x, q(t))`` with ``q`` linear between samples.

    The road is sampled at the step ends (``q0`` at t, ``q1`` at t + dt) and linearly interpolated
    inside: stages 2 and 3 see ``(q0 + q1)/2``. Holding ``q0`` over the step instead costs 3-5% in
    body acceleration on a bump at dt = 1 ms (the road velocity is then wrong by half a step);
    interpolating costs 0.02%. An input that is not linear over the step (a lagging actuator's force)
    passes its exact value at mid-step as ``mid`` (the whole input pytree at t + dt/2).

    Returns ``(x_next, k1)``; ``k1 = f(x, q0)`` is the derivative at the start of the step, which
    the rollout records as the accelerations at that sample for free.
    """
    qm = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), q0, q1) if mid is None else mid
    k1 = f(x, q0)
    k2 = f(_axpy(x, k1, 0.5 * dt), qm)
    k3 = f(_axpy(x, k2, 0.5 * dt), qm)
    k4 = f(_axpy(x, k3, dt), q1)
    x_next = jax.tree_util.tree_map(
        lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
    return x_next, k1
