"""Road height under the four wheels: ISO 8608 random roads, events, measured profiles.

Every generator returns an array ``q`` of shape ``(T, 4)``: the road height [m, positive up] under
the wheels FL, FR, RL, RR (corners 1 front-left, 2 front-right, 3 rear-left, 4 rear-right), sampled
at ``t_k = k * dt`` [s] for ``k = 0 .. T-1`` with ``T = round(duration / dt) + 1`` (both ends
included, see :func:`time_grid`). The random roads (:func:`iso8608`, :func:`iso8608_stream`) take
only a whole number of steps, as the command line and the sweeps do; the deterministic events and
measured profiles, whose duration is often ``distance / speed``, round it to one and refuse a
duration more than 0.1 % from one.

Sizes are refused before anything is allocated (:mod:`jaxsusp.limits`): a step ``dt`` below
:data:`jaxsusp.limits.DT_MIN`, a concrete speed outside :data:`~jaxsusp.limits.SPEED_MIN` -
:data:`~jaxsusp.limits.SPEED_MAX`, and a road whose samples and working set would not fit the
machine's memory (:class:`jaxsusp.limits.LimitError`, a ``ValueError`` naming the parameter).

Geometry (one convention everywhere, in :func:`wheel_positions`): the car drives in a straight
line at constant speed ``v`` [m/s]. Distance ``s`` [m] is measured along the road from the point
where the front axle stands at ``t = 0``, so the front wheels are at ``s = v t`` and the rear
wheels at ``s = v t - L`` (``L`` the wheelbase ``a + b`` [m]): the rear wheels meet every feature of
their track ``L / v`` seconds after the front wheels. Each side of the car runs on its own track
(left: FL and RL, right: FR and RR). Unless a profile says otherwise the road is flat (``q = 0``) at
``s < 0``: the car stands on a flat patch at ``t = 0``, so every simulation can start from static
equilibrium.

Everything here is pure JAX (``jit``/``vmap`` friendly, no global state, no I/O); randomness comes
only from explicit ``jax.random`` keys (same key, same road). Values that fix array shapes
(``duration``, ``dt``, ``layout``, ``sides``) are static Python values; speeds, heights and the
road roughness may be traced. Static arguments, and traced-capable ones when they are concrete,
are validated with ``ValueError`` messages that name the parameter and the allowed range.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import limits
from ._tree import FLOAT_DTYPES, float_dtype
# the road classes (Gd(n0) [m^3] by letter, the classes' geometric means) and wheel layouts, defined
# where the command line reads them without importing JAX
from .config import ISO8608_CLASSES, LAYOUTS
from .integrate import check_count

__all__ = [
    "ISO8608_CLASSES",
    "LAYOUTS",
    "SIDES",
    "gd_n0",
    "ou_parameters",
    "time_grid",
    "wheel_positions",
    "iso8608",
    "iso8608_nbytes",
    "bump",
    "pothole",
    "step",
    "sine_sweep",
    "from_profile",
    "ISO8608Stream",
    "iso8608_stream",
    "stream_history",
    "NOISE_BLOCK",
    "track_noise",
]

#: Which tracks carry a deterministic event.
SIDES = ("both", "left", "right")

# Column layout, the single place that says which wheel is where: wheel i (FL, FR, RL, RR) runs
# on track _TRACK_OF_WHEEL[i] (0 left, 1 right) and sits _REAR_OF_WHEEL[i] wheelbases behind the
# front axle.
_TRACK_OF_WHEEL = (0, 1, 0, 1)
_REAR_OF_WHEEL = (0.0, 0.0, 1.0, 1.0)
_TRACKS_OF_SIDE = {"both": (True, True), "left": (True, False), "right": (False, True)}


# ----------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------


def _concrete(x):
    """Numpy value of ``x``, or ``None`` when it is a tracer (then it cannot be checked)."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def _check_scalar(name: str, x, *, positive: bool = False, nonnegative: bool = False,
                  unit: str = "", n_cars: int | None = None) -> None:
    """Check a scalar argument that may be traced: skipped for tracers, ``ValueError`` otherwise.

    With ``n_cars`` (the road stream of that many cars) the value may also be one per car, shape
    ``(n_cars,)``, and every element is checked.
    """
    value = _concrete(x)
    if value is None:
        return
    if n_cars is None and value.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got an array of shape {value.shape} "
                         f"(use jax.vmap for several values)")
    if n_cars is not None and value.ndim != 0 and value.shape not in ((n_cars,), (1,)):
        raise ValueError(f"{name} has shape {value.shape}; allowed: a scalar or one value per key, "
                         f"shape ({n_cars},)")
    if value.dtype.kind not in "iuf":
        raise ValueError(f"{name} = {x!r} must be a real number")
    flat = np.ravel(value).astype(np.float64)
    for bad, rule in ((~np.isfinite(flat), "finite"), (positive and ~(flat > 0), "> 0"),
                      (nonnegative and ~(flat >= 0), ">= 0")):
        if np.any(bad):
            i = int(np.argmax(bad))
            where, v = (f"{name}[{i}]" if value.ndim else name), flat[i]
            shown = repr(float(v)) if rule == "finite" else f"{v:g}{unit}"
            raise ValueError(f"{where} = {shown} must be {rule}")


def _static_positive(name: str, x, unit: str) -> float:
    """A static, finite, positive Python number (it fixes array shapes, so it cannot be traced)."""
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{name} must be a static Python number (it fixes the number of samples); "
                         f"mark it static under jax.jit (static_argnames)")
    value = np.asarray(x)
    if value.ndim != 0 or value.dtype.kind not in "iuf":
        raise ValueError(f"{name} = {x!r} must be a real scalar > 0 [{unit}]")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} = {v!r} must be a finite number > 0 [{unit}]")
    return v


def _step(name: str, dt) -> float:
    """A static step [s]: finite, positive and at least :data:`jaxsusp.limits.DT_MIN`."""
    return limits.check_dt(_static_positive(name, dt, "s"), name)


def _choice(name: str, value, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} = {value!r} is not allowed; allowed: "
                         + ", ".join(repr(a) for a in allowed))
    return value


def _float_dtype(dtype):
    """The requested floating dtype, or JAX's default float (float64 when x64 is enabled)."""
    return float_dtype(dtype)


# ----------------------------------------------------------------------------------------------
# Road roughness (ISO 8608) and the Ornstein-Uhlenbeck track
# ----------------------------------------------------------------------------------------------


