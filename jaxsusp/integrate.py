"""Fixed-step RK4 with a first-order-hold input, the step's bounds for a car (accuracy of its fastest
mode, stability at rest, the actuator's lag), and the run's time grid (steps, control periods,
warm-up) with the one set of checks every entry point makes; the scan lives in :mod:`jaxsusp.simulate`."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import numpy as np

from .model import linearize
from .params import VehicleParams, register_step_check

__all__ = ["rk4_step", "check_step", "control_steps", "control_dt_problem", "warmup_steps", "warmup_problem",
           "time_grid_problem", "is_traced", "static_error", "real_number", "check_count"]


def is_traced(value) -> bool:
    """Whether ``value`` or any leaf of it is a JAX tracer (inside jit, vmap, grad).

    Args:
      value: any value or pytree.

    Returns:
      True if a leaf is traced.
    """
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value))


def static_error(name: str, fn: str = "simulate", what: str = "a static Python number") -> ValueError:
    """The error for a traced value where the compiled program needs a static one (a step, a
    control period, a warm-up, a chunk length: they fix the time grid and the program's shape).

    Args:
      name: the parameter's name.
      fn: the public function named in the advice.
      what: what the parameter must be.

    Returns:
      The error, to raise.
    """
    return ValueError(
        f"{name} is traced (a JAX tracer), but it must be {what}: it fixes the time grid and the "
        f"shape of the compiled program. Under jax.jit mark it static, e.g. "
        f"jax.jit(js.{fn}, static_argnames=({name!r},)), or close over it "
        f"(jax.jit(lambda q: js.{fn}(car, controller, q, dt)))")


def real_number(value) -> float | None:
    """``value`` as a float if it is a concrete real scalar (a Python or NumPy number or a 0-d
    integer/float array; not a bool, not a string), else None.

    Args:
      value: any value.

    Returns:
      The float, or None.
    """
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None or is_traced(value):
        return None
    if not isinstance(value, (int, float, np.integer, np.floating)):
        if not hasattr(value, "dtype") or np.ndim(value) != 0 or np.dtype(value.dtype).kind not in "iuf":
            return None
    return float(value)


def check_count(name: str, value, low: int) -> None:
    """``ValueError`` unless ``value`` is an integer (not a bool) ``>= low``.

    Args:
      name: the parameter's name, for the message.
      value: the value to check.
      low: the smallest allowed value.

    Raises:
      ValueError: ``value`` not an integer ``>= low``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} = {value!r} must be an integer >= {low}")


def control_dt_problem(dt: float, control_dt) -> str | None:
    """Why ``control_dt`` [s] is not a period of a whole number (>= 1) of steps of ``dt`` [s] (the
    message starts with the value, so a caller prefixes the parameter's name), else None.

    Args:
      dt: the integration step [s].
      control_dt: the control period [s], or None (every step).

    Returns:
      The message, or None.
    """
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
    """Integration steps per control period; ``control_dt`` must be a whole multiple of ``dt``.

    Args:
      dt: the integration step [s].
      control_dt: the control period [s], or None (every step).

    Returns:
      The number of steps, >= 1.

    Raises:
      ValueError: ``control_dt`` traced or not a whole multiple (>= 1) of ``dt``.
    """
    if control_dt is None:
        return 1
    if is_traced(control_dt):
        raise static_error("control_dt")
    problem = control_dt_problem(dt, control_dt)
    if problem:
        raise ValueError(f"control_dt = {problem}")
    return int(round(float(control_dt) / dt))


def warmup_steps(warmup: float, dt: float) -> int:
    """The steps of ``dt`` [s] that a ``warmup`` [s] drops from the statistics.

    Args:
      warmup: the warm-up [s].
      dt: the step [s].

    Returns:
      The number of steps.
    """
    return int(round(warmup / dt))


def warmup_problem(warmup: float, dt: float, n_steps: int) -> str | None:
    """Why ``warmup`` [s] leaves no sample of a run of ``n_steps`` steps of ``dt`` to measure
    (the message starts with the value, so a caller prefixes the parameter's name), else None.

    Args:
      warmup: the warm-up [s].
      dt: the step [s].
      n_steps: the run's steps.

    Returns:
      The message, or None.
    """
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

    Args:
      duration: the run [s].
      dt: the step [s].
      warmup: the warm-up [s].
      control_dt: the control period [s], or None (every step).

    Returns:
      ``(parameter, message)``, or None where everything fits.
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


