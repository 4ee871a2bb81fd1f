"""The controller-in-the-loop rollout: one engine for every job.

:func:`simulate` integrates the nonlinear car (:func:`jaxsusp.model.state_derivative`) with fixed-step
RK4 inside ``lax.scan``, the road linearly interpolated between its samples, and a controller that
runs every ``control_dt`` with its force held in between (zero-order hold).

Batching: ``q`` may carry leading batch axes, and so may any leaf of the vehicle or controller
parameters (axes in front of the leaf's own axes). The batch is run in the batch-last layout
(``state (14, B)``), the fast way on every backend. ``jax.vmap(simulate, in_axes=...)`` works too,
for anything the leading-axes convention cannot express, but runs the slower batch-first layout.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._tree import batch_shape_of, dtype_problem, event_ndims, from_batch_last, pytree_dataclass, \
    static, to_batch_last, tree_cast
from .controllers.base import Controller, Observation
from . import limits, native
from .integrate import control_steps, is_traced, real_number, rk4_step, static_error, warmup_problem, \
    warmup_steps
from .metrics import DIVERGENCE_DEFLECTION, within_bounds
from .model import CarState, actuator_force, car_matrices, state_derivative, suspension_deflection
from .params import VehicleParams
from .road import ISO8608Stream
from .streaming import bands_problem, streaming_summary

__all__ = ["Trajectory", "simulate", "simulate_metrics", "rollout", "Sample", "control_steps", "batch_sharded",
           "simulate_nbytes"]


@pytree_dataclass
class Trajectory:
    """Time histories of a rollout; batch axes lead, then time, then the physical axis.

    ``x[..., k, :]`` is the state at ``t[k]``; ``u[..., k, :]`` the actuator force acting at ``t[k]``
    (held from ``t[k]`` over the control period by the ideal actuator; with a first-order actuator,
    ``VehicleParams.actuator_tau``, it follows ``command`` with that lag); accelerations are evaluated
    at the samples from the state, force and road at ``t[k]``.

    Shapes: ``...`` are the batch axes (none for one car), ``N`` the samples. Corners (the last
    axis of size 4) are in the order 1 front-left, 2 front-right, 3 rear-left, 4 rear-right (FL,
    FR, RL, RR); the body's three coordinates in the order heave, pitch, roll. Heights are
    positive up, positive pitch lowers the nose, positive roll raises the left side; all values
    are deviations from static equilibrium (:mod:`jaxsusp.model`).

    Fields:
      t: (N,) time [s], ``t[k] = k dt``.
      x: (..., N, 14) state in the order of article eq 9: heave z [m], pitch theta [rad], roll
        phi [rad], wheel heights zu1..zu4 [m], then their rates dz [m/s], dtheta, dphi [rad/s],
        dzu1..dzu4 [m/s].
      u: (..., N, 4) actuator forces U_1..U_4 [N] acting on the car at ``t[k]`` (FL, FR, RL, RR),
        positive pushing body and wheel apart.
      command: (..., N, 4) the controller's force commands [N], held from ``t[k]`` over the control
        period; equal to ``u`` for the ideal actuator (``actuator_tau = None``).
      q: (..., N, 4) road heights under the wheels q_1..q_4 [m] (FL, FR, RL, RR).
      body_accel: (..., N, 3) body accelerations: heave [m/s^2], pitch [rad/s^2], roll [rad/s^2].
      suspension_deflection: (..., N, 4) z_i - zu_i [m] (FL, FR, RL, RR), body corner height
        minus wheel height; positive = extension.
      suspension_velocity: (..., N, 4) dz_i - dzu_i [m/s] (FL, FR, RL, RR), the rate of
        ``suspension_deflection``; positive = extending.
      tyre_deflection: (..., N, 4) zu_i - q_i [m] (FL, FR, RL, RR); positive = the wheel above
        its static position on the road (the tyre's load below static by ``kt (zu_i - q_i)``).
      diverged: (...) bool, True where the car left the model's range at some sample: a state not
        finite or a suspension deflection beyond :data:`jaxsusp.metrics.DIVERGENCE_DEFLECTION`
        (the criterion of :func:`jaxsusp.simulate_metrics` and :func:`jaxsusp.metrics.summary`).
      diverged_step: (...) int32, the first such sample ``k`` (index into ``t``), -1 where none.
      controller_state: the controller's state after the last step (its own pytree).
      dt: integration step [s] (static).
    """

    t: jax.Array                      #: (N,) time [s]
    x: jax.Array                      #: (..., N, 14) state, order of article eq 9 (z, theta, phi, zu1-4, rates)
    u: jax.Array                      #: (..., N, 4) actuator forces U_i [N] acting, corners FL, FR, RL, RR
    command: jax.Array                #: (..., N, 4) controller force commands [N], held over the period
    q: jax.Array                      #: (..., N, 4) road heights under the wheels [m], FL, FR, RL, RR
    body_accel: jax.Array             #: (..., N, 3) heave [m/s^2], pitch, roll [rad/s^2]
    suspension_deflection: jax.Array  #: (..., N, 4) z_i - zu_i [m] (positive = extension), FL, FR, RL, RR
    suspension_velocity: jax.Array    #: (..., N, 4) dz_i - dzu_i [m/s], FL, FR, RL, RR
    tyre_deflection: jax.Array        #: (..., N, 4) zu_i - q_i [m], FL, FR, RL, RR
    diverged: jax.Array               #: (...) bool: a state not finite or a deflection out of range
    diverged_step: jax.Array          #: (...) int32: the first such sample, -1 where none
    controller_state: Any             #: the controller's state after the last step
    dt: float = static(doc="integration step [s]")

    @property
    def fs(self) -> float:
        """Sample rate [Hz]."""
        return 1.0 / self.dt

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The batch axes ``...`` (``()`` for one car)."""
        return tuple(self.x.shape[:-2])


class Sample(NamedTuple):
    """What the engine hands an observer at every integration step (batch-last)."""

    k: jax.Array          #: step index
    x: CarState           #: state at t_k
    u: jax.Array          #: (4, B) actuator force acting on the car at t_k (held over the step
                          #: by an ideal actuator; see ``VehicleParams.actuator_tau``)
    q: jax.Array          #: (4, B) road at t_k
    dx: CarState          #: state derivative at t_k (accelerations in ``dx.body_rate``)
    command: jax.Array    #: (4, B) the controller's force command held over the control period


class ArrayRoad(NamedTuple):
    """A road given as samples, shape (T, 4, B), in the road-source protocol of :func:`rollout`."""

    q: jax.Array

    @property
    def n_steps(self) -> int:
        return self.q.shape[0] - 1

    def init(self, dtype):
        return ()

    def first(self, dtype):
        return self.q[0]

    def chunk(self, state, start, length: int):
        return jax.lax.dynamic_slice_in_dim(self.q, start, length + 1, 0), state


def rollout(vehicle: VehicleParams, controller: Controller, road, dt: float, x0: CarState, *,
            n_sub: int = 1, observe: Callable[[Sample], Any] | None = None,
            accumulate: tuple[Callable, Callable] | None = None, checkpoint_every: int | None = None,
            chunk_steps: int | None = None, truncate: bool = False, controller_state0=None, force0=None,
            t0=0.0):
    """The engine, in the batch-last layout. Most users want :func:`simulate`.

    Args:
      vehicle, controller: parameters with batch-last leaves (see :mod:`jaxsusp._tree`).
      road: road samples (T, 4, B) (B = 1 broadcasts) every ``dt``, or a road source generating
        them inside the rollout (:class:`jaxsusp.road.ISO8608Stream`: ``n_steps``,
        ``init(dtype)``, ``first(dtype)``, ``chunk(state, start, length) -> (q (length+1, 4, B),
        state)``).
      x0: initial state blocks, each (n, B).
      n_sub: integration steps per control period (ZOH of the force over them).
      observe: ``observe(sample) -> y``, recorded at every step (stacked along a leading time axis).
      accumulate: ``(init(sample0) -> acc, update(acc, sample) -> acc)``, a running reduction
        carried through the scan (streaming metrics: memory independent of the duration).
      checkpoint_every: process the run in chunks of this many control periods, each under
        :func:`jax.checkpoint`: the backward pass stores the carry only at chunk ends and recomputes
        each chunk once, so gradient memory grows like ``n/chunk + chunk`` steps, not ``n``.
      chunk_steps: chunk length in steps without checkpointing (a generated road is produced one
        chunk at a time, so memory is independent of the duration); default: the whole run.
      truncate: stop gradients through the carried state at every chunk boundary (truncated
        backpropagation through time: each chunk's influence on later chunks is ignored). The
        forward values are unchanged.
      controller_state0: the controller's state at the start (default ``controller.init``).
      force0: a lagging actuator's force at the start, (4, B) [N] (default 0: at rest); ignored for
        the ideal actuator. With ``controller_state0`` it continues a run exactly.
      t0: the time of the first sample [s] (the controllers' clock: PSMC's ``stats_after``).

    Every control period is itself rematerialised in the backward pass (only its carry is kept).
    Returns ``(x_final, u_last, controller_state, acc, ys)``.
    """
    source = ArrayRoad(road) if isinstance(road, (jax.Array, np.ndarray)) else road
    n_steps = source.n_steps
    if n_steps % n_sub:
        raise ValueError(f"the road has {n_steps} steps, not a whole number of control periods of "
                         f"{n_sub} steps: choose duration and control_dt accordingly")
    dtype = x0.body.dtype
    C = min(chunk_length(n_steps, n_sub, checkpoint_every, chunk_steps), n_steps)
    n_chunks, rem = divmod(n_steps, C)
    mats = car_matrices(vehicle)

    def f(u):
        return lambda x, qq: state_derivative(vehicle, x, u, qq, mats)

    # A lagging actuator (VehicleParams.actuator_tau) is a fifth input that changes inside the step:
    # its exact response to the held command is evaluated at RK4's stage times. The ideal actuator
    # (None, the article's) carries nothing and costs nothing.
    lag = vehicle.actuator_tau is not None

    def f_lagged(x, inputs):
        qq, force = inputs
        return state_derivative(vehicle, x, force, qq, mats)

    q_first = jnp.broadcast_to(source.first(dtype), x0.wheel.shape[:1] + source.first(dtype).shape[1:])
    t0 = jnp.asarray(t0, dtype)
    obs0 = Observation(t0, x0, q_first, dt * n_sub)
    cstate0 = controller.init(obs0) if controller_state0 is None else controller_state0
    u0 = jnp.zeros_like(x0.wheel)
    if lag:                          # by default the actuator starts at rest, with no force
        fa0 = u0 if force0 is None else jnp.broadcast_to(jnp.asarray(force0, dtype), u0.shape)
    else:
        fa0 = ()
    force_first = fa0 if lag else u0
    sample0 = Sample(jnp.zeros((), jnp.int32), x0, force_first, q_first, f(force_first)(x0, q_first), u0)
    acc0 = accumulate[0](sample0) if accumulate else ()

    def substep(carry, xs):
        x, u, fa, acc = carry
        k, q0, q1 = xs
        if lag:
            f0, fm, f1 = (actuator_force(vehicle, fa, u, s) for s in (0.0, 0.5 * dt, dt))
            x_next, dx = rk4_step(f_lagged, x, (q0, f0), (q1, f1), dt, mid=(0.5 * (q0 + q1), fm))
            fa = f1
        else:
            f0 = u
            x_next, dx = rk4_step(f(u), x, q0, q1, dt)
        sample = Sample(k, x, f0, q0, dx, u)
        acc = accumulate[1](acc, sample) if accumulate else acc
        y = observe(sample) if observe else ()
        return (x_next, u, fa, acc), y

    # per-period remat: the backward pass keeps only the carry of each control period and
    # recomputes the period (controller and integration) from it. Measured (PSMC, 256 roads x 10 s,
    # float64, 2 CPU devices): 4.2 s and 0.21 GB with the integration step alone rematerialised (the
    # controller's residuals stored), 3.0 s and 0.12 GB like this. prevent_cse=False: inside a
    # scan the CSE barrier is not needed and costs time.
    @functools.partial(jax.checkpoint, prevent_cse=False)
    def period(carry, xs):
        x, _, fa, cstate, acc = carry
        k, q0, q1 = xs
        obs = Observation(t0 + k[0].astype(dtype) * dt, x, q0[0], dt * n_sub)
        u, cstate = controller.update(cstate, obs)
        u = jnp.broadcast_to(u, x.wheel.shape).astype(dtype)
        if n_sub == 1:  # no inner loop: its per-iteration overhead is measurable at small batch
            (x, u, fa, acc), y = substep((x, u, fa, acc), (k[0], q0[0], q1[0]))
            return (x, u, fa, cstate, acc), jax.tree_util.tree_map(lambda a: a[None], y)
        (x, u, fa, acc), ys = jax.lax.scan(substep, (x, u, fa, acc), (k, q0, q1), length=n_sub)
        return (x, u, fa, cstate, acc), ys

    def run_chunk(carry, start, length: int):
        x, u, fa, cstate, acc, rstate = carry
        if truncate:   # the metric accumulators keep their gradient; the dynamics' state does not
            x, u, fa, cstate = jax.lax.stop_gradient((x, u, fa, cstate))
        q, rstate = source.chunk(rstate, start, length)                  # (length + 1, 4, B)
        n_per = length // n_sub
        ks = (start + jnp.arange(length, dtype=jnp.int32)).reshape(n_per, n_sub)
        q0s = q[:-1].reshape((n_per, n_sub) + q.shape[1:])
        q1s = q[1:].reshape((n_per, n_sub) + q.shape[1:])
        (x, u, fa, cstate, acc), ys = jax.lax.scan(period, (x, u, fa, cstate, acc), (ks, q0s, q1s),
                                                   length=n_per)
        ys = jax.tree_util.tree_map(lambda a: a.reshape((length,) + a.shape[2:]), ys)
        return (x, u, fa, cstate, acc, rstate), (ys, q[-1])

    body = lambda carry, c: run_chunk(carry, c * C, C)  # noqa: E731
    if checkpoint_every:
        body = jax.checkpoint(body)
    carry = (x0, u0, fa0, cstate0, acc0, source.init(dtype))
    carry, (ys, q_ends) = jax.lax.scan(body, carry, jnp.arange(n_chunks, dtype=jnp.int32), length=n_chunks)
    ys = jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * C,) + a.shape[2:]), ys)
    q_last = q_ends[-1]
    if rem:
        carry, (ys_tail, q_last) = run_chunk(carry, n_chunks * C, rem)
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], 0), ys, ys_tail)
    x, u, fa, cstate, acc, _ = carry
    # the last sample, t = T dt, with the command still held
    force = fa if lag else u
    last = Sample(jnp.asarray(n_steps, jnp.int32), x, force, q_last, f(force)(x, q_last), u)
    if accumulate:
        acc = accumulate[1](acc, last)
    if observe:
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]], 0), ys, observe(last))
    return x, u, cstate, acc, ys