def gd_n0(road_class) -> float:
    """Displacement PSD coefficient ``Gd(n0)`` [m^3] of an ISO 8608 road.

    ``road_class`` is a class letter ``'A'`` .. ``'H'`` (case-insensitive; the geometric mean of the
    class, see :data:`ISO8608_CLASSES`) or a positive finite ``Gd(n0)`` in m^3 given directly.
    A traced value is passed through unchecked (so the roughness can be vmapped or differentiated).

    Args:
      road_class: a class letter ``'A'`` .. ``'H'`` or ``Gd(n0)`` [m^3], a scalar (may be traced).

    Returns:
      ``Gd(n0)`` [m^3] (``road_class`` itself where it is traced).

    Raises:
      ValueError: an unknown class letter, or a value that is not a positive finite scalar.
    """
    allowed = ("allowed: a class letter " + "/".join(ISO8608_CLASSES)
               + " or a positive Gd(n0) in m^3")
    if isinstance(road_class, str):
        key = road_class.strip().upper()
        if key not in ISO8608_CLASSES:
            raise ValueError(f"road_class = {road_class!r} is not an ISO 8608 class; {allowed}")
        return ISO8608_CLASSES[key]
    if isinstance(road_class, jax.core.Tracer):
        return road_class
    value = np.asarray(road_class)
    if value.ndim != 0 or value.dtype.kind not in "iuf":
        raise ValueError(f"road_class = {road_class!r} is not valid; {allowed}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"road_class = {v!r} is not valid; {allowed}")
    return v


def ou_parameters(road_class, *, n0: float = 0.1, f0: float = 0.01):
    """Parameters ``(alpha, sigma)`` of one road track as an Ornstein-Uhlenbeck process in distance.

    The track height ``q(s)`` [m] against distance ``s`` [m] obeys the article's first-order filter
    (eq. 17) written in space::

        dq/ds = -alpha * q + sigma * w(s),        alpha = 2 pi f0  [rad/m]

    with ``w`` unit two-sided white noise in distance, ``E[w(s) w(s')] = delta(s - s')``
    [m^-1/2]. ``f0`` [cycles/m] is the spatial cut-off, ``n0`` [cycles/m] the ISO reference
    spatial frequency.

    Derivation of ``sigma`` [m^1/2]. The filter is ``H(n) = sigma / (i 2 pi n + alpha)``; ``w`` has
    two-sided PSD 1 in spatial frequency ``n`` [cycles/m], so ``q`` has two-sided PSD
    ``sigma^2 / ((2 pi n)^2 + alpha^2)`` and one-sided PSD (twice that, ``n >= 0``)::

        Gd_model(n) = 2 sigma^2 / ((2 pi n)^2 + alpha^2)  ->  sigma^2 / (2 pi^2 n^2)  for n >> f0.

    ISO 8608 (waviness 2) asks for ``Gd(n) = Gd(n0) (n / n0)^-2 = Gd(n0) n0^2 / n^2``; equating::

        sigma^2 = 2 pi^2 n0^2 Gd(n0)   =>   sigma = 2 pi n0 sqrt(Gd(n0) / 2) = pi n0 sqrt(2 Gd(n0)).

    (Driven by one-sided-normalised noise the constant would be ``2 pi n0 sqrt(Gd(n0))``, the
    article's; that is the factor sqrt(2).) The stationary variance is ``sigma^2 / (2 alpha) =
    pi n0^2 Gd(n0) / (2 f0)`` (class C: 4.0e-4 m^2, a standard deviation of 2.0 cm).

    In time, with ``s = v t``: white noise in distance seen at speed ``v`` is ``w(v t) =
    w_t(t) / sqrt(v)`` (``w_t`` unit white noise in time), so ``dq/dt = -2 pi f0 v q + sigma sqrt(v)
    w_t(t)``. The article's eq. 17 gain ``2 pi n0 sqrt(Gq(n0)) v`` has ``v`` where ``sqrt(v)``
    belongs; its spectrum would scale with ``v^2`` instead of the ``v`` of its own eq. 14.

    Args:
      road_class: a class letter ``'A'`` .. ``'H'`` or ``Gd(n0)`` [m^3] (see :func:`gd_n0`).
      n0: ISO reference spatial frequency [cycles/m], > 0.
      f0: spatial cut-off [cycles/m], > 0.

    Returns:
      ``(alpha, sigma)``: the decay rate ``alpha = 2 pi f0`` [rad/m] and the noise gain ``sigma``
      [m^1/2].

    Raises:
      ValueError: an invalid ``road_class``, or ``n0`` or ``f0`` not positive and finite.
    """
    gd = gd_n0(road_class)
    _check_scalar("n0", n0, positive=True, unit=" cycles/m")
    _check_scalar("f0", f0, positive=True, unit=" cycles/m")
    return _ou_coefficients(gd, n0, f0)


def _ou_coefficients(gd, n0, f0):
    """``(alpha, sigma)`` of :func:`ou_parameters` for validated (possibly batched) values."""
    return 2.0 * math.pi * f0, 2.0 * math.pi * n0 * (gd / 2.0) ** 0.5


#: The road noise is drawn in blocks of this many samples, block ``j`` from ``fold_in(key, j)``:
#: the same increments come out whether a road is drawn at once (:func:`iso8608`) or chunk by chunk
#: inside a rollout (:class:`ISO8608Stream`), for any chunk length.
NOISE_BLOCK = 128


def track_noise(key, start, length: int, n_tracks: int, dtype):
    """Standard normal increments ``xi[start : start + length]`` of ``n_tracks`` tracks, (length, n).

    ``start`` may be traced; ``length`` is static. Always drawn in float32, then cast: the same key
    gives the same road in float32 and float64 (jax.random draws different numbers per dtype).

    Args:
      key: a ``jax.random`` key, the road's.
      start: index of the first increment, an integer scalar (may be traced).
      length: number of increments, static.
      n_tracks: number of tracks, static.
      dtype: float dtype of the result.

    Returns:
      The increments, shape ``(length, n_tracks)`` (dimensionless).
    """
    first = start // NOISE_BLOCK
    n_blocks = length // NOISE_BLOCK + 2            # enough to cover any alignment of the window
    blocks = first + jnp.arange(n_blocks)
    xi = jax.vmap(lambda j: jax.random.normal(jax.random.fold_in(key, j), (NOISE_BLOCK, n_tracks),
                                              dtype=jnp.float32))(blocks)
    xi = xi.reshape(n_blocks * NOISE_BLOCK, n_tracks)
    return jax.lax.dynamic_slice_in_dim(xi, start - first * NOISE_BLOCK, length, 0).astype(dtype)


def _ou_tracks(key, n_tracks: int, n_samples: int, ds, alpha, sigma, dtype):
    """``n_tracks`` independent OU tracks sampled every ``ds`` [m], each starting at 0: (T, n).

    Exact discretisation of the OU process (no time-step error, so every statistic is the same for
    any ``dt`` or speed): ``q[k+1] = a q[k] + b xi[k]`` with ``a = exp(-alpha ds)``,
    ``b = sqrt(sigma^2 (1 - exp(-2 alpha ds)) / (2 alpha))`` and ``xi`` i.i.d. standard normal.
    """
    a = jnp.exp(-alpha * ds)
    # expm1 keeps 1 - exp(-2 alpha ds) accurate in float32 when alpha*ds is tiny.
    b = sigma * jnp.sqrt(-jnp.expm1(-2.0 * alpha * ds) / (2.0 * alpha))
    a = a.astype(dtype)
    b = b.astype(dtype)
    xi = track_noise(key, 0, n_samples - 1, n_tracks, dtype)
    q = _linear_recurrence(a, b * xi)
    # q[0] = 0: the track starts flat where the front axle stands at t = 0.
    return jnp.concatenate([jnp.zeros((1, n_tracks), dtype), q], axis=0)


def _linear_recurrence(a, u, block: int = 128):
    """``q[k] = a q[k-1] + u[k]`` along axis 0 with ``q[-1] = 0``; ``u`` (m, n), ``a`` a scalar.

    Blocked: inside each block of ``block`` samples the recurrence is the product with the
    lower-triangular Toeplitz matrix ``M[i, j] = a^(i - j)`` (parallel); a ``lax.scan`` then carries
    the state across the ``m / block`` block ends, and each block adds ``a^(i + 1)`` times the
    previous block's end. This keeps the sequential depth at ``m / block`` (unlike a plain
    ``lax.scan``, slow on accelerators for long roads) and compiles much faster than
    ``lax.associative_scan``. Only non-negative powers of ``a <= 1`` appear, so nothing overflows.
    """
    m, n = u.shape
    n_blocks = -(-m // block)
    u = jnp.pad(u, ((0, n_blocks * block - m), (0, 0))).reshape(n_blocks, block, n)
    i = jnp.arange(block)
    lag = i[:, None] - i[None, :]
    powers = a ** jnp.maximum(lag, 0).astype(u.dtype)
    toeplitz = jnp.where(lag >= 0, powers, jnp.zeros((), u.dtype))
    # HIGHEST: on GPUs the default float32 matmul precision (TF32) would cost 3 digits.
    local = jnp.einsum("ij,cjt->cit", toeplitz, u, precision=jax.lax.Precision.HIGHEST)
    a_block = a ** block

    def carry(state, block_end):
        state = a_block * state + block_end
        return state, state

    _, ends = jax.lax.scan(carry, jnp.zeros((n,), u.dtype), local[:, -1])
    previous = jnp.concatenate([jnp.zeros((1, n), u.dtype), ends[:-1]], axis=0)
    q = local + (a ** (i + 1).astype(u.dtype))[None, :, None] * previous[:, None, :]
    return q.reshape(n_blocks * block, n)[:m]


def split_delay(shift, dtype, limit):
    """Whole and fractional parts of a delay in samples; a delay within round-off of a whole number
    is snapped to it (an integer delay then copies samples exactly). Clipped to ``limit`` before the
    integer cast, so a very long delay (a very slow car) cannot overflow int32.

    Args:
      shift: the delay in samples, any shape (may be traced).
      dtype: float dtype of the fractional part.
      limit: the largest whole part, in samples.

    Returns:
      ``(whole, fraction)``: int32 samples and the fraction in ``[0, 1)``, each of ``shift``'s shape.
    """
    nearest = jnp.round(shift)
    tol = 16 * jnp.finfo(dtype).eps * jnp.maximum(jnp.abs(shift), 1.0)
    shift = jnp.where(jnp.abs(shift - nearest) <= tol, nearest, shift)
    whole = jnp.minimum(jnp.floor(shift), limit)
    return whole.astype(jnp.int32), (shift - whole).astype(dtype)


def _delay_track(track, shift):
    """Track samples delayed by ``shift`` samples (a traced, generally fractional number >= 0).

    ``out[k] = track(k - shift)`` by linear interpolation between neighbouring samples, with the
    track 0 before its first sample (the flat patch behind the start). The integer and fractional
    parts of the delay are split once (:func:`split_delay`), so the interpolation weights do not
    lose precision at large ``k`` in float32.
    """
    n = track.shape[0]
    whole, frac = split_delay(shift, track.dtype, n)
    idx = jnp.arange(n) - whole

    def take(i):
        vals = jnp.take(track, jnp.clip(i, 0, n - 1), axis=0)
        return jnp.where((i >= 0)[:, None], vals, jnp.zeros((), track.dtype))

    # Position k - whole - frac lies between samples idx - 1 (weight frac) and idx (1 - frac).
    return (1 - frac) * take(idx) + frac * take(idx - 1)


def iso8608(key, road_class, speed, duration, dt, layout: str = "delayed", *, wheelbase=3.1,
            n0: float = 0.1, f0: float = 0.01, dtype=None):
    """Random ISO 8608 road under the four wheels, shape ``(T, 4)`` [m], columns FL, FR, RL, RR.

    Each track is the OU process of :func:`ou_parameters` sampled exactly on the spatial grid
    ``ds = v dt``, so its one-sided spatial PSD is ``Gd(n0) (n / n0)^-2`` for ``n >> f0`` and its
    statistics do not depend on ``dt`` (the discrete spectrum of the samples does contain the
    aliases of the continuous one above the spatial Nyquist frequency ``1 / (2 v dt)``). Every
    track starts at ``q = 0`` at the front axle's position at ``t = 0``: the car stands on a flat
    patch and drives onto the rough road, so the first few ``1 / alpha`` ~ 16 m of road are less
    rough than the stationary road (variance ``sigma^2 (1 - exp(-2 alpha s)) / (2 alpha)``).

    Layouts:

    * ``"delayed"``: two independent tracks, left (FL, RL) and right (FR, RR). The front wheels
      see their track at ``s = v t``; the rear wheels see the same track at ``s = v t - L``,
      i.e. the front signal delayed by ``L / v`` s, flat (0) while ``s < 0``. The delay is in
      general not a whole number of samples; rear samples are then the linear interpolation of
      the track in distance between its samples.
    * ``"independent"``: four independent tracks, one per wheel, each starting at 0 at
      ``t = 0`` (the article's literal reading of "road input vector of four tires").

    Args:
      key: a ``jax.random`` key, the only source of randomness (same key, same road).
      road_class: ``'A'`` .. ``'H'`` or ``Gd(n0)`` [m^3], a scalar (may be traced); see
        :func:`gd_n0`.
      speed: vehicle speed ``v`` [m/s], a scalar in :data:`jaxsusp.limits.SPEED_MIN` -
        :data:`~jaxsusp.limits.SPEED_MAX` (may be traced, e.g. vmapped; then unchecked).
      duration: simulated time [s], static, > 0, a whole number of steps of ``dt``.
      dt: sample interval [s], static, at least :data:`jaxsusp.limits.DT_MIN`.
      layout: ``"delayed"`` (default) or ``"independent"``, static (see above).
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0; used by ``"delayed"``.
      n0: ISO reference spatial frequency [cycles/m].
      f0: spatial cut-off [cycles/m].
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` with ``T = duration / dt + 1`` samples [m] (columns FL,
      FR, RL, RR).

    Raises:
      jaxsusp.limits.LimitError: (a ``ValueError``) before anything is allocated, where the step,
        a concrete speed or the duration is out of bounds, or the road and its working set
        (:func:`iso8608_nbytes`) would not fit the machine's memory.
      ValueError: an unknown road class or layout.
      TypeError: ``key`` is not one ``jax.random`` key.
    """
    _check_key(key)
    gd, duration, dt, layout = _iso8608_arguments(road_class, speed, duration, dt, layout, wheelbase,
                                                  n0, f0)
    dtype = _float_dtype(dtype)
    n_samples = _num_samples(duration, dt, whole=True)
    _check_samples_memory(n_samples, _ISO8608_BYTES_PER_ITEM, dtype, "the ISO 8608 road")
    return _iso8608_jit(key, gd, speed, wheelbase, n0, f0, n_samples=n_samples, dt=dt, layout=layout,
                        dtype=dtype)


def _iso8608_arguments(road_class, speed, duration, dt, layout, wheelbase, n0, f0, n_cars=None):
    """The one set of checks of :func:`iso8608` and :func:`iso8608_stream`; returns
    ``(gd, duration, dt, layout)``. With ``n_cars`` (the stream) ``road_class``, ``speed`` and
    ``wheelbase`` may also hold one value per car."""
    duration = _static_positive("duration", duration, "s")
    dt, layout = _track_arguments(speed, dt, layout, wheelbase, n0, f0, n_cars)
    gd = gd_n0(road_class) if n_cars is None else _gd_per_car(road_class, n_cars)
    return gd, duration, dt, layout


def _track_arguments(speed, dt, layout, wheelbase, n0, f0, n_cars=None, prefix: str = ""):
    """The checks of the road tracks' arguments, shared by :func:`iso8608`, :func:`iso8608_stream`
    and :meth:`ISO8608Stream.validate` (``prefix`` is put before every name, e.g.
    ``"ISO8608Stream."``); returns ``(dt, layout)``."""
    dt = _step(prefix + "dt", dt)
    layout = _choice(prefix + "layout", layout, LAYOUTS)
    _check_scalar(prefix + "speed", speed, positive=True, unit=" m/s", n_cars=n_cars)
    limits.check_speed(speed, prefix + "speed")
    _check_scalar(prefix + "wheelbase", wheelbase, nonnegative=True, unit=" m", n_cars=n_cars)
    _check_scalar(prefix + "n0", n0, positive=True, unit=" cycles/m")
    _check_scalar(prefix + "f0", f0, positive=True, unit=" cycles/m")
    return dt, layout


def _rear_delay(speed, wheelbase, dt: float) -> float:
    """The rear wheels' largest delay behind the front ones over the cars, ``L / (v dt)`` [samples]
    (concrete ``speed`` and ``wheelbase``, scalars or one per car)."""
    return float(np.max(np.asarray(wheelbase) / (np.asarray(speed) * dt)))


def _min_history(delay: float) -> int:
    """Front-track samples a stream must keep for a rear delay of ``delay`` samples: the rear wheels
    interpolate between the samples ``floor(delay)`` and ``floor(delay) + 1`` back, and the chunk
    holds the current one (a delay within round-off of a whole number may be snapped up to it)."""
    return int(math.ceil(delay)) + 2


def _gd_per_car(road_class, n_cars: int):
    """``Gd(n0)`` [m^3] of one road class for every car, or of one class per car (:func:`gd_n0`)."""
    if isinstance(road_class, str) or np.ndim(road_class) == 0:
        return gd_n0(road_class)
    if isinstance(road_class, jax.core.Tracer):
        classes = road_class
    else:
        classes = np.asarray(road_class, dtype=object)
    if classes.shape not in ((n_cars,), (1,)):
        raise ValueError(f"road_class has shape {classes.shape}; allowed: one class letter or Gd(n0) "
                         f"for every car, or one per key, shape ({n_cars},)")
    if isinstance(classes, jax.core.Tracer):
        return classes
    return np.asarray([gd_n0(c) for c in classes])


def _stream_keys(keys):
    """Key data (B, k) of ``keys``: (B,) typed keys or a (B, 2) uint32 array of key data."""
    allowed = ("allowed: a (B, 2) uint32 array of key data (jax.random.split(jax.random.PRNGKey(0), B)) "
               "or (B,) typed keys (jax.random.split(jax.random.key(0), B)), one key per car; for one "
               "car pass jax.random.split(key, 1)")
    dtype = getattr(keys, "dtype", None)
    if dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key):
        if np.ndim(keys) != 1:
            raise ValueError(f"keys are typed keys of shape {np.shape(keys)}; {allowed}")
        return jax.random.key_data(keys)
    try:
        data = jnp.asarray(keys)
    except TypeError:
        raise ValueError(f"keys = {keys!r} is not an array of keys; {allowed}") from None
    if data.ndim != 2 or data.shape[1] != 2 or data.dtype != jnp.uint32:
        raise ValueError(f"keys has shape {data.shape} and dtype {data.dtype}; {allowed}")
    return data


@partial(jax.jit, static_argnames=("n_samples", "layout", "dtype"))
def _iso8608_jit(key, gd, speed, wheelbase, n0, f0, *, n_samples, dt, layout, dtype):
    """The validated core of :func:`iso8608`, compiled once per shape (fast eager calls too)."""
    alpha, sigma = ou_parameters(gd, n0=n0, f0=f0)
    ds = jnp.asarray(speed, dtype) * dt
    if layout == "independent":
        return _ou_tracks(key, 4, n_samples, ds, alpha, sigma, dtype)
    tracks = _ou_tracks(key, 2, n_samples, ds, alpha, sigma, dtype)  # (T, 2): left, right at v t
    # Rear axle: the same tracks at s - L, i.e. L / ds samples behind (wheel_positions' geometry).
    rear = _delay_track(tracks, jnp.asarray(wheelbase, dtype) / ds)
    return _assemble(tracks, rear)


def _assemble(front_tracks, rear_tracks):
    """(T, 4) wheel heights from per-track (T, 2) front- and rear-axle heights (column layout)."""
    cols = [(rear_tracks if r else front_tracks)[:, tr]
            for tr, r in zip(_TRACK_OF_WHEEL, _REAR_OF_WHEEL)]
    return jnp.stack(cols, axis=-1)


# ----------------------------------------------------------------------------------------------
# Geometry: time grid and wheel positions
# ----------------------------------------------------------------------------------------------


def _check_key(key) -> None:
    """``TypeError`` unless ``key`` is one ``jax.random`` key: a typed key of shape () or raw key
    data, a 1-D uint32 array (``jax.random.PRNGKey(0)``)."""
    dtype = getattr(key, "dtype", None)
    shape = np.shape(key) if dtype is not None else None
    typed = dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)
    if not ((typed and shape == ()) or (dtype == jnp.uint32 and len(shape) == 1)):
        got = (f"shape {shape}" if typed else f"{dtype} {shape}") if dtype is not None else repr(key)
        raise TypeError(f"key = {got} must be one jax.random key, e.g. jax.random.PRNGKey(0) (several roads: "
                        f"jax.vmap over split keys, or iso8608_stream)")