def check_step(params: VehicleParams, dt: float) -> None:
    """Raise ``ValueError`` if the fixed RK4 step ``dt`` [s] is too coarse for the car ``params``.

    Three bounds, over every batch element:

    * accuracy of the wheel-hop mode: ``dt * |lambda|_max <= 0.5`` over the eigenvalues of the
      linearised car (at least 12.5 steps per wheel-hop period; RK4's amplitude error is then below
      1e-3 per period);
    * stability at rest: the car linearised with the regularised damper's slope at v = 0 (see
      :class:`~jaxsusp.VehicleParams`) must lie inside RK4's stability region, or the gradient of any
      rollout that starts at rest explodes;
    * the actuator's lag: a nonzero ``actuator_tau`` must be at least ``dt``.

    :meth:`VehicleParams.validate` runs it when given ``dt`` (registered below).

    Args:
      params: the car, scalar or batched leaves; traced leaves are skipped.
      dt: the step [s], a static positive number.

    Raises:
      ValueError: ``dt`` traced, not a positive finite number, or outside one of the bounds.
    """
    _check_modes(dt, params)
    tau = None if params.actuator_tau is None or is_traced(params.actuator_tau) else np.asarray(params.actuator_tau)
    if tau is not None and np.any((tau > 0) & (tau < dt)):
        short = float(np.min(np.where(tau > 0, tau, np.inf)))
        # RK4 samples the force at the step's start, middle and end: a lag shorter than the
        # step is not resolved (at tau = dt/2 Simpson's rule already misses its impulse by 0.5 %)
        raise ValueError(f"VehicleParams.actuator_tau = {short:g} s is shorter than the time step "
                         f"dt = {dt:g} s, which cannot resolve it; allowed: 0 (an ideal "
                         f"actuator) or actuator_tau >= dt")


def _check_modes(dt: float, params: VehicleParams) -> None:
    """The first two bounds of :func:`check_step`:

    * accuracy of the wheel-hop mode: ``dt * |lambda|_max <= 0.5`` over the eigenvalues of the
      linearised car (at least 12.5 steps per wheel-hop period; RK4's amplitude error is then below
      1e-3 per period);
    * stability at rest: the car linearised with the regularised damper's slope at v = 0 (see
      :class:`~jaxsusp.VehicleParams`) must lie inside RK4's stability region, or the gradient of any
      rollout that starts at rest explodes.
    """
    if is_traced(dt):
        raise static_error("dt")
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt!r} must be a positive finite number of seconds")
    # the actuator's lag is integrated exactly (model.actuator_force): it sets no bound on dt
    vals = {f.name: _concrete(getattr(params, f.name)) for f in dataclasses.fields(params)
            if not f.metadata.get("static", False) and f.name != "actuator_tau"}
    if any(v is None for v in vals.values()):
        return
    flat = {k: np.ravel(v) for k, v in vals.items()}
    n = max(v.size for v in flat.values())
    # one check per distinct car (a batch of thousands usually holds a handful of variants)
    table = np.stack([np.resize(v.astype(np.float64), n) for v in flat.values()], axis=1)
    _, first = np.unique(table, axis=0, return_index=True)
    for i in sorted(first):
        row = tuple(float(v) for v in table[i])
        where = f" (batch element {i})" if n > 1 else ""
        fastest, z_unit, dt_stable = _step_limits(tuple(flat), row, params.damper_eps, params.tyre_liftoff)
        amp = lambda h: _rk4_amplification(h, z_unit)  # noqa: E731
        dt_accuracy = 0.5 / fastest
        if dt <= min(dt_accuracy, dt_stable):
            continue
        allowed = f"allowed: 0 < dt <= {min(dt_accuracy, dt_stable):.3g} s"
        if dt_stable < dt_accuracy:
            raise ValueError(
                f"dt = {dt:g} s is too coarse for the regularised damper at rest{where} (slope "
                f"c3/sqrt(damper_eps) = {dict(zip(flat, row))['c3'] / math.sqrt(params.damper_eps):.3g} N s/m): "
                f"RK4 would amplify perturbations {amp(dt):.3g}x per step and gradients would "
                f"explode; {allowed}, or raise damper_eps")
        raise ValueError(
            f"dt = {dt:g} s is too coarse for the wheel-hop mode{where}: the fastest linearised "
            f"mode has |lambda| = {fastest:.1f} rad/s ({fastest / (2 * np.pi):.1f} Hz); {allowed}")