def chunk_length(n_steps: int, n_sub: int, checkpoint_every: int | None, chunk_steps: int | None) -> int:
    """Steps per chunk of :func:`rollout` (a road source is generated one chunk at a time): checked
    to be a whole number of control periods of ``n_sub`` steps."""
    C = checkpoint_every * n_sub if checkpoint_every else (chunk_steps or n_steps)
    if C % n_sub:
        raise ValueError(f"chunk_steps = {C} must be a multiple of the {n_sub} steps per control period")
    return C


def _record(sample: Sample):
    return (sample.x.to_vector(), sample.u, sample.q, sample.dx.body_rate)


def _record_lagged(sample: Sample):
    return _record(sample) + (sample.command,)


def _check_shapes(q, x0):
    if q.ndim < 2 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (..., T, 4): road heights under the 4 wheels; got {q.shape}")
    if q.shape[-2] < 2:
        raise ValueError(f"q needs at least 2 time samples; got shape {q.shape}")
    if x0 is not None and (np.ndim(x0) < 1 or np.shape(x0)[-1] != 14):
        raise ValueError(f"x0 must have shape (..., 14); got {np.shape(x0)}")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        raise ValueError(f"q must be a floating-point array; got dtype {q.dtype}")


def _brief(value, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _check_models(params, controller):
    """The plant and the controller are what the engine needs (before their values are checked)."""
    if not isinstance(params, VehicleParams):
        raise TypeError(f"params = {_brief(params)} must be a jaxsusp.VehicleParams (the plant), e.g. "
                        f"js.VehicleParams.paper() or js.VehicleParams.paper().replace(m=1500.0); "
                        f"got {type(params).__name__}")
    if isinstance(controller, type):
        raise TypeError(f"controller is the class {controller.__name__}; pass an instance, e.g. "
                        f"js.controllers.passive(), skyhook(c_sky), lqr(), psmc()")
    if not all(callable(getattr(controller, m, None)) for m in ("prepare", "init", "update", "validate")):
        raise TypeError(f"controller = {_brief(controller)} must be a jaxsusp controller (a "
                        f"jaxsusp.controllers.Controller, with prepare/init/update/validate), e.g. "
                        f"js.controllers.passive(), skyhook(c_sky), lqr(), psmc(); "
                        f"got {type(controller).__name__}")


def _all_finite(a) -> bool:
    """One pass over a concrete array: on the host for NumPy and CPU arrays, on the device otherwise
    (no copy of a large road to the host)."""
    if isinstance(a, jax.Array) and any(d.platform != "cpu" for d in a.devices()):
        return bool(jnp.all(jnp.isfinite(a)))
    return bool(np.all(np.isfinite(np.asarray(a))))


def _check_finite(name: str, a, what: str) -> None:
    """Refuse NaN/inf in a concrete input array (a traced one passes through)."""
    if is_traced(a) or not jnp.issubdtype(a.dtype, jnp.inexact) or _all_finite(a):
        return
    v = np.asarray(a)
    bad = ~np.isfinite(v)
    where = tuple(int(i) for i in np.unravel_index(int(np.argmax(bad)), v.shape))
    raise ValueError(f"{name} holds {int(bad.sum())} non-finite value(s) (the first, {v[where].item()!r}, at "
                     f"index {where}); allowed: finite {what}")


def _initial_state(x0):
    """``x0`` as an array (..., 14): an array, a (nested) list or tuple of numbers, or a
    :class:`~jaxsusp.model.CarState` (blocks (3, ...), (4, ...), (3, ...), (4, ...), batch axes last)."""
    if x0 is None:
        return None
    if isinstance(x0, CarState):
        shapes = [np.shape(b) for b in x0]
        if [s[:1] for s in shapes] != [(3,), (4,), (3,), (4,)] or len({s[1:] for s in shapes}) != 1:
            raise ValueError(f"x0 is a CarState with blocks of shapes {shapes}; allowed: (3, ...), "
                             f"(4, ...), (3, ...), (4, ...) with the same trailing batch axes")
        x0 = jnp.moveaxis(x0.to_vector(), 0, -1)        # (14, ...) batch-last -> (..., 14)
    elif not hasattr(x0, "dtype") or not hasattr(x0, "shape"):
        try:
            x0 = jnp.asarray(x0)
        except (TypeError, ValueError):
            raise ValueError(f"x0 = {_brief(x0)} must be an array (..., 14) of initial states (a "
                             f"list of 14 numbers, an array, or a CarState)") from None
    problem = dtype_problem("x0", x0.dtype)
    if problem:
        raise ValueError(problem)
    return x0


def _road_array(q, x0):
    """The road samples as a float32/float64 array, checked (shape, dtype, finite values)."""
    if isinstance(q, ISO8608Stream):
        raise TypeError("simulate needs sampled roads: q must be an array (..., T, 4) of road heights; "
                        "got an ISO8608Stream, a road generated inside the rollout, which only "
                        "simulate_metrics takes. Sample the same roads with js.road.iso8608(key, "
                        "road_class, speed, duration, dt) (jax.vmap over the keys for a batch), or "
                        "pass the stream to js.simulate_metrics")
    try:
        q = jnp.asarray(q)
    except (TypeError, ValueError):
        raise TypeError(f"q = {_brief(q)} must be an array (..., T, 4) of road heights [m]") from None
    problem = dtype_problem("q", q.dtype)
    if problem:
        raise ValueError(problem)
    if q.dtype == jnp.bool_:
        raise ValueError("q has dtype bool; allowed: road heights [m] as float32 or float64 numbers")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    _check_shapes(q, x0)
    _check_finite("q", q, "road heights [m]")
    return q


def _validate(params, controller, dt, control_dt, fn: str = "simulate", **counts):
    """Every public entry point's checks, before anything compiles; returns the steps per control
    period and the counts (``checkpoint_every``, ``chunk_steps``) as ints or None."""
    for name, value in (("dt", dt), ("control_dt", control_dt), *counts.items()):
        if is_traced(value):
            raise static_error(name, fn)
    if (dt_value := real_number(dt)) is None:   # None would mean "skip the dt checks" to validate()
        raise ValueError(f"dt = {dt!r} must be a positive finite number of seconds")
    dt = limits.check_dt(dt_value)
    params.validate(dt)
    controller.validate()
    out = {}
    for name, value in counts.items():
        if value is not None and (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer))
                                  or value < 1):
            raise ValueError(f"{name} = {value!r} must be a positive integer or None")
        out[name] = None if value is None else int(value)
    return control_steps(dt, control_dt), out