#: Bytes per sample and wheel column of :func:`iso8608`'s result and working set, as a multiple of
#: the itemsize plus a fixed part: the (T, 4) result, the float32 noise, its cast and the blocked
#: recurrence's products (a bound on the compiled program's result and temporaries, either layout
#: and dtype).
_ISO8608_BYTES_PER_ITEM = (3, 8)
#: The same for the deterministic events and profiles: the result, the wheels' positions and the
#: profile values per wheel.
_EVENT_BYTES_PER_ITEM = (4, 0)


def iso8608_nbytes(n_samples: float, dtype=None, cars: int = 1) -> float:
    """Estimated peak memory [bytes] of :func:`iso8608` drawing ``cars`` roads of ``n_samples``
    samples in ``dtype`` (default: JAX's default float): the result and the working set.

    Args:
      n_samples: samples per road.
      dtype: float dtype of the road (default: JAX's default float).
      cars: number of roads.

    Returns:
      The estimate [bytes].
    """
    return _road_nbytes(n_samples, _ISO8608_BYTES_PER_ITEM, _float_dtype(dtype), cars)


def _road_nbytes(n_samples: float, per_item: tuple[int, int], dtype, cars: int = 1) -> float:
    return float(n_samples) * 4 * cars * (per_item[0] * jnp.dtype(dtype).itemsize + per_item[1])