def _rk4_amplification(h: float, z) -> float:
    """Largest |R(h z)| of RK4's amplification polynomial over the eigenvalues ``z`` [1/s] for the step
    ``h`` [s] (a step is stable where it is <= 1)."""
    hz = h * z
    return float(np.max(np.abs(1 + hz + hz ** 2 / 2 + hz ** 3 / 6 + hz ** 4 / 24)))


@jax.jit
def _state_matrices(params: VehicleParams):
    """``A`` of the car linearised at rest, with its damper's ``c1`` and with the regularised slope at
    v = 0 (one compiled program: built op by op, the two cost a compile per operation)."""
    return linearize(params)[0], linearize(params.at_rest_slope())[0]


@functools.lru_cache(maxsize=256)
def _step_limits(names: tuple, values: tuple, damper_eps: float, tyre_liftoff: bool):
    """``(|lambda|_max [rad/s], eigenvalues at rest [1/s], largest RK4-stable step at rest [s])`` of one
    car given by its field values. Memoised by value: every public entry point validates its car."""
    one = VehicleParams(**{k: np.float64(v) for k, v in zip(names, values)}, damper_eps=damper_eps,
                        tyre_liftoff=tyre_liftoff)
    # the compiled program runs on the concrete car even when called under a trace
    A, A_rest = (np.asarray(a, dtype=np.float64) for a in _state_matrices.lower(one).compile()(one))
    fastest = float(np.max(np.abs(np.linalg.eigvals(A))))
    z_unit = np.linalg.eigvals(A_rest)              # eigenvalues at rest, per second
    z_unit.setflags(write=False)                    # shared by the cache
    # largest RK4-stable step at rest, by bisection on the amplification factor
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _rk4_amplification(mid, z_unit) <= 1.0 else (lo, mid)
    return fastest, z_unit, lo


def _concrete(x):
    """Numpy value of a concrete leaf, or None for a tracer."""
    return None if isinstance(x, jax.core.Tracer) else np.asarray(x)


def _axpy(x, k, s):
    return jax.tree_util.tree_map(lambda xi, ki: xi + s * ki, x, k)


def rk4_step(f: Callable, x, q0, q1, dt: float, mid=None):
    """One classical RK4 step of ``dx/dt = f(x, q(t))`` with ``q`` linear between samples.

    The road is sampled at the step ends (``q0`` at t, ``q1`` at t + dt) and linearly interpolated
    inside: stages 2 and 3 see ``(q0 + q1)/2``. Holding ``q0`` over the step instead would get the
    road velocity wrong by half a step (docs/model.md#the-integration-scheme-and-the-road-inside-a-step).
    An input that is not linear over the step (a lagging actuator's force)
    passes its exact value at mid-step as ``mid`` (the whole input pytree at t + dt/2).

    Args:
      f: the derivative ``f(x, q) -> dx/dt``, on pytrees.
      x: the state at t (a pytree).
      q0: the input at t (a pytree).
      q1: the input at t + dt.
      dt: the step [s].
      mid: the input at t + dt/2 (default: ``(q0 + q1) / 2``).

    Returns:
      ``(x_next, k1)``: the state at t + dt, and ``k1 = f(x, q0)``, the derivative at the start of
      the step, which the rollout records as the accelerations at that sample for free.
    """
    qm = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), q0, q1) if mid is None else mid
    k1 = f(x, q0)
    k2 = f(_axpy(x, k1, 0.5 * dt), qm)
    k3 = f(_axpy(x, k2, 0.5 * dt), qm)
    k4 = f(_axpy(x, k3, dt), q1)
    x_next = jax.tree_util.tree_map(
        lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
    return x_next, k1


register_step_check(check_step)          # VehicleParams.validate(dt) runs it