def _check_periods(n_steps: int, n_sub: int, dt: float, control_dt) -> None:
    """A run of ``n_steps`` steps must be a whole number of control periods of ``n_sub`` steps."""
    if n_steps % n_sub:
        raise ValueError(f"control_dt = {float(control_dt):g} s does not divide the run ({n_steps} steps = "
                         f"{n_steps * float(dt):g} s of dt = {float(dt):g} s) into whole control periods; allowed: "
                         f"a multiple of dt that divides {n_steps * float(dt):g} s")


def _batch_shape(params, controller, q, x0) -> tuple[int, ...]:
    """The broadcast batch shape of the inputs of :func:`simulate` (from their shapes only)."""
    return batch_shape_of((params, event_ndims(params)), (controller, event_ndims(controller)), (q, 2),
                          *([(x0, 1)] if x0 is not None else []), names=("params", "controller", "q", "x0"))


#: Values per car and sample that :func:`simulate` holds at its peak, beyond the trajectory's own
#: channels counted twice (the engine's outputs and the Trajectory assembled from them): the
#: engine's working set and the road in the batch-last layout.
_SIMULATE_EXTRA_CHANNELS = 30


def _trajectory_channels(lag: bool) -> int:
    """Values per car and sample in a :class:`Trajectory`: the state (14), forces (4), road (4),
    body accelerations (3), deflections, their rates and the tyres' (4 each), and with a lagging
    actuator (``lag``) the commands (4)."""
    return 14 + 4 + 4 + 3 + 4 + 4 + 4 + (4 if lag else 0)