def _check_samples_memory(n_samples: int, per_item: tuple[int, int], dtype, what: str, cars: int = 1) -> None:
    """Refuse (:class:`~jaxsusp.limits.LimitError` naming ``duration``) a road of ``n_samples``
    samples x 4 wheels (x ``cars``) whose result and working set, ``per_item = (itemsizes, bytes)``
    per sample and wheel, would not fit the machine's memory."""
    limits.check_memory(_road_nbytes(n_samples, per_item, dtype, cars),
                        f"{what} of {n_samples} samples x 4 wheels" + (f" x {cars} cars" if cars > 1 else ""),
                        "duration")


def _num_samples(duration: float, dt: float, *, whole: bool = False) -> int:
    """Samples of a road of ``duration`` [s] every ``dt`` [s], both ends included.

    With ``whole`` (the random roads) the duration must be a whole number of steps
    (:func:`jaxsusp.limits.whole_steps`); otherwise it is rounded to one (``distance / speed``
    seldom is one), and ``ValueError`` is raised where that leaves no step or changes it by more
    than 0.1 % (0.5 s at dt = 0.3 s would silently become 0.6 s).
    """
    if not math.isfinite(duration / dt):
        limits.whole_steps(duration, dt)          # names the duration: too many steps to count
    n_steps = int(round(duration / dt))
    if n_steps < 1:
        raise ValueError(f"duration = {duration:g} s is shorter than one step of dt = {dt:g} s; allowed: "
                         f"a whole number (>= 1) of steps")
    if whole:
        return limits.whole_steps(duration, dt) + 1
    if abs(n_steps * dt - duration) > 1e-3 * duration:
        raise ValueError(f"duration = {duration:g} s is {abs(n_steps * dt - duration) / duration:.1%} away from a "
                         f"whole number of steps of dt = {dt:g} s (e.g. {n_steps * dt:g} s); allowed: within 0.1 % "
                         f"of a multiple of dt")
    return n_steps + 1


def time_grid(duration, dt, dtype=None):
    """Sample times ``t_k = k dt`` [s], ``k = 0 .. T-1``, ``T = round(duration / dt) + 1`` (``ValueError``
    where the rounding would change ``duration`` by more than 0.1 %).

    Args:
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The times, shape ``(T,)`` [s].

    Raises:
      ValueError: a non-positive duration or step, or a duration more than 0.1 % from a whole
        number of steps.
      jaxsusp.limits.LimitError: a step out of bounds, or a grid that would not fit in memory.
    """
    duration = _static_positive("duration", duration, "s")
    dt = _step("dt", dt)
    dtype = _float_dtype(dtype)
    n_samples = _num_samples(duration, dt)
    limits.check_memory(float(n_samples) * jnp.dtype(dtype).itemsize, f"the time grid of {n_samples} samples",
                        "duration")
    return jnp.arange(n_samples, dtype=dtype) * jnp.asarray(dt, dtype)


def wheel_positions(speed, t, wheelbase=3.1):
    """Distance along the road [m] of the four wheels (FL, FR, RL, RR) at times ``t`` [s].

    Front wheels at ``s = v t``, rear wheels at ``s = v t - L``; shape ``t.shape + (4,)``.
    ``speed`` ``v`` [m/s] and ``wheelbase`` ``L`` [m] may be traced.

    Args:
      speed: vehicle speed ``v`` [m/s], a scalar (may be traced).
      t: times [s], any shape.
      wheelbase: ``L = a + b`` [m] (may be traced).

    Returns:
      The distances, shape ``t.shape + (4,)`` [m].
    """
    t = jnp.asarray(t)
    behind = jnp.asarray(_REAR_OF_WHEEL, t.dtype) * jnp.asarray(wheelbase, t.dtype)
    return jnp.asarray(speed, t.dtype) * t[..., None] - behind


