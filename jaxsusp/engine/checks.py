"""The entry points' checks, made before anything compiles: kinds, shapes, dtypes, finite values,
static options, the time grid, and the sizes a run would take.

Each check raises a ``ValueError`` (a bad value) or ``TypeError`` (a wrong kind of input) whose
message names the parameter and what is allowed; traced values pass unchecked.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import limits
from .._tree import batch_shape_of, dtype_problem, event_ndims
from ..controllers.base import Controller, check_controller
from ..integrate import control_steps, is_traced, real_number, static_error, warmup_problem
from ..model import CarState
from ..params import VehicleParams
from ..road import ISO8608Stream
from ..streaming import bands_problem

__all__ = ["brief", "check_models", "check_finite", "initial_state", "road_array", "validate_inputs",
           "check_periods", "check_metric_options", "batch_shape", "simulate_nbytes", "check_simulate_size",
           "check_stream_chunk"]


def brief(value: Any, n: int = 80) -> str:
    """``repr(value)``, cut to at most ``n`` characters (for error messages).

    Args:
      value: anything.
      n: the longest text returned [characters].

    Returns:
      The representation, its end replaced by ``...`` where it is longer than ``n``.
    """
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def check_models(params: Any, controller: Any) -> None:
    """Check that the plant and the controller are what the engine needs (before their values are checked).

    Args:
      params: should be a :class:`~jaxsusp.params.VehicleParams`.
      controller: should be an instance of a :class:`~jaxsusp.controllers.Controller` subclass.

    Raises:
      TypeError: either is of another kind (a controller class instead of an instance included),
        or a controller field holds something other than arrays.
      ValueError: a controller array whose shape contradicts its field's declared shape.
    """
    if not isinstance(params, VehicleParams):
        raise TypeError(f"params = {brief(params)} must be a jaxsusp.VehicleParams (the plant), e.g. "
                        f"js.VehicleParams.paper() or js.VehicleParams.paper().replace(m=1500.0); "
                        f"got {type(params).__name__}")
    check_controller(controller)


def _check_shapes(q, x0):
    if q.ndim < 2 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (..., T, 4): road heights under the 4 wheels; got {q.shape}")
    if q.shape[-2] < 2:
        raise ValueError(f"q needs at least 2 time samples; got shape {q.shape}")
    if x0 is not None and (np.ndim(x0) < 1 or np.shape(x0)[-1] != 14):
        raise ValueError(f"x0 must have shape (..., 14); got {np.shape(x0)}")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        raise ValueError(f"q must be a floating-point array; got dtype {q.dtype}")


def _all_finite(a) -> bool:
    """One pass over a concrete array: on the host for NumPy and CPU arrays, on the device otherwise
    (no copy of a large road to the host)."""
    if isinstance(a, jax.Array) and any(d.platform != "cpu" for d in a.devices()):
        return bool(jnp.all(jnp.isfinite(a)))
    return bool(np.all(np.isfinite(np.asarray(a))))


def check_finite(name: str, a: Any, what: str) -> None:
    """Refuse NaN/inf in a concrete input array (a traced one passes through).

    Args:
      name: the parameter's name, for the message.
      a: the array (any shape); an integer array passes.
      what: what its values are, for the message (``"road heights [m]"``).

    Raises:
      ValueError: ``a`` holds a non-finite value; the message gives their count and the first's index.
    """
    if is_traced(a) or not jnp.issubdtype(a.dtype, jnp.inexact) or _all_finite(a):
        return
    v = np.asarray(a)
    bad = ~np.isfinite(v)
    where = tuple(int(i) for i in np.unravel_index(int(np.argmax(bad)), v.shape))
    raise ValueError(f"{name} holds {int(bad.sum())} non-finite value(s) (the first, {v[where].item()!r}, at "
                     f"index {where}); allowed: finite {what}")


def initial_state(x0: Any) -> jax.Array | None:
    """The initial state as an array (..., 14).

    Args:
      x0: None, an array (..., 14), a (nested) list or tuple of numbers, or a
        :class:`~jaxsusp.model.CarState` (blocks (3, ...), (4, ...), (3, ...), (4, ...), batch axes last).

    Returns:
      ``x0`` as an array (..., 14) in its own dtype, or None for None.

    Raises:
      ValueError: a CarState's blocks do not fit, ``x0`` is no array, or its dtype is not float32 or float64.
    """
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
            raise ValueError(f"x0 = {brief(x0)} must be an array (..., 14) of initial states (a "
                             f"list of 14 numbers, an array, or a CarState)") from None
    problem = dtype_problem("x0", x0.dtype)
    if problem:
        raise ValueError(problem)
    return x0


def road_array(q: Any, x0: jax.Array | None) -> jax.Array:
    """The road samples as a float32/float64 array, checked (shape, dtype, finite values).

    Args:
      q: road heights under the four wheels [m], (..., T, 4) with T >= 2; integers are converted to
        the default float dtype.
      x0: the initial state (..., 14) from :func:`initial_state`, or None (its shape is checked too).

    Returns:
      ``q`` as a float32 or float64 array (..., T, 4) [m].

    Raises:
      TypeError: ``q`` is a road stream or no array.
      ValueError: a wrong shape or dtype, or a non-finite value.
    """
    if isinstance(q, ISO8608Stream):
        raise TypeError("simulate needs sampled roads: q must be an array (..., T, 4) of road heights; "
                        "got an ISO8608Stream, a road generated inside the rollout, which only "
                        "simulate_metrics takes. Sample the same roads with js.road.iso8608(key, "
                        "road_class, speed, duration, dt) (jax.vmap over the keys for a batch), or "
                        "pass the stream to js.simulate_metrics")
    try:
        q = jnp.asarray(q)
    except (TypeError, ValueError):
        raise TypeError(f"q = {brief(q)} must be an array (..., T, 4) of road heights [m]") from None
    problem = dtype_problem("q", q.dtype)
    if problem:
        raise ValueError(problem)
    if q.dtype == jnp.bool_:
        raise ValueError("q has dtype bool; allowed: road heights [m] as float32 or float64 numbers")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    _check_shapes(q, x0)
    check_finite("q", q, "road heights [m]")
    return q


def validate_inputs(params: VehicleParams, controller: Controller, dt: float, control_dt: float | None,
                    fn: str = "simulate", **counts: int | None) -> tuple[int, dict[str, int | None]]:
    """Every public entry point's checks of the step, the models' values and the counts.

    Args:
      params: the plant (:func:`check_models` passed).
      controller: the controller (:func:`check_models` passed).
      dt: integration step [s], a static number.
      control_dt: control period [s], a whole multiple of ``dt``, or None (``dt``).
      fn: the entry point's name, for the messages about traced values.
      **counts: static counts by name (``checkpoint_every``, ``chunk_steps``): positive integers or None.

    Returns:
      ``(n_sub, counts)``: integration steps per control period and the counts as ints or None.

    Raises:
      ValueError: a traced static argument, a bad ``dt``, ``control_dt`` or count, or a parameter
        out of range (:class:`jaxsusp.limits.LimitError` for a ``dt`` below
        :data:`jaxsusp.limits.DT_MIN`).
    """
    for name, value in (("dt", dt), ("control_dt", control_dt), *counts.items()):
        if is_traced(value):
            raise static_error(name, fn)
    if (dt_value := real_number(dt)) is None:   # None would mean "skip the dt checks" to validate()
        raise ValueError(f"dt = {dt!r} must be a positive finite number of seconds")
    dt = limits.check_dt(dt_value)
    params.validate(dt)
    out = {}
    for name, value in counts.items():
        if value is not None and (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer))
                                  or value < 1):
            raise ValueError(f"{name} = {value!r} must be a positive integer or None")
        out[name] = None if value is None else int(value)
    return control_steps(dt, control_dt), out


def check_periods(n_steps: int, n_sub: int, dt: float, control_dt: float | None) -> None:
    """Check that a run of ``n_steps`` steps is a whole number of control periods of ``n_sub`` steps.

    Args:
      n_steps: integration steps of the run (T - 1).
      n_sub: integration steps per control period.
      dt: integration step [s].
      control_dt: control period [s] (for the message).

    Raises:
      ValueError: ``n_sub`` does not divide ``n_steps``.
    """
    if n_steps % n_sub:
        raise ValueError(f"control_dt = {float(control_dt):g} s does not divide the run ({n_steps} steps = "
                         f"{n_steps * float(dt):g} s of dt = {float(dt):g} s) into whole control periods; allowed: "
                         f"a multiple of dt that divides {n_steps * float(dt):g} s")


def check_metric_options(dt: float, n_steps: int, warmup: float, weighted: bool, bands: Any,
                         travel_limit: float | None, force_limit: float | None,
                         truncate: bool) -> tuple[tuple[tuple[float, float], ...], float | None, float | None]:
    """Check the static options of :func:`jaxsusp.simulate_metrics` before anything compiles.

    Args:
      dt: integration step [s].
      n_steps: integration steps of the run.
      warmup: time left out of the metrics [s], a static number.
      weighted: include the ISO 2631-1 weighted RMS and VDV, a static bool.
      bands: (f_lo, f_hi) pairs [Hz], static numbers with ``0 <= f_lo < f_hi < 1/(2 dt)``.
      travel_limit: suspension travel limit [m] (> 0, finite) or None.
      force_limit: actuator force limit [N] (> 0, finite) or None.
      truncate: truncated backpropagation through time, a static bool.

    Returns:
      ``(bands, travel_limit, force_limit)`` as the hashable floats the compiled program takes.

    Raises:
      ValueError: a traced option or a value out of range.
      TypeError: ``weighted`` or ``truncate`` is not a bool.
    """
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
        raise ValueError(problem if problem.startswith("bands") else f"bands = {brief(bands)}: {problem}")
    values = []
    for name, value, unit in (("travel_limit", travel_limit, "m"), ("force_limit", force_limit, "N")):
        v = real_number(value)
        if value is not None and (v is None or not (math.isfinite(v) and v > 0)):
            raise ValueError(f"{name} = {value!r} must be a positive finite number [{unit}] or None; "
                             f"allowed: 0 < {name} < inf")
        values.append(v)
    return tuple((float(lo), float(hi)) for lo, hi in bands), values[0], values[1]


def batch_shape(params: VehicleParams, controller: Controller, q: jax.Array,
                x0: jax.Array | None) -> tuple[int, ...]:
    """The broadcast batch shape of the inputs of :func:`jaxsusp.simulate` (from their shapes only).

    Args:
      params: the plant, leaves with leading batch axes or none.
      controller: the controller, leaves like ``params``'.
      q: road samples (..., T, 4).
      x0: initial states (..., 14) or None.

    Returns:
      The batch shape the four broadcast to.

    Raises:
      ValueError: they do not broadcast; the message names each input's batch shape.
    """
    return batch_shape_of((params, event_ndims(params)), (controller, event_ndims(controller)), (q, 2),
                          *([(x0, 1)] if x0 is not None else []), names=("params", "controller", "q", "x0"))


#: Values per car and sample that :func:`jaxsusp.simulate` holds at its peak, beyond the
#: trajectory's own channels counted twice (the engine's outputs and the Trajectory assembled from
#: them): the engine's working set and the road in the batch-last layout.
_SIMULATE_EXTRA_CHANNELS = 30


def _trajectory_channels(lag: bool) -> int:
    """Values per car and sample in a :class:`~jaxsusp.simulate.Trajectory`: the state (14), forces
    (4), road (4), body accelerations (3), deflections, their rates and the tyres' (4 each), and
    with a lagging actuator (``lag``) the commands (4)."""
    return 14 + 4 + 4 + 3 + 4 + 4 + 4 + (4 if lag else 0)


def simulate_nbytes(batch_size: int, n_samples: int, dtype: Any, lag: bool = False) -> float:
    """Estimated peak memory of :func:`jaxsusp.simulate`.

    Args:
      batch_size: cars simulated at once.
      n_samples: samples of the road, T.
      dtype: the road's float dtype.
      lag: a lagging actuator, whose commands are stored too.

    Returns:
      The estimate [bytes].
    """
    channels = 2 * _trajectory_channels(lag) + _SIMULATE_EXTRA_CHANNELS
    return float(batch_size) * float(n_samples) * channels * jnp.dtype(dtype).itemsize


def check_simulate_size(batch: tuple[int, ...], n_samples: int, dtype: Any, lag: bool, allow_long: bool) -> None:
    """Refuse a :func:`jaxsusp.simulate` call too large for the machine, before anything compiles.

    Args:
      batch: the batch shape.
      n_samples: samples of the road, T.
      dtype: the road's float dtype.
      lag: a lagging actuator (its commands are stored too).
      allow_long: accept work beyond :data:`jaxsusp.limits.MAX_CAR_STEPS`.

    Raises:
      jaxsusp.limits.LimitError: the trajectory would not fit the machine's memory, or the work
        exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS` without ``allow_long``.
    """
    size = int(math.prod(batch))
    limits.check_work(size * (n_samples - 1), "q", allow_long=allow_long)
    limits.check_memory(simulate_nbytes(size, n_samples, dtype, lag),
                        f"the trajectory of {size} car(s) x {n_samples} samples", "q",
                        advice="simulate fewer cars or a shorter road at once (continue_from continues a run "
                               "in segments), or use simulate_metrics, whose memory does not grow with the road")


#: Bytes per sample, wheel and car of a road stream's chunk on the XLA engine, as (itemsizes,
#: bytes): the float32 noise, its cast, the tracks and wheel heights, and the rollout's two shifted
#: views of them.
_STREAM_CHUNK_BYTES_PER_ITEM = (5, 8)


def check_stream_chunk(length: int, cars: int, n_tracks: int, dtype: Any) -> None:
    """Refuse a road-stream chunk whose working set on the XLA engine would not fit the memory.

    Args:
      length: steps per chunk.
      cars: cars of the stream.
      n_tracks: the stream's independent tracks.
      dtype: the stream's float dtype.

    Raises:
      jaxsusp.limits.LimitError: the chunk would not fit the machine's memory.
    """
    per = _STREAM_CHUNK_BYTES_PER_ITEM[0] * jnp.dtype(dtype).itemsize + _STREAM_CHUNK_BYTES_PER_ITEM[1]
    limits.check_memory(float(length + 1) * cars * max(n_tracks, 4) * per,
                        f"a road chunk of {length} steps x {cars} cars", "chunk_steps",
                        advice="pass a smaller chunk_steps (the stream is drawn that many steps at a time)")