def simulate_nbytes(batch_size: int, n_samples: int, dtype, lag: bool = False) -> float:
    """Estimated peak memory [bytes] of :func:`simulate` for ``batch_size`` cars over ``n_samples``
    samples in ``dtype`` (``lag``: a lagging actuator, whose commands are stored too)."""
    channels = 2 * _trajectory_channels(lag) + _SIMULATE_EXTRA_CHANNELS
    return float(batch_size) * float(n_samples) * channels * jnp.dtype(dtype).itemsize


def _check_simulate_size(batch, n_samples: int, dtype, lag: bool, allow_long: bool) -> None:
    """Refuse, before anything compiles, a :func:`simulate` call whose trajectory would not fit
    the machine's memory or whose work exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS`."""
    size = int(math.prod(batch))
    limits.check_work(size * (n_samples - 1), "q", allow_long=allow_long)
    limits.check_memory(simulate_nbytes(size, n_samples, dtype, lag),
                        f"the trajectory of {size} car(s) x {n_samples} samples", "q",
                        advice="simulate fewer cars or a shorter road at once (continue_from continues a run "
                               "in segments), or use simulate_metrics, whose memory does not grow with the road")


def _batch_setup(params, controller, q, x0, road: bool = True):
    """Batch shape and the batch-last versions of every input. With ``road=False`` the road is
    returned as None where it already has the whole batch shape (the native kernel reads it as it
    is), batch-last otherwise."""
    dtype = q.dtype
    params = tree_cast(params, dtype)
    controller = tree_cast(controller, dtype)
    nd_p, nd_c = event_ndims(params), event_ndims(controller)
    batch = batch_shape_of((params, nd_p), (controller, nd_c), (q, 2),
                           *([(x0, 1)] if x0 is not None else []),
                           names=("params", "controller", "q", "x0"))
    size = int(math.prod(batch))
    params_bl = to_batch_last(params, nd_p, batch)
    ctrl_bl = to_batch_last(controller, nd_c, batch)
    q_bl = to_batch_last(q, 2, batch) if road or tuple(q.shape[:-2]) != tuple(batch) else None  # (T, 4, B or 1)
    if x0 is None:
        x0_bl = CarState.zeros((size,), dtype)
    else:
        x0_bl = to_batch_last(jnp.asarray(x0, dtype), 1, batch)
        x0_bl = CarState.from_vector(jnp.broadcast_to(x0_bl, (14, size)))
    return batch, params_bl, ctrl_bl, q_bl, x0_bl