def _per_wheel(left, right):
    """Per-wheel tuple (FL, FR, RL, RR) from per-track values (the column layout)."""
    return tuple((left, right)[tr] for tr in _TRACK_OF_WHEEL)


@partial(jax.jit, static_argnames=("profile", "n_samples", "dtype"))
def _wheels_on_profiles(profile: Callable, wheel_args, speed, dt, wheelbase, *, n_samples, dtype):
    """(T, 4) heights [m] of wheels on road profiles ``profile(s, *args)`` of distance ``s`` [m].

    Wheel ``i`` reads ``profile(s_i, *wheel_args[i])`` at its position ``s_i`` from
    :func:`wheel_positions`. ``profile`` is a module-level function (static), so each kind of
    profile compiles once per grid size and dtype.
    """
    t = jnp.arange(n_samples, dtype=dtype) * jnp.asarray(dt, dtype)
    s = wheel_positions(speed, t, wheelbase)
    return jnp.stack([profile(s[:, i], *args).astype(dtype) for i, args in enumerate(wheel_args)],
                     axis=-1)


def _event(profile: Callable, args: tuple, speed, duration, dt, sides, wheelbase, dtype):
    """Shared driver of the deterministic events: validation, side selection, wheel geometry.

    ``args[0]`` is the event's amplitude; the track that does not carry the event gets amplitude
    0, i.e. stays flat.
    """
    duration = _static_positive("duration", duration, "s")
    dt = _step("dt", dt)
    sides = _choice("sides", sides, SIDES)
    _check_scalar("speed", speed, positive=True, unit=" m/s")
    _check_scalar("wheelbase", wheelbase, nonnegative=True, unit=" m")
    dtype = _float_dtype(dtype)
    on, off = tuple(args), (0.0 * jnp.asarray(args[0]),) + tuple(args[1:])
    left, right = (on if carries else off for carries in _TRACKS_OF_SIDE[sides])
    n_samples = _num_samples(duration, dt)
    _check_samples_memory(n_samples, _EVENT_BYTES_PER_ITEM, dtype, "the road")
    return _wheels_on_profiles(profile, _per_wheel(left, right), speed, dt, wheelbase,
                               n_samples=n_samples, dtype=dtype)


def _raised_cosine_profile(s, height, length, start):
    """``height/2 (1 - cos(2 pi (s - start) / length))`` on ``[start, start + length]``, else 0."""
    x = (s - start) / length
    inside = (x >= 0) & (x <= 1)
    return jnp.where(inside, 0.5 * height * (1 - jnp.cos(2 * jnp.pi * x)), 0.0)


def _step_profile(s, height, rise_length, start):
    """0 before ``start``, a raised-cosine ramp over ``rise_length``, ``height`` after."""
    x = jnp.clip((s - start) / rise_length, 0.0, 1.0)
    return 0.5 * height * (1 - jnp.cos(jnp.pi * x))


def _sweep_profile(s, amplitude, f_start, f_end, speed, duration):
    """Linear chirp in the front wheels' time ``tau = s / v``, flat at ``s < 0``."""
    tau = s / speed  # time at which the front wheels pass s
    phase = 2 * jnp.pi * (f_start * tau + 0.5 * (f_end - f_start) / duration * tau ** 2)
    return jnp.where(s >= 0, amplitude * jnp.sin(phase), 0.0)


def _table_profile(s, distance, height):
    """Linear interpolation of a measured profile: 0 before its start, its last value after its end.

    0 before the start matches the flat patch of every other road here; holding the last value
    after the end keeps a profile that ends raised (a step, a ramp) from dropping back abruptly.
    """
    fp = height.astype(s.dtype)
    return jnp.interp(s, distance.astype(s.dtype), fp, left=0.0, right=fp[-1])


def bump(height, length, speed, duration, dt, *, start=5.0, sides: str = "both", wheelbase=3.1,
         dtype=None):
    """A single bump (raised cosine, "1 - cos" shape), shape ``(T, 4)`` [m], columns FL, FR, RL, RR.

    Track profile ``q(s) = h/2 (1 - cos(2 pi (s - s0) / l))`` for ``s0 <= s <= s0 + l``, else 0:
    height ``h = height`` [m] (> 0) reached at ``s0 + l/2``, base length ``l = length`` [m] (> 0),
    starting ``s0 = start`` [m] (>= 0) ahead of the front axle's position at ``t = 0``. This is the
    shape usually called a "half-sine" bump in suspension work (it is one full period of a cosine,
    i.e. the square of a half sine, ``h sin^2(pi (s - s0) / l)``), chosen because height and slope
    are continuous at both ends. The front wheels meet it at ``t = s0 / v``, the rear ones
    ``L / v`` later.

    Args:
      height: bump height ``h`` [m], > 0 (may be traced).
      length: base length ``l`` [m], > 0 (may be traced).
      speed: vehicle speed ``v`` [m/s], a positive scalar (may be traced).
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      start: distance ``s0`` [m] of its start ahead of the front axle at ``t = 0``, >= 0.
      sides: ``"both"``, ``"left"`` or ``"right"``: the tracks that carry it (the other stays flat),
        static.
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0 (may be traced).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` [m] (columns FL, FR, RL, RR), ``T`` the number of samples
      of ``duration`` at ``dt``.

    Raises:
      ValueError: an argument out of its range above, an unknown ``sides``, or a duration more than
        0.1 % from a whole number of steps.
      jaxsusp.limits.LimitError: a step out of bounds, or a road that would not fit in memory.
    """
    _check_scalar("height", height, positive=True, unit=" m")
    _check_scalar("length", length, positive=True, unit=" m")
    _check_scalar("start", start, nonnegative=True, unit=" m")
    return _event(_raised_cosine_profile, (height, length, start), speed, duration, dt, sides,
                  wheelbase, dtype)


def pothole(depth, length, speed, duration, dt, *, start=5.0, sides: str = "both", wheelbase=3.1,
            dtype=None):
    """A pothole: the :func:`bump` shape turned downwards, depth ``depth`` [m] (> 0), shape (T, 4).

    Track profile ``q(s) = -d/2 (1 - cos(2 pi (s - s0) / l))`` on ``[s0, s0 + l]``, 0 elsewhere
    (``d = depth``, ``l = length``, ``s0 = start``, all metres). The tyre is modelled as a point
    contact, so the wheel follows the whole depth (no bridging of a short hole).

    Args:
      depth: depth ``d`` [m], > 0 (may be traced).
      length: base length ``l`` [m], > 0 (may be traced).
      speed: vehicle speed ``v`` [m/s], a positive scalar (may be traced).
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      start: distance ``s0`` [m] of its start ahead of the front axle at ``t = 0``, >= 0.
      sides: ``"both"``, ``"left"`` or ``"right"``: the tracks that carry it (the other stays flat),
        static.
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0 (may be traced).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` [m] (columns FL, FR, RL, RR), ``T`` the number of samples
      of ``duration`` at ``dt``.

    Raises:
      ValueError: an argument out of its range above, an unknown ``sides``, or a duration more than
        0.1 % from a whole number of steps.
      jaxsusp.limits.LimitError: a step out of bounds, or a road that would not fit in memory.
    """
    _check_scalar("depth", depth, positive=True, unit=" m")
    _check_scalar("length", length, positive=True, unit=" m")
    _check_scalar("start", start, nonnegative=True, unit=" m")
    return _event(_raised_cosine_profile, (-depth, length, start), speed, duration, dt, sides,
                  wheelbase, dtype)


