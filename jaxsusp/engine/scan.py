"""The scan rollout: fixed-step RK4 of the car with a zero-order-held controller, batch last.

:func:`rollout` integrates the nonlinear car (:func:`jaxsusp.model.state_derivative`) with fixed-step
RK4 inside ``lax.scan``, the road linearly interpolated between its samples, and a controller that
runs every control period with its force held in between (zero-order hold). It records what an
observer asks for at every step (:class:`Sample`) or carries a running reduction through the scan.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers.base import Controller, Observation
from ..integrate import rk4_step
from ..model import CarState, actuator_force, car_matrices, state_derivative
from ..params import VehicleParams
from . import preview as preview_window

__all__ = ["Sample", "ArrayRoad", "rollout", "chunk_length", "record", "record_lagged"]


class Sample(NamedTuple):
    """What the engine hands an observer at every integration step (batch-last)."""

    k: jax.Array          #: () int32 step index
    x: CarState           #: state at t_k, blocks (n, B)
    u: jax.Array          #: (4, B) actuator force [N] acting on the car at t_k (held over the step
                          #: by an ideal actuator; see ``VehicleParams.actuator_tau``)
    q: jax.Array          #: (4, B) road heights under the wheels at t_k [m]
    dx: CarState          #: state derivative at t_k, blocks (n, B) (accelerations in ``dx.body_rate``)
    command: jax.Array    #: (4, B) the controller's force command [N] held over the control period


class ArrayRoad(NamedTuple):
    """A road given as samples, shape (T, 4, B), in the road-source protocol of :func:`rollout`.

    A controller with a road preview also needs the road's ``speed`` (to convert its look-ahead to
    samples) and, for measurement noise, ``keys``; ``wheelbase`` defaults to the plant's ``a + b``.
    """

    q: jax.Array          #: (T, 4, B) road heights [m] every ``dt`` (B = 1 broadcasts)
    speed: jax.Array | None = None      #: (B,) or (1,) the road's speed [m/s], for a preview
    wheelbase: jax.Array | None = None  #: (B,) or (1,) rear wheels behind the front ones [m] (None: a + b)
    keys: jax.Array | None = None       #: (2, B) uint32 key data per car, for a preview's noise

    @property
    def n_steps(self) -> int:
        """Integration steps the road covers, T - 1."""
        return self.q.shape[0] - 1

    def init(self, dtype: Any, ahead: int = 0) -> tuple:
        """The source's state at the start: none for samples.

        Args:
          dtype: the run's float dtype (unused: the samples keep theirs).
          ahead: samples the chunks reach beyond their end (unused: the samples are all there).

        Returns:
          ``()``.
        """
        return ()

    def first(self, dtype: Any) -> jax.Array:
        """The first sample.

        Args:
          dtype: the run's float dtype (unused).

        Returns:
          The road at step 0, (4, B) [m].
        """
        return self.q[0]

    def chunk(self, state: tuple, start: jax.Array, length: int, ahead: int = 0) -> tuple[jax.Array, tuple]:
        """The samples of one chunk of the run.

        Args:
          state: the source's state (``()``).
          start: the chunk's first step, a traced int32 scalar.
          length: steps in the chunk (static).
          ahead: samples beyond the chunk's end (static), for a road preview; past the road's last
            sample the road stays at its last height.

        Returns:
          ``(q, state)``: samples ``start`` to ``start + length + ahead``, (length + 1 + ahead, 4, B)
          [m], and the unchanged state.
        """
        if not ahead:
            return jax.lax.dynamic_slice_in_dim(self.q, start, length + 1, 0), state
        steps = jnp.clip(start + jnp.arange(length + 1 + ahead), 0, self.q.shape[0] - 1)
        return jnp.take(self.q, steps, axis=0), state


def _checked_force(u, shape, controller):
    """``u`` if it broadcasts to the batch-last force shape ``(4, B)`` without adding axes, else a
    ``ValueError`` naming the controller (at trace time, before anything runs)."""
    try:
        fits = len(np.shape(u)) <= len(shape) and np.broadcast_shapes(np.shape(u), shape) == tuple(shape)
    except ValueError:
        fits = False
    if not fits:
        raise ValueError(f"{type(controller).__name__}.update returned forces of shape {np.shape(u)}; allowed: "
                         f"(4, B) = {shape}, one force [N] per corner and car (batch-last: a field of own shape "
                         f"(4,) is (4, B) inside update)")
    return u


def rollout(vehicle: VehicleParams, controller: Controller, road, dt: float, x0: CarState, *,
            n_sub: int = 1, observe: Callable[[Sample], Any] | None = None,
            accumulate: tuple[Callable, Callable] | None = None, checkpoint_every: int | None = None,
            chunk_steps: int | None = None, truncate: bool = False, controller_state0: Any = None,
            force0: jax.Array | None = None, t0: float | jax.Array = 0.0) -> tuple:
    """The engine, in the batch-last layout. Most users want :func:`jaxsusp.simulate`.

    Every control period is rematerialised in the backward pass (only its carry is kept).

    Args:
      vehicle: the plant's parameters, leaves batch last (a batch axis of size B or 1 behind the
        leaf's own axes).
      controller: the controller, prepared (``controller.prepare()``), leaves batch last like
        ``vehicle``'s.
      road: road samples (T, 4, B) (B = 1 broadcasts) every ``dt``, or a road source generating
        them inside the rollout (:class:`jaxsusp.road.ISO8608Stream`: ``n_steps``,
        ``init(dtype)``, ``first(dtype)``, ``chunk(state, start, length) -> (q (length+1, 4, B),
        state)``). For a controller with a road preview the source also draws ``ahead`` samples
        beyond each chunk (``init(dtype, ahead=)``, ``chunk(..., ahead=)``) and carries the road's
        ``speed``, ``wheelbase`` and ``keys`` (:class:`ArrayRoad` for samples).
      dt: integration step [s] (static).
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

    Returns:
      ``(x_final, u_last, controller_state, acc, ys)``: the state after the last step
      (:class:`~jaxsusp.model.CarState`, blocks (n, B)), the last command (4, B) [N], the
      controller's state, the accumulator (``()`` without ``accumulate``) and the observations
      (``observe``'s outputs stacked along a leading time axis of T samples; ``()`` without
      ``observe``).

    Raises:
      ValueError: the road's steps are not a whole number of control periods of ``n_sub`` steps,
        or the chunk length is not a whole number of control periods; a controller's road preview
        on a road without a speed (or keys, for its noise), or wheelbase preview on a road of the
        independent layout.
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

    # a controller's road preview: the road drawn `ahead` samples beyond every chunk, the window of
    # its coming heights cut out at every control instant (engine/preview.py)
    preview = preview_window.preview_of(controller)
    ahead = n_sub * preview.samples if preview else 0
    mask = keys = None
    if preview:
        if getattr(source, "speed", None) is None:
            raise ValueError(f"{type(controller).__name__}.preview needs the road's speed: pass the road as "
                             f"ArrayRoad(q, speed=...) [m/s] (simulate and simulate_metrics take speed=...)")
        if preview.wheelbase and getattr(source, "layout", "delayed") != "delayed":
            raise ValueError(f"{type(controller).__name__}.preview.wheelbase = True on a road of layout "
                             f"{source.layout!r}; allowed: wheelbase preview on layout='delayed'")
        wheelbase = source.wheelbase if source.wheelbase is not None else vehicle.a + vehicle.b
        mask = preview_window.known(preview, source.speed, wheelbase, dt, n_sub, dtype)
        if preview.noise > 0:
            keys = source.keys
            if keys is None:
                raise ValueError(f"{type(controller).__name__}.preview.noise > 0 needs the road's keys: pass "
                                 f"ArrayRoad(q, keys=...) (simulate and simulate_metrics take preview_key=...)")
    rstate0 = source.init(dtype, ahead=ahead) if ahead else source.init(dtype)

    def previewed(q_ext, start, length: int):
        """The function of a control instant's step that cuts its preview out of a chunk's samples."""
        noise = preview_window.chunk_noise(keys, start, length + 1 + ahead, dtype) if keys is not None else None
        shape = (preview.samples,) + x0.wheel.shape
        return lambda k: jnp.broadcast_to(preview_window.window(q_ext, noise, mask, k - start, preview, n_sub),
                                          shape)

    q_first = jnp.broadcast_to(source.first(dtype), x0.wheel.shape[:1] + source.first(dtype).shape[1:])
    t0 = jnp.asarray(t0, dtype)
    obs0 = Observation(t0, x0, q_first, dt * n_sub)
    if preview and controller_state0 is None:
        zero = jnp.zeros((), jnp.int32)
        obs0 = obs0._replace(preview=previewed(source.chunk(rstate0, zero, 0, ahead=ahead)[0], zero, 0)(zero))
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

    def control_period(seen=None):
        """One control period's step; ``seen(k)`` is the preview at step ``k`` (None: no preview)."""

        # per-period remat: the backward pass keeps only the carry of each control period and
        # recomputes the period (controller and integration) from it, faster and smaller than storing
        # the controller's residuals (docs/performance.md). prevent_cse=False: inside a scan the CSE
        # barrier is not needed and costs time.
        @functools.partial(jax.checkpoint, prevent_cse=False)
        def period(carry, xs):
            x, _, fa, cstate, acc = carry
            k, q0, q1 = xs
            obs = Observation(t0 + k[0].astype(dtype) * dt, x, q0[0], dt * n_sub)
            if seen is not None:
                obs = obs._replace(preview=seen(k[0]))
            u, cstate = controller.update(cstate, obs)
            u = jnp.broadcast_to(_checked_force(u, x.wheel.shape, controller), x.wheel.shape).astype(dtype)
            if n_sub == 1:  # no inner loop: a loop's per-iteration overhead shows at small batch
                (x, u, fa, acc), y = substep((x, u, fa, acc), (k[0], q0[0], q1[0]))
                return (x, u, fa, cstate, acc), jax.tree_util.tree_map(lambda a: a[None], y)
            (x, u, fa, acc), ys = jax.lax.scan(substep, (x, u, fa, acc), (k, q0, q1), length=n_sub)
            return (x, u, fa, cstate, acc), ys

        return period

    def run_chunk(carry, start, length: int):
        x, u, fa, cstate, acc, rstate = carry
        if truncate:   # the metric accumulators keep their gradient; the dynamics' state does not
            x, u, fa, cstate = jax.lax.stop_gradient((x, u, fa, cstate))
        if ahead:
            q, rstate = source.chunk(rstate, start, length, ahead=ahead)     # (length + 1 + ahead, 4, B)
            period = control_period(previewed(q, start, length))
            q = q[:length + 1]
        else:
            q, rstate = source.chunk(rstate, start, length)                  # (length + 1, 4, B)
            period = control_period()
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
    carry = (x0, u0, fa0, cstate0, acc0, rstate0)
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
    """Steps per chunk of :func:`rollout` (a road source is generated one chunk at a time).

    Args:
      n_steps: integration steps of the run.
      n_sub: integration steps per control period.
      checkpoint_every: control periods per checkpointed chunk, or None.
      chunk_steps: steps per chunk without checkpointing, or None (the whole run).

    Returns:
      The chunk length in steps (it may exceed ``n_steps``: the run is then one chunk).

    Raises:
      ValueError: the length is not a whole number of control periods of ``n_sub`` steps.
    """
    C = checkpoint_every * n_sub if checkpoint_every else (chunk_steps or n_steps)
    if C % n_sub:
        raise ValueError(f"chunk_steps = {C} must be a multiple of the {n_sub} steps per control period")
    return C


def record(sample: Sample) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """What :func:`jaxsusp.simulate` records at a step: the state (14, B), force (4, B) [N], road
    (4, B) [m] and body accelerations (3, B) (heave [m/s^2], pitch and roll [rad/s^2])."""
    return (sample.x.to_vector(), sample.u, sample.q, sample.dx.body_rate)


def record_lagged(sample: Sample) -> tuple[jax.Array, ...]:
    """:func:`record` and, for a lagging actuator, the controller's command (4, B) [N]."""
    return record(sample) + (sample.command,)