def simulate(params: VehicleParams, controller: Controller, q, dt: float, x0=None, *,
             control_dt: float | None = None, checkpoint_every: int | None = None,
             continue_from: Trajectory | None = None, allow_long: bool = False) -> Trajectory:
    """Simulate the car under ``controller`` over the road ``q``.

    Args:
      params: the plant's :class:`VehicleParams` (leaves may carry leading batch axes).
      controller: a :mod:`jaxsusp.controllers` controller (leaves may carry leading batch axes).
      q: road heights under the four wheels [m], shape (..., T, 4), sampled every ``dt``; e.g.
        from :func:`jaxsusp.road.iso8608`. Linearly interpolated inside each RK4 step. float32 or
        float64 (integer arrays are converted; the parameters are cast to this dtype).
      dt: integration step [s] (static).
      x0: initial state (..., 14) (an array, a list of 14 numbers, or a
        :class:`~jaxsusp.model.CarState`, batch axes last); default rest at static equilibrium. A
        lagging actuator (``VehicleParams.actuator_tau``) always starts at zero force.
      control_dt: control period [s], a whole multiple of ``dt`` (default ``dt``).
      checkpoint_every: checkpoint the scan every this many control periods, to differentiate
        long rollouts in bounded memory.
      continue_from: a :class:`Trajectory` of the same car and controller (and batch) to continue
        from its last sample: its final state, controller state, delivered force and time start
        this run, and ``q[..., 0, :]`` is that last sample's road (the road from there on). A run in
        segments equals the run in one piece (to rounding), so a long drive need not be held in
        memory at once. Instead of ``x0``. The first sample of the new run (the controller's
        update at that time) takes the place of ``continue_from``'s last (the command held).
      allow_long: accept a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` cars x steps (the
        memory check stays).

    Returns:
      :class:`Trajectory` with N = T samples at ``t = k dt`` (from the continued run's last time).
      A car that left the model's range is flagged in ``diverged`` and ``diverged_step``, and a
      ``RuntimeWarning`` names the first such step and its time (where the result is concrete).

    Raises:
      jaxsusp.limits.LimitError: (a ``ValueError``) before anything compiles, where ``dt`` is below
        :data:`jaxsusp.limits.DT_MIN`, the trajectory would not fit the machine's memory, or the
        work exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS` without ``allow_long``.

    Works under ``jax.jit``, ``jax.grad`` and ``jax.vmap`` (``dt``, ``control_dt`` and
    ``checkpoint_every`` static). Concrete inputs are validated before anything is compiled: bad
    values (NaN/inf in ``q`` or ``x0`` included) raise ``ValueError`` naming the parameter and
    the allowed range, inputs of the wrong kind ``TypeError``; traced values pass unchecked.
    """
    _check_models(params, controller)
    if continue_from is not None:
        if x0 is not None:
            raise ValueError("give x0 or continue_from, not both: a continued run starts from the state of "
                             "continue_from's last sample")
        if not isinstance(continue_from, Trajectory):
            raise TypeError(f"continue_from is a {type(continue_from).__name__}; allowed: a Trajectory "
                            f"returned by simulate")
        if continue_from.dt != float(dt):
            raise ValueError(f"continue_from has dt = {continue_from.dt:g} s and this run {float(dt):g} s; "
                             f"allowed: the same dt")
        x0 = continue_from.x[..., -1, :]
    x0 = _initial_state(x0)
    q = _road_array(q, x0)
    n_sub, counts = _validate(params, controller, dt, control_dt, checkpoint_every=checkpoint_every)
    _check_periods(q.shape[-2] - 1, n_sub, dt, control_dt)
    checkpoint_every = counts["checkpoint_every"]
    if x0 is not None:
        _check_finite("x0", x0, "initial states")
    _check_simulate_size(_batch_shape(params, controller, q, x0), q.shape[-2], q.dtype,
                         params.actuator_tau is not None, bool(allow_long))
    batch, p_bl, c_bl, q_bl, x0_bl = _batch_setup(params, controller, q, x0)
    resume = _continuation(continue_from, c_bl, p_bl, batch, q.dtype) if continue_from is not None else {}
    c_bl = _prepare(c_bl)
    out = _simulate_batch_last(p_bl, c_bl, q_bl, x0_bl, dt=float(dt), n_sub=n_sub,
                               checkpoint_every=checkpoint_every, **resume)
    x, u, qq, acc, d, v, command, cstate, diverged, diverged_step = out
    n = q.shape[-2]
    u = _time_major(u, batch)
    t0 = continue_from.t[-1] if continue_from is not None else 0.0
    traj = Trajectory(
        t=t0 + jnp.arange(n, dtype=q.dtype) * dt,
        x=_time_major(x, batch),
        u=u, command=u if command is None else _time_major(command, batch), q=_time_major(qq, batch),
        body_accel=_time_major(acc, batch),
        suspension_deflection=_time_major(d, batch), suspension_velocity=_time_major(v, batch),
        tyre_deflection=_time_major(x[:, 3:7] - qq, batch),
        diverged=_gather(diverged, batch), diverged_step=_gather(diverged_step, batch),
        controller_state=jax.tree_util.tree_map(lambda a: _gather(a, batch), cstate), dt=float(dt))
    _warn_diverged(traj)
    return traj


def _warn_diverged(traj: Trajectory) -> None:
    """A ``RuntimeWarning`` naming the first step (and its time) at which a car of ``traj``
    diverged; nothing for a traced trajectory (its values are not known yet)."""
    if isinstance(traj.diverged, jax.core.Tracer) or isinstance(traj.t, jax.core.Tracer):
        return
    bad = np.asarray(traj.diverged)
    if not bad.any():
        return
    steps = np.asarray(traj.diverged_step)[bad]
    k = int(steps.min())
    where = tuple(int(i) for i in np.argwhere(bad & (np.asarray(traj.diverged_step) == k))[0]) if bad.ndim else ()
    t = float(np.asarray(traj.t)[k])
    car = f" (car {where})" if where else ""
    warnings.warn(f"simulate: {int(bad.sum())} of {bad.size} car(s) diverged, the first at step {k}, t = {t:g} "
                  f"s{car}: a state not finite or a suspension deflection beyond {DIVERGENCE_DEFLECTION:g} m; "
                  f"Trajectory.diverged and diverged_step flag them", RuntimeWarning, stacklevel=3)