def step(height, speed, duration, dt, *, start=5.0, rise_length=0.05, sides: str = "both",
         wheelbase=3.1, dtype=None):
    """A smoothed step of ``height`` [m] (either sign: a kerb up or a drop down), shape ``(T, 4)``.

    Track profile: 0 for ``s < s0``; ``h/2 (1 - cos(pi (s - s0) / r))`` over the rise
    ``s0 <= s <= s0 + r``; ``h`` after. ``s0 = start`` [m] (>= 0), ``r = rise_length`` [m] (> 0,
    a raised-cosine ramp so the slope is continuous; a true step would ask an infinite wheel
    velocity of a point-contact tyre).

    Args:
      height: step height ``h`` [m], either sign (may be traced).
      speed: vehicle speed ``v`` [m/s], a positive scalar (may be traced).
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      start: distance ``s0`` [m] of the rise ahead of the front axle at ``t = 0``, >= 0.
      rise_length: length ``r`` [m] of the raised-cosine rise, > 0.
      sides: ``"both"``, ``"left"`` or ``"right"``: the tracks that carry it (the other stays flat),
        static.
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0 (may be traced).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` [m] (columns FL, FR, RL, RR), ``T`` the number of samples
      of ``duration`` at ``dt``.

    Raises:
      ValueError: an argument out of its range above, an unknown ``sides``, or a duration more than
        0.1 % from a whole number of steps.
      jaxsusp.limits.LimitError: a step out of bounds, or a road that would not fit in memory.
    """
    _check_scalar("height", height, unit=" m")
    _check_scalar("rise_length", rise_length, positive=True, unit=" m")
    _check_scalar("start", start, nonnegative=True, unit=" m")
    return _event(_step_profile, (height, rise_length, start), speed, duration, dt, sides,
                  wheelbase, dtype)


def sine_sweep(amplitude, f_start, f_end, speed, duration, dt, *, sides: str = "both",
               wheelbase=3.1, dtype=None):
    """A linear chirp seen by the front wheels, shape ``(T, 4)`` [m].

    The front wheels see ``q(t) = A sin(phi(t))`` with ``phi(t) = 2 pi (f1 t + (f2 - f1) t^2 /
    (2 D))``, whose instantaneous frequency ``f1 + (f2 - f1) t / D`` [Hz] runs linearly from
    ``f1 = f_start`` at ``t = 0`` to ``f2 = f_end`` at ``t = D = duration``; ``A = amplitude`` [m].
    The sweep is a road profile, defined in distance through ``t = s / v`` (``phi(s) = 2 pi (f1 s /
    v + (f2 - f1) s^2 / (2 D v^2))`` for ``s >= 0``, flat for ``s < 0``), so the rear wheels meet
    the same profile ``L / v`` later (and see a lower frequency at any given time). Frequencies
    must lie in ``[0, 1 / (2 dt))`` (below the sampling Nyquist frequency).

    Args:
      amplitude: ``A`` [m] (may be traced).
      f_start: ``f1`` [Hz], in ``[0, 1 / (2 dt))``.
      f_end: ``f2`` [Hz], in ``[0, 1 / (2 dt))``.
      speed: vehicle speed ``v`` [m/s], a positive scalar (may be traced).
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      sides: ``"both"``, ``"left"`` or ``"right"``: the tracks that carry it (the other stays flat),
        static.
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0 (may be traced).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` [m] (columns FL, FR, RL, RR), ``T`` the number of samples
      of ``duration`` at ``dt``.

    Raises:
      ValueError: a frequency outside ``[0, 1 / (2 dt))``, an unknown ``sides``, or a duration more than
        0.1 % from a whole number of steps.
      jaxsusp.limits.LimitError: a step out of bounds, or a road that would not fit in memory.
    """
    duration = _static_positive("duration", duration, "s")
    dt = _step("dt", dt)
    nyquist = 0.5 / dt
    _check_scalar("amplitude", amplitude, unit=" m")
    for name, f in (("f_start", f_start), ("f_end", f_end)):
        _check_scalar(name, f, nonnegative=True, unit=" Hz")
        value = _concrete(f)
        if value is not None and not float(value) < nyquist:
            raise ValueError(f"{name} = {float(value):g} Hz must be below the Nyquist frequency "
                             f"1/(2 dt) = {nyquist:g} Hz")
    return _event(_sweep_profile, (amplitude, f_start, f_end, speed, duration), speed, duration,
                  dt, sides, wheelbase, dtype)


# ----------------------------------------------------------------------------------------------
# Measured profiles
# ----------------------------------------------------------------------------------------------


def _check_profile(name: str, distance: np.ndarray, height, n_cols: int | None):
    shape = np.shape(height)
    want = (distance.size,) if n_cols is None else (distance.size, n_cols)
    if shape != want:
        raise ValueError(f"{name} has shape {shape}; it must have shape {want} (one height per "
                         f"distance sample{'' if n_cols is None else ', one column per wheel'})")
    dtype = getattr(height, "dtype", None)          # a tracer has one; np.asarray of it would fail
    kind = np.dtype(dtype if dtype is not None else np.asarray(height).dtype).kind
    if kind not in "iuf":
        what = {"c": "complex", "b": "bool", "U": "str", "O": "object"}.get(kind, kind)
        raise ValueError(f"{name} has dtype {what}; allowed: real (float) heights [m]")
    value = _concrete(height)
    if value is not None and not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains non-finite values")


