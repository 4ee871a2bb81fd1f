"""The two entry points of the rollout engine: :func:`simulate` and :func:`simulate_metrics`.

:func:`simulate` integrates the nonlinear car (:func:`jaxsusp.model.state_derivative`) with fixed-step
RK4 inside ``lax.scan`` (:func:`jaxsusp.engine.scan.rollout`), the road linearly interpolated between
its samples, and a controller that runs every ``control_dt`` with its force held in between
(zero-order hold).

Batching: ``q`` may carry leading batch axes, and so may any leaf of the vehicle or controller
parameters (axes in front of the leaf's own axes). The batch is run in the batch-last layout
(``state (14, B)``), the fast way on every backend. ``jax.vmap(simulate, in_axes=...)`` works too,
for anything the leading-axes convention cannot express, but runs the slower batch-first layout.

The engine's parts live in :mod:`jaxsusp.engine`; this module re-exports the names other code
imports from here (:class:`Trajectory`, :func:`rollout`, :class:`Sample`, :class:`ArrayRoad`,
:func:`chunk_length`, :func:`batch_sharded`, :func:`simulate_nbytes`).
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._compile import jit
from ._tree import event_ndims, to_batch_last, tree_cast
from .controllers.base import Controller
from . import limits, native
from .engine.batching import batch_setup, batch_sharded, gather, prepare_controller, time_major
from .engine.checks import batch_shape, check_finite, check_metric_options, check_models, check_periods, \
    check_simulate_size, check_stream_chunk, initial_state, road_array, simulate_nbytes, validate_inputs
from .engine.continuation import continuation
from .engine.preview import check_preview, noise_keys
from .engine.scan import ArrayRoad, Sample, chunk_length, record, record_lagged, rollout
from .engine.result import Metrics
from .engine.select import NativeRoad, native_engine
from .engine.trajectory import Trajectory
from .integrate import control_steps, warmup_steps
from .metrics import DIVERGENCE_DEFLECTION, within_bounds
from .model import CarState, suspension_deflection
from .params import VehicleParams
from .road import ISO8608Stream
from .streaming import streaming_summary

__all__ = ["Trajectory", "simulate", "simulate_metrics", "rollout", "Sample", "ArrayRoad", "chunk_length",
           "control_steps", "batch_sharded", "simulate_nbytes"]


def simulate(params: VehicleParams, controller: Controller, q: ArrayLike, dt: float,
             x0: ArrayLike | CarState | None = None, *,
             control_dt: float | None = None, checkpoint_every: int | None = None,
             continue_from: Trajectory | None = None, allow_long: bool = False, speed: ArrayLike | None = None,
             preview_key: ArrayLike | None = None) -> Trajectory:
    """Simulate the car under ``controller`` over the road ``q``.

    Works under ``jax.jit``, ``jax.grad`` and ``jax.vmap`` (``dt``, ``control_dt`` and
    ``checkpoint_every`` static). Concrete inputs are validated before anything is compiled;
    traced values pass unchecked.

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
        update at that time) takes the place of ``continue_from``'s last (the command held). A
        controller's road preview sees no further than a segment's last sample (the road held
        there), so its segments equal the run in one piece only up to a horizon before each end.
      allow_long: accept a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` cars x steps (the
        memory check stays).
      speed: the road's speed [m/s], a scalar or one per car (the batch shape): needed by a
        controller with a road preview (:class:`~jaxsusp.controllers.Preview`), which it converts
        the look-ahead and the wheelbase ``a + b`` to samples with; unused otherwise.
      preview_key: a ``jax.random`` key for a preview's measurement noise: car ``b`` of the
        (flattened) batch draws from ``fold_in(preview_key, b)``; unused otherwise.

    Returns:
      :class:`Trajectory` with N = T samples at ``t = k dt`` (from the continued run's last time).
      A car that left the model's range is flagged in ``diverged`` and ``diverged_step``, and a
      ``RuntimeWarning`` names the first such step and its time (where the result is concrete).

    Raises:
      jaxsusp.limits.LimitError: (a ``ValueError``) before anything compiles, where ``dt`` is below
        :data:`jaxsusp.limits.DT_MIN`, the trajectory would not fit the machine's memory, or the
        work exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS` without ``allow_long``.
      ValueError: a bad value (NaN/inf in ``q`` or ``x0`` included), named with its allowed range.
      TypeError: an input of the wrong kind.
    """
    check_models(params, controller)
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
    x0 = initial_state(x0)
    q = road_array(q, x0)
    n_sub, counts = validate_inputs(params, controller, dt, control_dt, checkpoint_every=checkpoint_every)
    check_periods(q.shape[-2] - 1, n_sub, dt, control_dt)
    checkpoint_every = counts["checkpoint_every"]
    if x0 is not None:
        check_finite("x0", x0, "initial states")
    check_simulate_size(batch_shape(params, controller, q, x0), q.shape[-2], q.dtype,
                         params.actuator_tau is not None, bool(allow_long))
    preview = check_preview(controller, q, speed, preview_key)
    batch, p_bl, c_bl, q_bl, x0_bl = batch_setup(params, controller, q, x0)
    if preview:
        q_bl = _preview_road(q_bl, batch, speed, preview_key if preview.noise > 0 else None)
    resume = continuation(continue_from, c_bl, p_bl, batch, q.dtype) if continue_from is not None else {}
    c_bl = prepare_controller(c_bl)
    out = _simulate_batch_last(p_bl, c_bl, q_bl, x0_bl, dt=float(dt), n_sub=n_sub,
                               checkpoint_every=checkpoint_every, **resume)
    x, u, qq, acc, d, v, command, cstate, diverged, diverged_step = out
    n = q.shape[-2]
    u = time_major(u, batch)
    t0 = continue_from.t[-1] if continue_from is not None else 0.0
    traj = Trajectory(
        t=t0 + jnp.arange(n, dtype=q.dtype) * dt,
        x=time_major(x, batch),
        u=u, command=u if command is None else time_major(command, batch), q=time_major(qq, batch),
        body_accel=time_major(acc, batch),
        suspension_deflection=time_major(d, batch), suspension_velocity=time_major(v, batch),
        tyre_deflection=time_major(x[:, 3:7] - qq, batch),
        diverged=gather(diverged, batch), diverged_step=gather(diverged_step, batch),
        controller_state=jax.tree_util.tree_map(lambda a: gather(a, batch), cstate), dt=float(dt))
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


def simulate_metrics(params: VehicleParams, controller: Controller, q: ArrayLike | ISO8608Stream, dt: float,
                     x0: ArrayLike | CarState | None = None, *, warmup: float = 0.0, weighted: bool = True,
                     bands: Sequence[tuple[float, float]] = ((0.0, 5.0), (10.0, 20.0)),
                     control_dt: float | None = None, checkpoint_every: int | None = None,
                     chunk_steps: int | None = None, travel_limit: float | None = None,
                     force_limit: float | None = None, truncate: bool = False, engine: str = "auto",
                     allow_long: bool = False, speed: ArrayLike | None = None,
                     preview_key: ArrayLike | None = None) -> dict[str, jax.Array]:
    """Like :func:`simulate`, but returns only the metrics, accumulated inside the rollout.

    Nothing of the time history is kept, which makes this the fast path for Monte Carlo batches
    and for tuning losses. Validated like :func:`simulate`, every option static. The speed of each
    engine is in [Performance](../performance.md).

    Args:
      params: the plant's :class:`VehicleParams` (leaves may carry leading batch axes).
      controller: a :mod:`jaxsusp.controllers` controller (leaves may carry leading batch axes).
      q: road heights under the four wheels [m], an array (..., T, 4) sampled every ``dt`` (as for
        :func:`simulate`), or a :class:`jaxsusp.road.ISO8608Stream` (B cars' roads generated inside
        the rollout, ``chunk_steps`` at a time: then memory does not grow with the duration at all).
      dt: integration step [s] (static; a stream's own ``dt``).
      x0: initial state (..., 14), as for :func:`simulate`; default rest.
      warmup: time at the start left out of the metrics [s] (static).
      weighted: include the ISO 2631-1 weighted RMS and VDV (static).
      bands: (f_lo, f_hi) pairs [Hz] of band RMS values, ``0 <= f_lo < f_hi < 1/(2 dt)``
        (:func:`jaxsusp.streaming.bands_problem`).
      control_dt: control period [s], a whole multiple of ``dt`` (default ``dt``).
      checkpoint_every: checkpoint the scan every this many control periods, to differentiate
        long rollouts in bounded memory.
      chunk_steps: steps per chunk of the rollout without checkpointing (a road stream is drawn
        that many steps at a time); default the whole run.
      travel_limit: suspension travel limit [m] (> 0, finite) for the smooth excess measure of
        :func:`jaxsusp.streaming.streaming_summary`, or None.
      force_limit: actuator force limit [N] (> 0, finite) for the smooth excess measure, or None.
      truncate: stop gradients at every checkpoint chunk boundary (truncated backpropagation
        through time, see :func:`rollout`).
      engine: ``"auto"`` (default) runs the passive, Skyhook, LQR and PSMC cars with the ideal
        actuator and the two-sided tyre on the CPU through the fused native kernel of
        :mod:`jaxsusp.native`, where the kernel declares every field of the car and of the
        controller (any other case, a user's controller included, runs on XLA; the result's
        ``engine`` says which ran) (the same numbers to rounding; a road stream is drawn by the kernel,
        with normals equal to ``jax.random``'s to float32 rounding), everything else on the XLA
        engine; ``"xla"`` always uses the XLA engine; ``"native"`` requires the kernel and says
        why where it cannot run. On the kernel, reverse-mode derivatives (``jax.grad``) are the
        kernel's own adjoint (``jaxsusp/_native/adjoint.h``, checkpoints every
        ``native.ADJOINT_CHECKPOINT`` samples); forward mode (``jax.jvp``), a differentiated road
        and ``truncate`` use the XLA engine's derivatives, on the road the kernel drives on.
      allow_long: accept a run of more than :data:`jaxsusp.limits.MAX_CAR_STEPS` cars x steps.
      speed: an array road's speed [m/s], for a controller with a road preview (as for
        :func:`simulate`; a road stream carries its own).
      preview_key: an array road's key for a preview's measurement noise (as for :func:`simulate`;
        a road stream draws it from its own keys).

    Returns:
      A :class:`~jaxsusp.engine.result.Metrics` (a dict): the metrics by name, each of the batch
      shape: the keys of :func:`jaxsusp.metrics.summary` plus band RMS values and the divergence
      flags of :func:`jaxsusp.streaming.streaming_summary`; ``["engine"]`` is ``"native"`` or
      ``"xla"``, the engine that ran. A diverged batch element has ``diverged = 1`` and NaN metrics.

    Raises:
      jaxsusp.limits.LimitError: (a ``ValueError``) before anything compiles, where ``dt`` is below
        :data:`jaxsusp.limits.DT_MIN`, the work exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS`
        without ``allow_long``, or, for a road stream on the XLA engine, a chunk of road
        (``chunk_steps``, default the whole run) would not fit the machine's memory.
      ValueError: a bad value, named with its allowed range (``engine="native"`` on a case the
        kernel cannot run included).
      TypeError: an input of the wrong kind.
    """
    check_models(params, controller)
    x0 = initial_state(x0)
    stream = isinstance(q, ISO8608Stream)
    if stream:
        q = q.validate()           # a stream built directly gets iso8608_stream's checks
        dtype = q.gd.dtype
        batch = (q.gd.shape[-1],)
        n_steps = q.n_steps
    else:
        q = road_array(q, x0)
        n_steps = q.shape[-2] - 1
    n_sub, counts = validate_inputs(params, controller, dt, control_dt, "simulate_metrics",
                                    checkpoint_every=checkpoint_every, chunk_steps=chunk_steps)
    checkpoint_every, chunk_steps = counts["checkpoint_every"], counts["chunk_steps"]
    check_periods(n_steps, n_sub, dt, control_dt)
    if stream and abs(q.dt - dt) > 1e-12 * dt:
        raise ValueError(f"dt = {dt:g} s differs from the road stream's dt = {q.dt:g} s")
    bands, travel_limit, force_limit = check_metric_options(dt, n_steps, warmup, weighted, bands,
                                                            travel_limit, force_limit, truncate)
    preview = check_preview(controller, q, speed, preview_key)
    use_native = native_engine(engine, params, controller, q.gd.dtype if stream else q.dtype, q)
    # static: a change of JAXSUSP_NUM_THREADS recompiles
    threads = native.cpu_threads() if use_native else 1
    chunk = chunk_length(n_steps, n_sub, checkpoint_every, chunk_steps)   # the engine's rule, before compiling
    if x0 is not None:
        check_finite("x0", x0, "initial states")
    size = int(math.prod(batch if stream else batch_shape(params, controller, q, x0)))
    limits.check_work(size * n_steps, "q", allow_long=bool(allow_long))
    if stream and not use_native:     # the XLA engine draws the stream one chunk at a time
        check_stream_chunk(min(chunk, n_steps), size, q.n_tracks, dtype)
    if stream:
        full, p_bl, c_bl, _, x0_bl = batch_setup(params, controller, jnp.zeros(batch + (2, 4), dtype), x0)
        if tuple(full) != batch:
            odd = _batched_leaves(batch, params=params, controller=controller)
            if x0 is not None and tuple(np.shape(x0)[:-1]) not in ((), batch):
                odd.append(f"x0 {tuple(np.shape(x0)[:-1])}")
            raise ValueError(f"the road stream generates {batch[0]} cars, but {', '.join(odd) or 'the inputs'} "
                             f"broadcast with them to {tuple(full)}; allowed: batched leaves of shape "
                             f"({batch[0]},) (one value per car of the stream) or none")
        q_bl = tree_cast(q, dtype)
    else:
        batch, p_bl, c_bl, q_bl, x0_bl = batch_setup(params, controller, q, x0, road=not use_native)
        if q_bl is None:    # for the native kernel, the road in the caller's layout: (B, T, 4), no transpose
            q_bl = NativeRoad(q.reshape((-1,) + q.shape[-2:]))
        elif preview:
            q_bl = _preview_road(q_bl, batch, speed, preview_key if preview.noise > 0 else None)
    c_bl = prepare_controller(c_bl)
    out = _metrics_batch_last(p_bl, c_bl, q_bl, x0_bl, dt=float(dt), n_sub=n_sub,
                              checkpoint_every=checkpoint_every, chunk_steps=chunk_steps,
                              warmup=float(warmup), weighted=bool(weighted), bands=bands,
                              travel_limit=travel_limit, force_limit=force_limit, truncate=bool(truncate),
                              use_native=use_native, threads=threads)
    return Metrics({k: gather(v, batch) for k, v in out.items()}, engine="native" if use_native else "xla")


def _preview_road(q_bl, batch: tuple, speed, preview_key) -> ArrayRoad:
    """A batch-last road array with what a controller's preview needs: the speed per car (B or 1,)
    and, for measurement noise, the cars' keys (2, B)."""
    v = jnp.asarray(speed, q_bl.dtype)
    lead = tuple(np.shape(v))
    try:
        np.broadcast_shapes(lead, tuple(batch))
        if len(lead) > len(batch) or np.broadcast_shapes(lead, tuple(batch)) != tuple(batch):
            raise ValueError
    except ValueError:
        raise ValueError(f"speed has shape {lead}; allowed: a scalar [m/s] or one speed per car, an array that "
                         f"broadcasts to the batch shape {tuple(batch)}") from None
    v = to_batch_last(v, 0, batch) if lead else v[None]
    size = int(math.prod(batch))
    keys = None if preview_key is None else noise_keys(preview_key, size)
    return ArrayRoad(q_bl, speed=v, keys=keys)


def _batched_leaves(batch: tuple, **inputs) -> list[str]:
    """``"name.path (shape)"`` of every input leaf whose batch axes are not ``batch`` or none."""
    out = []
    for name, tree in inputs.items():
        if tree is None:
            continue
        nds = event_ndims(tree)
        for (path, leaf), nd in zip(jax.tree_util.tree_leaves_with_path(tree), jax.tree_util.tree_leaves(nds)):
            lead = tuple(np.shape(leaf)[:np.ndim(leaf) - nd])
            if lead not in ((), tuple(batch)):
                out.append(f"{name}{jax.tree_util.keystr(path)} {lead}")
    return out


@functools.partial(jit, static_argnames=("dt", "n_sub", "checkpoint_every", "chunk_steps", "warmup",
                                         "weighted", "bands", "travel_limit", "force_limit", "truncate",
                                         "use_native", "threads"))
def _metrics_batch_last(params, controller, q, x0, *, dt, n_sub, checkpoint_every, chunk_steps, warmup,
                        weighted, bands, travel_limit, force_limit, truncate, use_native, threads=1):
    """:func:`simulate_metrics`' compiled program: the metrics of a checked, batch-last problem."""
    B = x0.body.shape[-1]
    n_steps = q.n_steps if isinstance(q, (ISO8608Stream, ArrayRoad)) else q.q.shape[1] - 1 \
        if isinstance(q, NativeRoad) else q.shape[0] - 1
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
        if isinstance(q, NativeRoad):
            q = jnp.moveaxis(q.q, 0, -1)               # (B, T, 4) -> the engine's (T, 4, B)
        return batch_sharded(on_xla, B, params, controller, q, x0)

    if not use_native:
        return on_xla_sharded(params, controller, q, x0)

    def on_native(adjoint):    # the kernel's call, its derivative the kernel's adjoint or none (a
        # closure, not a keyword: custom_jvp would trace a keyword's default as a primal)
        def call(params, controller, q, x0):
            road = q.q if isinstance(q, NativeRoad) else q
            return summary(params)[2](native.rollout_statistics(
                params, controller, road, dt, x0, n_sub=n_sub, k0=warmup_steps(warmup, dt), weighted=weighted,
                bands=bands, travel_limit=travel_limit, force_limit=force_limit,
                batch_first=isinstance(q, NativeRoad), threads=threads, adjoint=adjoint))
        return call

    # one call over the whole batch, the kernel's threads sharing it (road samples are read in the
    # caller's layout, a road stream is drawn by the kernel); reverse-mode derivatives by the
    # kernel's adjoint (truncated backpropagation is the XLA engine's own); forward mode the sharded
    # XLA engine's
    def drawn(q):                  # a stream's samples as the kernel draws them, batch last
        return native.road_samples(q, q.gd.dtype, threads) if isinstance(q, ISO8608Stream) else q

    return native.with_derivatives(on_native(False), None if truncate else on_native(True),
                                   on_xla_sharded, drawn)(params, controller, q, x0)



@functools.partial(jit, static_argnames=("dt", "n_sub", "checkpoint_every"))
def _simulate_batch_last(params, controller, q, x0, controller_state0=None, force0=None, t0=0.0, *, dt, n_sub,
                         checkpoint_every):
    """:func:`simulate`'s compiled program: the batch-last histories, sharded over the devices."""
    run = functools.partial(_simulate_local, dt=dt, n_sub=n_sub, checkpoint_every=checkpoint_every)
    return batch_sharded(run, x0.body.shape[-1], params, controller, q, x0, controller_state0, force0, t0)


def _simulate_local(params, controller, q, x0, controller_state0, force0, t0, *, dt, n_sub, checkpoint_every):
    """One device's share of :func:`_simulate_batch_last`: the recorded rollout and its deflections and flags."""
    lag = params.actuator_tau is not None      # else the command is the force: not stored twice
    _, _, cstate, _, ys = rollout(params, controller, q, dt, x0, n_sub=n_sub,
                                  observe=record_lagged if lag else record,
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