def simulate_metrics(params: VehicleParams, controller: Controller, q, dt: float, x0=None, *,
                     warmup: float = 0.0, weighted: bool = True, bands=((0.0, 5.0), (10.0, 20.0)),
                     control_dt: float | None = None, checkpoint_every: int | None = None,
                     chunk_steps: int | None = None, travel_limit: float | None = None,
                     force_limit: float | None = None, truncate: bool = False, engine: str = "auto",
                     allow_long: bool = False) -> dict:
    """Like :func:`simulate`, but returns only the metrics, accumulated inside the rollout.

    Nothing of the time history is kept, which makes this the fast path for Monte Carlo batches
    and for tuning losses. ``q`` is a road array (..., T, 4) or an :class:`jaxsusp.road.ISO8608Stream`
    (B cars' roads generated inside the rollout, ``chunk_steps`` at a time: then memory does not grow
    with the duration at all). The keys are those of :func:`jaxsusp.metrics.summary` plus band RMS
    values and the divergence flags of :func:`jaxsusp.streaming.streaming_summary`; each value has
    the batch shape. A diverged batch element has ``diverged = 1`` and NaN metrics.
    ``travel_limit`` [m] / ``force_limit`` [N] (> 0, finite) add the smooth excess measures of
    :func:`jaxsusp.streaming.streaming_summary`; ``bands`` are (f_lo, f_hi) pairs [Hz] with
    ``0 <= f_lo < f_hi < 1/(2 dt)`` (:func:`jaxsusp.streaming.bands_problem`); ``truncate`` stops
    gradients at every checkpoint chunk boundary (truncated backpropagation through time, see
    :func:`rollout`). Validated like :func:`simulate`, every option static.

    ``engine``: ``"auto"`` (default) runs the passive, Skyhook, LQR and PSMC cars with the ideal
    actuator and the two-sided tyre on the CPU through the fused native kernel of
    :mod:`jaxsusp.native` (the same numbers to rounding, several times faster; a road stream is
    drawn by the kernel, with normals equal to ``jax.random``'s to float32 rounding), everything
    else on the XLA engine; ``"xla"`` always uses the XLA engine; ``"native"`` requires the kernel
    and says why where it cannot run. On the kernel, reverse-mode derivatives (``jax.grad``) are
    the kernel's own adjoint (``jaxsusp/_native/adjoint.h``, checkpoints every
    ``native.ADJOINT_CHECKPOINT`` samples, 2-3x faster than the XLA engine's reverse mode,
    ``benchmarks/RESULTS.md``); forward mode (``jax.jvp``), a differentiated road and ``truncate``
    use the XLA engine's derivatives, on the road the kernel drives on.

    ``allow_long``: accept a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` cars x steps.
    Before anything compiles, :class:`jaxsusp.limits.LimitError` (a ``ValueError``) refuses a
    ``dt`` below :data:`jaxsusp.limits.DT_MIN`, longer work without ``allow_long``, and, for a road
    stream on the XLA engine, a chunk of road (``chunk_steps``, default the whole run) that would
    not fit the machine's memory.
    """
    _check_models(params, controller)
    x0 = _initial_state(x0)
    stream = isinstance(q, ISO8608Stream)
    if stream:
        q = q.validate()           # a stream built directly gets iso8608_stream's checks
        dtype = q.gd.dtype
        batch = (q.gd.shape[-1],)
        n_steps = q.n_steps
    else:
        q = _road_array(q, x0)
        n_steps = q.shape[-2] - 1
    n_sub, counts = _validate(params, controller, dt, control_dt, "simulate_metrics",
                              checkpoint_every=checkpoint_every, chunk_steps=chunk_steps)
    checkpoint_every, chunk_steps = counts["checkpoint_every"], counts["chunk_steps"]
    _check_periods(n_steps, n_sub, dt, control_dt)
    if stream and abs(q.dt - dt) > 1e-12 * dt:
        raise ValueError(f"dt = {dt:g} s differs from the road stream's dt = {q.dt:g} s")
    bands, travel_limit, force_limit = _check_metric_options(dt, n_steps, warmup, weighted, bands,
                                                             travel_limit, force_limit, truncate)
    use_native = _native_engine(engine, params, controller, q.gd.dtype if stream else q.dtype, q)
    # static: a change of JAXSUSP_NUM_THREADS recompiles
    threads = native.cpu_threads() if use_native else 1
    chunk = chunk_length(n_steps, n_sub, checkpoint_every, chunk_steps)   # the engine's rule, before compiling
    if x0 is not None:
        _check_finite("x0", x0, "initial states")
    size = int(math.prod(batch if stream else _batch_shape(params, controller, q, x0)))
    limits.check_work(size * n_steps, "q", allow_long=bool(allow_long))
    if stream and not use_native:     # the XLA engine draws the stream one chunk at a time
        _check_stream_chunk(min(chunk, n_steps), size, q.n_tracks, dtype)
    if stream:
        full, p_bl, c_bl, _, x0_bl = _batch_setup(params, controller, jnp.zeros(batch + (2, 4), dtype), x0)
        if tuple(full) != batch:
            raise ValueError(f"the road stream generates {batch[0]} cars, but params, controller and x0 have "
                             f"batch axes that broadcast with them to {tuple(full)}; allowed: batched leaves "
                             f"of shape ({batch[0]},) (one value per car of the stream) or none")
        q_bl = tree_cast(q, dtype)
    else:
        batch, p_bl, c_bl, q_bl, x0_bl = _batch_setup(params, controller, q, x0, road=not use_native)
        if q_bl is None:    # for the native kernel, the road in the caller's layout: (B, T, 4), no transpose
            q_bl = _NativeRoad(q.reshape((-1,) + q.shape[-2:]))
    c_bl = _prepare(c_bl)
    out = _metrics_batch_last(p_bl, c_bl, q_bl, x0_bl, dt=float(dt), n_sub=n_sub,
                              checkpoint_every=checkpoint_every, chunk_steps=chunk_steps,
                              warmup=float(warmup), weighted=bool(weighted), bands=bands,
                              travel_limit=travel_limit, force_limit=force_limit, truncate=bool(truncate),
                              use_native=use_native, threads=threads)
    return {k: _gather(v, batch) for k, v in out.items()}