def from_profile(distance, height, speed, duration, dt, *, layout: str = "delayed",
                 wheelbase=3.1, right=None, dtype=None):
    """Road from a measured profile (height against distance), shape ``(T, 4)`` [m].

    Each wheel's height is the linear interpolation of its track at its position (front
    ``s = v t``, rear ``s = v t - L`` for ``"delayed"``). Outside the profile the road is 0 before
    ``distance[0]`` (the flat patch; a profile that does not start at 0 height then starts with a
    jump) and holds ``height[-1]`` after ``distance[-1]``.

    Args:
      distance: shape ``(N,)`` [m], strictly increasing, at least 2 points; distance along the
        road from the front axle's position at ``t = 0`` (negative values lie behind it).
      height: profile heights [m] at ``distance`` (may be traced). With ``layout="delayed"``
        shape ``(N,)``, the left track (and the right one too unless ``right`` is given); with
        ``layout="independent"`` shape ``(N, 4)``, one profile per wheel (FL, FR, RL, RR), each
        wheel at ``s = v t`` on its own profile.
      speed: vehicle speed ``v`` [m/s], a positive scalar (may be traced).
      duration: simulated time [s], static, > 0.
      dt: sample interval [s], static.
      layout: ``"delayed"`` (default: rear wheels on the front wheels' tracks, ``L`` behind) or
        ``"independent"`` (one profile per wheel), static.
      wheelbase: ``L = a + b`` [m] (default 3.1, the article's car), >= 0; used by ``"delayed"``.
      right: optional heights of the right track, shape ``(N,)`` [m] (``layout="delayed"`` only).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The road heights, shape ``(T, 4)`` [m] (columns FL, FR, RL, RR), ``T`` the number of
      samples of ``duration`` at ``dt``.

    Raises:
      ValueError: ``distance`` not a strictly increasing real 1-D array of at least 2 finite
        points, ``height`` or ``right`` of the wrong shape, ``right`` given with
        ``layout="independent"``, an unknown layout, a non-positive speed or duration, or a
        duration more than 0.1 % from a whole number of steps.
      jaxsusp.limits.LimitError: (a ``ValueError``) a step out of bounds, or a road that would
        not fit the machine's memory.
    """
    layout = _choice("layout", layout, LAYOUTS)
    kind = np.asarray(distance).dtype.kind
    if kind not in "iuf":
        raise ValueError(f"distance has dtype {np.asarray(distance).dtype}; allowed: a 1-D array of real numbers [m]")
    distance = np.asarray(distance, dtype=np.float64)
    if distance.ndim != 1 or distance.size < 2:
        raise ValueError(f"distance must be a 1-D array with at least 2 points, got shape "
                         f"{distance.shape}")
    if not np.all(np.isfinite(distance)):
        raise ValueError("distance contains non-finite values")
    if not np.all(np.diff(distance) > 0):
        raise ValueError("distance must be strictly increasing")
    if layout == "independent":
        if right is not None:
            raise ValueError("right must be None with layout='independent' (height then holds "
                             "one column per wheel)")
        _check_profile("height", distance, height, 4)
        heights = jnp.asarray(height)
        wheel_args = tuple((distance, heights[:, i]) for i in range(4))
        wheelbase = 0.0  # every wheel at s = v t on its own profile
    else:
        _check_profile("height", distance, height, None)
        if right is not None:
            _check_profile("right", distance, right, None)
        _check_scalar("wheelbase", wheelbase, nonnegative=True, unit=" m")
        left_h = jnp.asarray(height)
        right_h = left_h if right is None else jnp.asarray(right)
        wheel_args = _per_wheel((distance, left_h), (distance, right_h))
    _check_scalar("speed", speed, positive=True, unit=" m/s")
    duration = _static_positive("duration", duration, "s")
    dt = _step("dt", dt)
    dtype = _float_dtype(dtype)
    n_samples = _num_samples(duration, dt)
    _check_samples_memory(n_samples, _EVENT_BYTES_PER_ITEM, dtype, "the road")
    return _wheels_on_profiles(_table_profile, wheel_args, speed, dt, wheelbase,
                               n_samples=n_samples, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# The same random road, generated chunk by chunk inside a rollout
# ----------------------------------------------------------------------------------------------

from ._tree import param, pytree_dataclass, static  # noqa: E402  (floor 1, used only here)


@pytree_dataclass
class ISO8608Stream:
    """ISO 8608 roads of B cars generated inside the rollout, one time chunk at a time.

    The same road as :func:`iso8608` with the same key (the same noise blocks, the same exact OU
    update, the same rear-wheel interpolation), but memory independent of the duration: a rollout
    asks for chunks of ``chunk`` samples and keeps only the road's state (the tracks' last value and
    a history of the front tracks as long as the rear wheels' delay). Leaves are per car (B,),
    batch-last; build it with :func:`iso8608_stream` (which validates its arguments), or check one
    built or changed directly with :meth:`validate`.
    """

    keys: jax.Array = param(shape=(None,), doc="PRNG key data per car (B, 2) uint32")
    gd: jax.Array = param(doc="Gd(n0) per car [m^3]")
    speed: jax.Array = param(doc="speed per car [m/s]")
    wheelbase: jax.Array = param(doc="a + b per car [m]")
    n0: float = static(0.1)
    f0: float = static(0.01)
    dt: float = static(1e-3)
    n_steps: int = static(0, doc="steps of the rollout (samples - 1)")
    layout: str = static("delayed")
    history: int = static(2, doc="front-track samples kept for the rear wheels (>= delay + 2)")

    @property
    def n_tracks(self) -> int:
        return 2 if self.layout == "delayed" else 4

    def validate(self) -> "ISO8608Stream":
        """Check every field with :func:`iso8608_stream`'s checks.

        Traced values are skipped (their shapes and dtypes are not); ``history`` must cover the
        rear wheels' delay.

        Returns:
          ``self``.

        Raises:
          ValueError: naming the field, its value and the allowed range.
        """
        prefix = "ISO8608Stream."
        keys_shape, keys_dtype = np.shape(self.keys), getattr(self.keys, "dtype", None)
        if len(keys_shape) != 2 or keys_dtype != jnp.uint32:
            raise ValueError(f"{prefix}keys has shape {keys_shape} and dtype {keys_dtype}; allowed: key "
                             f"data (k, B) uint32, one column per car (k = 2 for the default keys; "
                             f"iso8608_stream builds it from B keys)")
        gd_shape = np.shape(self.gd)
        if len(gd_shape) != 1:
            raise ValueError(f"{prefix}gd has shape {gd_shape}; allowed: one Gd(n0) [m^3] per car, "
                             f"shape (B,)")
        B = keys_shape[1]
        if gd_shape != (B,):
            raise ValueError(f"{prefix}gd has shape {gd_shape} ({gd_shape[0]} cars) and {prefix}keys "
                             f"shape {keys_shape} ({B} cars); allowed: one Gd(n0) and one key column "
                             f"per car")
        gd_dtype = jnp.dtype(self.gd.dtype if hasattr(self.gd, "dtype") else np.asarray(self.gd).dtype)
        if gd_dtype.name not in FLOAT_DTYPES:
            raise ValueError(f"{prefix}gd has dtype {gd_dtype.name}; allowed: float32 or float64 "
                             f"(the rollout computes in gd's dtype)")
        _check_scalar(prefix + "gd", self.gd, positive=True, unit=" m^3", n_cars=B)
        _track_arguments(self.speed, self.dt, self.layout, self.wheelbase, self.n0, self.f0, n_cars=B,
                         prefix=prefix)
        for name, low in (("n_steps", 1), ("history", 2)):
            check_count(prefix + name, getattr(self, name), low)
        if self.layout == "delayed" and _concrete(self.speed) is not None \
                and _concrete(self.wheelbase) is not None:
            delay = _rear_delay(self.speed, self.wheelbase, self.dt)
            if self.history < _min_history(delay):
                raise ValueError(f"{prefix}history = {self.history} is too short for the rear wheels' "
                                 f"delay of up to {delay:g} samples (wheelbase / (speed dt)); allowed: "
                                 f"an integer >= {_min_history(delay)} (iso8608_stream sets it)")
        return self

    def ou_coefficients(self, dtype):
        """The exact discretisation of each car's Ornstein-Uhlenbeck road over one step.

        Args:
            dtype: the float type of the result.

        Returns:
            ``(a, b, ds)``, each of the batch's shape: the decay ``exp(-alpha ds)`` [-], the noise gain
            [m per unit normal] and the distance travelled in one step ``ds`` [m].
        """
        alpha, sigma = _ou_coefficients(self.gd, self.n0, self.f0)
        ds = self.speed.astype(dtype) * self.dt
        a = jnp.exp(-alpha * ds).astype(dtype)
        b = (sigma * jnp.sqrt(-jnp.expm1(-2.0 * alpha * ds) / (2.0 * alpha))).astype(dtype)
        return a, b, ds

    def init(self, dtype, ahead: int = 0):
        """Road state at t = 0: every track at 0, the history flat.

        Args:
          dtype: float dtype of the state.
          ahead: samples every chunk reaches beyond its end (static; a road preview's), drawn now
            for the first chunk.

        Returns:
          The state: ``last`` (n_tracks, B) and, for ``"delayed"``, ``hist`` (history, 2, B) [m];
          with ``ahead``, ``tracks``: the tracks' samples from ``-history + 1`` (``"delayed"``) or
          0 (``"independent"``) to ``ahead``, (history + ahead or 1 + ahead, n_tracks, B) [m].
        """
        B = self.gd.shape[-1]
        if ahead:
            drawn = self._draw(jnp.zeros((self.n_tracks, B), dtype), 0, ahead)     # samples 1 .. ahead
            kept = self.history if self.layout == "delayed" else 1
            return dict(tracks=jnp.concatenate([jnp.zeros((kept, self.n_tracks, B), dtype), drawn], axis=0))
        state = dict(last=jnp.zeros((self.n_tracks, B), dtype))
        if self.layout == "delayed":
            state["hist"] = jnp.zeros((self.history, 2, B), dtype)
        return state

    def _draw(self, last, start, length: int):
        """The tracks' next ``length`` samples after ``last`` (the sample ``start``), (length, n, B)."""
        dtype = last.dtype
        if not length:
            return jnp.zeros((0,) + last.shape, dtype)
        a, b, _ = self.ou_coefficients(dtype)
        xi = jax.vmap(lambda k: track_noise(k, start, length, self.n_tracks, dtype), out_axes=-1)(
            jax.random.wrap_key_data(jnp.moveaxis(self.keys, -1, 0)))        # (length, n, B)

        def ou(s, x):
            s = a * s + b * x
            return s, s

        return jax.lax.scan(ou, last, xi)[1]

    def _rear(self, ext, first: int, count: int, dtype):
        """The rear wheels' heights at ``count`` samples whose front samples sit at ``ext[first:]``
        (``ext``: front-track samples, (n, 2, B), at least ``history - 1`` of them before ``first``)."""
        _, _, ds = self.ou_coefficients(dtype)
        whole, frac = split_delay(self.wheelbase.astype(dtype) / ds, dtype, self.history - 2)
        # the rear reads the track `shift` samples back, between samples whole and whole + 1 back
        i0 = first + jnp.arange(count)[:, None] - whole[None, :]                 # (count, B)
        take = lambda i: jnp.take_along_axis(ext, jnp.clip(i, 0, ext.shape[0] - 1)[:, None, :], 0)  # noqa: E731
        return (1 - frac) * take(i0) + frac * take(i0 - 1)                       # (count, 2, B)

    def _chunk_ahead(self, state, start, length: int, ahead: int):
        """:meth:`chunk` for a road preview: the samples ``start .. start + length + ahead``."""
        tracks = state["tracks"]
        dtype = tracks.dtype
        new = self._draw(tracks[-1], start + ahead, length)        # samples start + ahead + 1 ..
        ext = jnp.concatenate([tracks, new], axis=0)
        count = length + 1 + ahead
        kept = tracks.shape[0]
        if self.layout == "independent":
            return ext, dict(tracks=ext[-kept:])
        first = self.history - 1                                   # the sample `start` in ext
        front = ext[first:first + count]
        rear = self._rear(ext, first, count, dtype)
        q = jnp.stack([front[:, 0], front[:, 1], rear[:, 0], rear[:, 1]], axis=1)
        return q, dict(tracks=ext[-kept:])

    def first(self, dtype):
        """The road at t = 0 (flat: every track starts at 0).

        Args:
          dtype: float dtype of the result.

        Returns:
          Zeros, shape (4, B) [m].
        """
        return jnp.zeros((4, self.gd.shape[-1]), dtype)

    def chunk(self, state, start, length: int, ahead: int = 0):
        """Road samples ``start .. start + length`` and the next state.

        Args:
          state: the road state (:meth:`init`, or the previous chunk's).
          start: the first sample's index (may be traced); must continue from the previous chunk.
          length: steps in the chunk, static.
          ahead: samples beyond the chunk's end (static; the ``ahead`` of :meth:`init`), drawn one
            chunk before they are driven on.

        Returns:
          ``(q, state)``: the heights, shape ``(length + 1 + ahead, 4, B)`` [m], and the next state.
        """
        if ahead:
            return self._chunk_ahead(state, start, length, ahead)
        dtype = state["last"].dtype
        ds = self.ou_coefficients(dtype)[2]
        new = self._draw(state["last"], start, length)                      # (length, n, B)
        last = new[-1] if length else state["last"]
        tracks = jnp.concatenate([state["last"][None], new], axis=0)         # samples start..end
        if self.layout == "independent":
            return tracks, dict(last=last)
        hist = state["hist"]                                  # front samples start-H+1 .. start
        ext = jnp.concatenate([hist, new], axis=0)            # start-H+1 .. start+length
        H = self.history
        whole, frac = split_delay(self.wheelbase.astype(dtype) / ds, dtype, H - 2)
        # sample start + j (j = 0..length) sits at ext[H - 1 + j]; the rear reads it `shift` back
        j = jnp.arange(length + 1)[:, None]
        i0 = H - 1 + j - whole[None, :]                                       # (length+1, B)
        take = lambda i: jnp.take_along_axis(ext, jnp.clip(i, 0, ext.shape[0] - 1)[:, None, :], 0)  # noqa: E731
        rear = (1 - frac) * take(i0) + frac * take(i0 - 1)                    # (length+1, 2, B)
        q = jnp.stack([tracks[:, 0], tracks[:, 1], rear[:, 0], rear[:, 1]], axis=1)
        return q, dict(last=last, hist=ext[-H:])


def stream_history(speed, wheelbase, dt: float) -> int:
    """The front-track history :func:`iso8608_stream` keeps by default for these cars.

    The rear wheels' longest delay plus two, plus one sample of margin
    (:meth:`ISO8608Stream.validate` recomputes the delay from the stored values, which a caller may
    cast to another float; ``sweep.py`` casts them to the run's dtype). A longer history gives the
    same road; batches of different speeds given the history of the slowest of them share one
    compiled program (the history is a static size).

    Args:
      speed: vehicle speed [m/s], a concrete scalar or array, one per car.
      wheelbase: ``a + b`` [m], a concrete scalar or array, one per car.
      dt: sample interval [s].

    Returns:
      The history length [samples].
    """
    f = jnp.result_type(float)
    speed, wheelbase = np.asarray(jnp.asarray(speed, f)), np.asarray(jnp.asarray(wheelbase, f))
    return _min_history(_rear_delay(speed, wheelbase, dt)) + 1


def iso8608_stream(keys, road_class, speed, duration, dt, layout: str = "delayed", *, wheelbase=3.1,
                   n0: float = 0.1, f0: float = 0.01, history: int | None = None) -> ISO8608Stream:
    """Build an :class:`ISO8608Stream` for B cars, validated like :func:`iso8608`.

    The same checks as :func:`iso8608`, element by element (a whole number of steps and the bounds
    of :mod:`jaxsusp.limits` included), plus the keys' shape, the per-car values' length and the
    memory of the rear wheels' history. The run's length is checked where it runs
    (:func:`jaxsusp.simulate_metrics`).

    Args:
      keys: one key per car: (B,) typed keys or a (B, 2) uint32 array of key data (e.g.
        ``jax.random.split(key, B)``).
      road_class: a class letter ``'A'`` .. ``'H'`` or ``Gd(n0)`` [m^3], a scalar or one per car
        (B,), concrete.
      speed: vehicle speed [m/s], a scalar or one per car (B,), concrete.
      duration: simulated time [s], static, a whole number of steps of ``dt``.
      dt: sample interval [s], static.
      layout: ``"delayed"`` (default) or ``"independent"``, static (see :func:`iso8608`).
      wheelbase: ``a + b`` [m], a scalar or one per car (B,), concrete.
      n0: ISO reference spatial frequency [cycles/m].
      f0: spatial cut-off [cycles/m].
      history: front-track samples kept for the rear wheels, an integer of at least
        :func:`stream_history` of these cars (the default). It is a static size of the compiled
        rollout and does not change the road: batches of other speeds given the same (the
        largest) history run one program.

    Returns:
      The stream, its leaves per car (B,).

    Raises:
      ValueError: naming the parameter, where one is out of range, of the wrong length or shape,
        or traced.
      jaxsusp.limits.LimitError: (a ``ValueError``) a step, speed or duration out of bounds, or a
        history that would not fit in memory.
    """
    keys = _stream_keys(keys)
    B = keys.shape[0]
    for name, value in (("speed", speed), ("wheelbase", wheelbase), ("n0", n0), ("f0", f0)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(f"{name} is traced, but iso8608_stream needs concrete values (speed and "
                             f"wheelbase set the front-track history the rear wheels read, n0 and f0 "
                             f"are static): build the stream outside jax.jit / jax.vmap")
    gd, duration, dt, layout = _iso8608_arguments(road_class, speed, duration, dt, layout, wheelbase,
                                                  n0, f0, n_cars=B)
    n_steps = _num_samples(duration, dt, whole=True) - 1
    f = jnp.result_type(float)
    gd = jnp.broadcast_to(jnp.asarray(gd, f), (B,))
    speed = jnp.broadcast_to(jnp.asarray(speed, f), (B,))
    wheelbase = jnp.broadcast_to(jnp.asarray(wheelbase, f), (B,))
    needed = stream_history(speed, wheelbase, dt)
    if history is None:
        history = needed
    elif isinstance(history, (bool, np.bool_)) or not isinstance(history, (int, np.integer)) or history < needed:
        raise ValueError(f"history = {history!r} must be an integer >= {needed} for these cars (the rear "
                         f"wheels' delay of up to {_rear_delay(speed, wheelbase, dt):g} samples, wheelbase / "
                         f"(speed dt), plus 3), or None for that minimum")
    # the rollout holds the history, the history joined to a chunk, and the rear wheels' reads of it
    limits.check_memory(3.0 * int(history) * 2 * B * jnp.dtype(f).itemsize,
                        f"the rear wheels' road history of {int(history)} samples x {B} cars", "speed",
                        advice="raise speed or dt, or shorten wheelbase (the history spans wheelbase / (speed dt) "
                               "samples), or pass fewer keys")
    return ISO8608Stream(keys=keys.T, gd=gd, speed=speed, wheelbase=wheelbase, n0=float(n0), f0=float(f0),
                         dt=dt, n_steps=n_steps, layout=layout, history=int(history))