ENGINES = ("auto", "xla", "native")

#: Bytes per sample, wheel and car of a road stream's chunk on the XLA engine, as (itemsizes,
#: bytes): the float32 noise, its cast, the tracks and wheel heights, and the rollout's two shifted
#: views of them.
_STREAM_CHUNK_BYTES_PER_ITEM = (5, 8)


def _check_stream_chunk(length: int, cars: int, n_tracks: int, dtype) -> None:
    """Refuse a road-stream chunk of ``length`` steps x ``cars`` whose working set would not fit."""
    per = _STREAM_CHUNK_BYTES_PER_ITEM[0] * jnp.dtype(dtype).itemsize + _STREAM_CHUNK_BYTES_PER_ITEM[1]
    limits.check_memory(float(length + 1) * cars * max(n_tracks, 4) * per,
                        f"a road chunk of {length} steps x {cars} cars", "chunk_steps",
                        advice="pass a smaller chunk_steps (the stream is drawn that many steps at a time)")


def _native_engine(engine, params, controller, dtype, road=None) -> bool:
    """Whether ``engine`` (checked) runs this problem on the native kernel."""
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValueError(f"engine = {_brief(engine)}; allowed: one of {', '.join(map(repr, ENGINES))}")
    if engine == "xla":
        return False
    why = native.unsupported(params, controller, dtype, road)
    if why is None:
        return True
    if engine == "native":
        raise ValueError(f"engine = 'native' cannot run this problem: {why}; use engine='auto' or 'xla'")
    ok, build = native.available()
    if not ok and why == build:            # the problem suits the kernel, but there is none
        _warn_once(f"jaxsusp: simulate_metrics runs on the XLA engine: {why}")
    return False


@functools.cache
def _warn_once(message: str) -> None:
    import warnings

    warnings.warn(message, RuntimeWarning, stacklevel=3)


def _check_metric_options(dt, n_steps, warmup, weighted, bands, travel_limit, force_limit, truncate):
    """The static options of :func:`simulate_metrics`, checked before anything compiles; returns
    ``(bands, travel_limit, force_limit)`` as the hashable floats the compiled program takes."""
    for name, value, what in (("warmup", warmup, "a static Python number"),
                              ("weighted", weighted, "a static Python bool"),
                              ("bands", bands, "static Python numbers"),
                              ("travel_limit", travel_limit, "a static Python number"),
                              ("force_limit", force_limit, "a static Python number"),
                              ("truncate", truncate, "a static Python bool")):
        if is_traced(value):
            raise static_error(name, "simulate_metrics", what)
    problem = warmup_problem(warmup, dt, n_steps)
    if problem:
        raise ValueError(f"warmup = {problem}")
    for name, value in (("weighted", weighted), ("truncate", truncate)):
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{name} = {value!r} must be a bool; allowed: True or False")
    if hasattr(bands, "__iter__") and not isinstance(bands, (str, bytes, dict)):
        bands = tuple(bands)          # one pass, even over an iterator
    problem = bands_problem(bands, dt)
    if problem:
        raise ValueError(problem if problem.startswith("bands") else f"bands = {_brief(bands)}: {problem}")
    limits = []
    for name, value, unit in (("travel_limit", travel_limit, "m"), ("force_limit", force_limit, "N")):
        v = real_number(value)
        if value is not None and (v is None or not (math.isfinite(v) and v > 0)):
            raise ValueError(f"{name} = {value!r} must be a positive finite number [{unit}] or None; "
                             f"allowed: 0 < {name} < inf")
        limits.append(v)
    return tuple((float(lo), float(hi)) for lo, hi in bands), limits[0], limits[1]


@functools.partial(jit, static_argnames=("dt", "n_sub", "checkpoint_every", "chunk_steps", "warmup",
                                         "weighted", "bands", "travel_limit", "force_limit", "truncate",
                                         "use_native", "threads"))
def _metrics_batch_last(params, controller, q, x0, *, dt, n_sub, checkpoint_every, chunk_steps, warmup,
                        weighted, bands, travel_limit, force_limit, truncate, use_native, threads=1):
    B = x0.body.shape[-1]
    n_steps = q.n_steps if isinstance(q, ISO8608Stream) else q.q.shape[1] - 1 if isinstance(q, _NativeRoad) \
        else q.shape[0] - 1
    # built from each function's own arguments: the native path's derivative rule must not close
    # over the traced parameters of the outer trace
    summary = functools.partial(streaming_summary, n_steps=n_steps, dt=dt, warmup=warmup, weighted=weighted,
                                bands=bands, travel_limit=travel_limit, force_limit=force_limit)

    def on_xla(params, controller, q, x0):
        init, update, finalize = summary(params)
        _, _, _, acc, _ = rollout(params, controller, q, dt, x0, n_sub=n_sub, accumulate=(init, update),
                                  checkpoint_every=checkpoint_every, chunk_steps=chunk_steps, truncate=truncate)
        return finalize(acc)

    def on_xla_sharded(params, controller, q, x0):
        if isinstance(q, _NativeRoad):
            q = jnp.moveaxis(q.q, 0, -1)               # (B, T, 4) -> the engine's (T, 4, B)
        return batch_sharded(on_xla, B, params, controller, q, x0)

    if not use_native:
        return on_xla_sharded(params, controller, q, x0)

    def on_native(adjoint):    # the kernel's call, its derivative the kernel's adjoint or none (a
        # closure, not a keyword: custom_jvp would trace a keyword's default as a primal)
        def call(params, controller, q, x0):
            road = q.q if isinstance(q, _NativeRoad) else q
            return summary(params)[2](native.rollout_statistics(
                params, controller, road, dt, x0, n_sub=n_sub, k0=warmup_steps(warmup, dt), weighted=weighted,
                bands=bands, travel_limit=travel_limit, force_limit=force_limit,
                batch_first=isinstance(q, _NativeRoad), threads=threads, adjoint=adjoint))
        return call

    # one call over the whole batch, the kernel's threads sharing it (road samples are read in the
    # caller's layout, a road stream is drawn by the kernel); reverse-mode derivatives by the
    # kernel's adjoint (truncated backpropagation is the XLA engine's own); forward mode the sharded
    # XLA engine's
    def drawn(q):                  # a stream's samples as the kernel draws them, batch last
        return native.road_samples(q, q.gd.dtype, threads) if isinstance(q, ISO8608Stream) else q

    return native.with_derivatives(on_native(False), None if truncate else on_native(True),
                                   on_xla_sharded, drawn)(params, controller, q, x0)


class _NativeRoad(NamedTuple):
    """Road samples in the caller's layout (B, T, 4), for the native kernel (no transpose)."""

    q: jax.Array


@jax.jit
def _prepare(controller):
    """The controller's design step, compiled on its own: its linear algebra (LAPACK solves of
    the Riccati iteration) must not run inside the multi-device program, where batched solves on
    forced host CPU devices were seen to deadlock."""
    return controller.prepare()


def _gather(a, batch):
    """A batch-last output -> batch shape. Concrete (sharded) results are assembled on the host
    from their shards, never by an XLA collective: on forced host CPU devices a collective that
    waits behind a long rollout on another device can hit XLA's 40 s rendezvous timeout."""
    if isinstance(a, jax.core.Tracer):
        return from_batch_last(a, batch)
    a = np.asarray(jax.device_get(a))  # (n..., B) in host memory
    a = np.broadcast_to(a, a.shape[:-1] + (int(math.prod(batch)),))
    return jnp.asarray(np.moveaxis(a, -1, 0).reshape(tuple(batch) + a.shape[:-1]))


def _time_major(a, batch):
    """(N, n, B) batch-last history -> (*batch, N, n), assembled like :func:`_gather`."""
    return _gather(a, batch)


def batch_sharded(fn: Callable, size: int, *args):
    """Run ``fn(*args)`` with every batch-last array split over the local devices.

    Arrays whose trailing axis has length ``size`` (> 1) are sharded on it, everything else is
    replicated; each device runs ``fn`` on its share (``shard_map``), so no communication happens
    inside the rollout. A parameter field that holds exactly its event rank (a design matrix
    that ``prepare()`` computed once for every car, e.g. PSMC's (3, 4) attitude map or LQR's
    (4, 14) gain) has no batch axis, whatever its last dimension: it is replicated (sharding it
    when that dimension happened to equal the batch once split a (3, 4) matrix in two, for PSMC on
    4 roads). With one device, or a batch that does not divide evenly, this is just
    ``fn(*args)``; the results are identical either way.
    """
    devices = jax.local_devices()   # a multi-host run shards each process's own batch locally
    n_dev = len(devices)
    if n_dev == 1 or size % n_dev or size == 1:
        return fn(*args)
    from jax.sharding import Mesh, PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("batch",))

    def spec(a, event_ndim=0):
        shape = np.shape(a)
        if len(shape) > event_ndim and shape[-1] == size:   # a batch axis beyond the event axes
            return P(*([None] * (len(shape) - 1)), "batch")
        return P()

    in_specs = jax.tree_util.tree_map(spec, args, event_ndims(args))
    out_shapes = jax.eval_shape(fn, *args)
    out_specs = jax.tree_util.tree_map(spec, out_shapes)
    # check_vma=False: zero-initialised carries (metric accumulators) are per-device by design
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)(*args)


def _continuation(traj: Trajectory, controller, params, batch, dtype) -> dict:
    """The engine's start (controller state, delivered force, time; batch-last) at the last sample
    of ``traj``, checked against this run's controller and batch."""
    ref = jax.eval_shape(lambda c: c.prepare().init(_rest_observation(batch, dtype)), controller)   # traced only
    shape = tuple(traj.x.shape[:-2])
    if shape != tuple(batch):
        raise ValueError(f"continue_from has batch shape {shape} and this run {tuple(batch)}; allowed: the "
                         f"same batch (the same cars, roads and controllers)")
    if jax.tree_util.tree_structure(traj.controller_state) != jax.tree_util.tree_structure(ref):
        raise ValueError(f"continue_from's controller state is that of another controller "
                         f"({jax.tree_util.tree_structure(traj.controller_state)}); allowed: a trajectory of "
                         f"the same kind of controller")
    nds = jax.tree_util.tree_map(lambda a: jnp.ndim(a) - len(batch), traj.controller_state)
    same_kind = lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a  # noqa: E731
    cstate = to_batch_last(jax.tree_util.tree_map(same_kind, traj.controller_state), nds, batch)
    force = to_batch_last(jnp.asarray(traj.u[..., -1, :], dtype), 1, batch) if params.actuator_tau is not None else None
    return dict(controller_state0=cstate, force0=force, t0=jnp.asarray(traj.t[-1], dtype))


def _rest_observation(batch, dtype):
    size = int(math.prod(batch))
    return Observation(jnp.zeros((), dtype), CarState.zeros((size,), dtype), jnp.zeros((4, size), dtype), 1e-3)


@functools.partial(jit, static_argnames=("dt", "n_sub", "checkpoint_every"))
def _simulate_batch_last(params, controller, q, x0, controller_state0=None, force0=None, t0=0.0, *, dt, n_sub,
                         checkpoint_every):
    run = functools.partial(_simulate_local, dt=dt, n_sub=n_sub, checkpoint_every=checkpoint_every)
    return batch_sharded(run, x0.body.shape[-1], params, controller, q, x0, controller_state0, force0, t0)


def _simulate_local(params, controller, q, x0, controller_state0, force0, t0, *, dt, n_sub, checkpoint_every):
    lag = params.actuator_tau is not None      # else the command is the force: not stored twice
    _, _, cstate, _, ys = rollout(params, controller, q, dt, x0, n_sub=n_sub,
                                  observe=_record_lagged if lag else _record,
                                  checkpoint_every=checkpoint_every, controller_state0=controller_state0,
                                  force0=force0, t0=t0)
    x, u, qq, acc = ys[:4]
    command = ys[4] if lag else None
    qq = jnp.broadcast_to(qq, u.shape)
    # deflections from the recorded states, vectorised over time after the scan: (n, N, B) blocks
    xs = CarState(*(jnp.moveaxis(x[:, s], 0, 1) for s in (slice(0, 3), slice(3, 7), slice(7, 10),
                                                          slice(10, 14))))
    d, v = (jnp.moveaxis(a, 0, 1) for a in suspension_deflection(params, xs))
    # the criterion of simulate_metrics, per sample: (N, B)
    ok = within_bounds(x, d, axis=1)
    bad = ~jnp.all(ok, axis=0)
    step = jnp.where(bad, jnp.argmin(ok, axis=0), -1).astype(jnp.int32)
    return x, u, qq, acc, d, v, command, cstate, bad, step

