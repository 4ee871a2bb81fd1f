"""The kernel's FFI calls: the rollout with its statistics, its own adjoint as a custom VJP, and the
road stream's samples and noise as the kernel draws them."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics
from .build import NOISE_TARGET, ROAD_TARGETS, TARGETS, VJP_TARGETS, available
from .layout import KINDS, ROWS, _car_rows, _controller_rows, _no_stream, _road_constants, _stream_attrs, filter_bank

__all__ = ["ADJOINT_CHECKPOINT", "rollout_statistics", "road_samples", "road_noise"]

#: samples between the adjoint's checkpoints (adjoint.h): memory (L / K + 1) x (the state's rows) per car,
#: and a replay buffer of K samples per worker thread
ADJOINT_CHECKPOINT = 32


def rollout_statistics(params, controller, road, dt: float, x0, *, n_sub: int, k0: int, weighted: bool, bands,
                       travel_limit, force_limit, batch_first: bool = False,
                       threads: int = 1, adjoint: bool = False) -> dict:
    """The car's rollout under ``controller`` with :func:`jaxsusp.streaming.streaming_summary`'s statistics.

    Args:
      params: batch-last :class:`~jaxsusp.VehicleParams`.
      controller: a prepared, batch-last controller that :func:`unsupported` accepts.
      road: road samples (T, 4, B or 1), or (B or 1, T, 4) with ``batch_first``, or an
        :class:`jaxsusp.road.ISO8608Stream`, which the kernel draws itself (JAX's threefry bits for
        the same keys, so the same road to float32 rounding of the normals; see rollout.cc).
      dt: step [s].
      x0: :class:`~jaxsusp.model.CarState` with blocks (n, B).
      n_sub: steps per control period.
      k0: the warm-up steps excluded from the statistics.
      weighted: as :func:`~jaxsusp.streaming.streaming_summary`.
      bands: as :func:`~jaxsusp.streaming.streaming_summary` ([Hz]).
      travel_limit: as :func:`~jaxsusp.streaming.streaming_summary` ([m] or None).
      force_limit: as :func:`~jaxsusp.streaming.streaming_summary` ([N] or None).
      batch_first: ``road`` samples are (B or 1, T, 4).
      threads: worker threads of the kernel (the cars' results do not depend on it).
      adjoint: reverse-mode derivatives by the kernel's own adjoint (adjoint.h: checkpoints every
        ``ADJOINT_CHECKPOINT`` samples, segments replayed backwards), for the car's, the controller's
        and the initial state's values; the road gets no cotangent (a stream is drawn into samples
        first), so only where the road is not differentiated (``simulate_metrics`` checks).

    Returns:
      The accumulator state of ``streaming_summary`` (its ``finalize`` gives the metrics).

    Raises:
      RuntimeError: the kernel is not available (why not).
    """
    ok, why = available()              # builds and registers the kernel on first use
    if not ok:
        raise RuntimeError(why)
    dtype = x0.body.dtype
    B = x0.body.shape[-1]
    target = TARGETS[np.dtype(dtype).name][0]
    sos, chains, quartic, rows, n_rows = filter_bank(dt, weighted, bands)
    if isinstance(road, (jax.Array, np.ndarray)):
        q_first = road[:, 0] if batch_first else road[0]                  # (B or 1, 4) or (4, B or 1)
        q_first = jnp.broadcast_to(q_first.T if batch_first else q_first, (4, B)).astype(dtype)
    else:
        q_first = jnp.broadcast_to(road.first(dtype), (4, B))
    kind, ctl, cstate, flags, n_mf, model_eps = _controller_rows(controller, params, x0, q_first,
                                                                 dt * n_sub, B, dtype)
    consts = (_car_rows(params, B, dtype), ctl, jnp.asarray(sos, dtype), jnp.asarray(chains))
    x = x0.to_vector()
    acc = jnp.zeros((n_rows, B), dtype)
    filt = jnp.zeros((len(sos), 2, B), dtype)
    bad = jnp.full((B,), -1, jnp.int32)
    attrs = dict(dt=np.float64(dt), eps=np.float64(params.damper_eps), k0=np.int64(k0),
                 travel_limit=np.float64(travel_limit or 0.0), force_limit=np.float64(force_limit or 0.0),
                 div_defl=np.float64(metrics.DIVERGENCE_DEFLECTION),
                 quartic_chain=np.int64(quartic), quartic_row=np.int64(rows.get("w4", 0)),
                 threads=np.int64(threads), kind=np.int64(kind), n_sub=np.int64(n_sub), flags=np.int64(flags),
                 n_mf=np.int64(n_mf), model_eps=np.float64(model_eps))
    shapes = (jax.ShapeDtypeStruct(x.shape, dtype), jax.ShapeDtypeStruct(acc.shape, dtype),
              jax.ShapeDtypeStruct(filt.shape, dtype), jax.ShapeDtypeStruct(bad.shape, jnp.int32),
              jax.ShapeDtypeStruct(cstate.shape, dtype))
    generated = not isinstance(road, (jax.Array, np.ndarray))
    stream = (road.n_tracks, road.history, road.n_steps) if generated else None
    if adjoint:
        # a stream is drawn by the kernel's forward pass, which keeps its tracks for the adjoint's
        # replay; a caller's layout or a shared road is made (L + 1, 4, B)
        if generated:
            road = _road_constants(road, dtype)
        else:
            road = jnp.moveaxis(road, 0, -1) if batch_first else road
            road = jnp.broadcast_to(road.astype(dtype), road.shape[:2] + (B,))
        cfg = _AdjointConfig(np.dtype(dtype).name, tuple(sorted(attrs.items())), tuple(shapes), stream)
        x, acc, filt, bad, _ = _adjoint_kernel(cfg, road, consts[0], consts[1], cstate, x, acc, filt, bad,
                                               consts[2], consts[3])
    else:
        kernel = jax.ffi.ffi_call(target, shapes + (jax.ShapeDtypeStruct((1, 1, 1), dtype),) * 2,
                                  vmap_method="sequential")
        if generated:                 # an ISO8608Stream: the kernel draws the road itself, in one call
            gen = _road_constants(road, dtype)
            road = jnp.zeros((1, 4, 1), dtype)              # not read
        else:
            gen = _no_stream(dtype)
        # a road with a batch axis of 1 (one road for every car) is read with a zero stride: no copy
        x, acc, filt, bad, _, _, _ = kernel(road.astype(dtype), x, consts[0], acc, filt, bad, consts[1], cstate,
                                         consts[2], consts[3], jnp.zeros((1,), jnp.int32), *gen,
                                         with_last=np.int64(1), batch_first=np.int64(batch_first and not generated),
                                         ckpt_every=np.int64(0), **attrs, **_stream_attrs(stream))
    st = {name: (acc[r[0]:r[1]] if isinstance(r, tuple) else acc[r]) for name, r in ROWS.items()}
    st["bad_step"] = bad
    if weighted:
        st["w_sq"] = acc[jnp.asarray(rows["w_sq"])]
        st["w4"] = acc[rows["w4"]]
    st["bands"] = [(None, acc[jnp.asarray(r)]) for r in rows["bands"]]
    if travel_limit is None:
        del st["travel_ex"]
    if force_limit is None:
        del st["force_ex"]
    return st


def road_samples(road, dtype, threads: int = 1):
    """The samples of a road stream as the kernel draws them inside a rollout (the XLA engine's forward
    mode reads these, so both modes differentiate the same road).

    Args:
      road: an :class:`~jaxsusp.road.ISO8608Stream` of B cars and L steps.
      dtype: float32 or float64.
      threads: worker threads of the kernel (the samples do not depend on it).

    Returns:
      The road heights [m], (L + 1, 4, B).
    """
    keys, consts, whole = _road_constants(road, dtype)
    out = jax.ShapeDtypeStruct((road.n_steps + 1, 4, keys.shape[1]), dtype)
    call = jax.ffi.ffi_call(ROAD_TARGETS[np.dtype(dtype).name][0], out, vmap_method="sequential")
    return call(keys, consts, whole, road_tracks=np.int64(road.n_tracks), road_history=np.int64(road.history),
                threads=np.int64(threads))


class _AdjointConfig(NamedTuple):
    """The static part of an adjoint kernel call (hashable: a custom_vjp's nondiff argument); ``stream``
    (tracks, history, steps) where the kernel draws the road (then ``road`` is :func:`_road_constants`'
    tuple), None for given samples (L + 1, 4, B)."""

    dtype: str
    attrs: tuple
    shapes: tuple
    stream: tuple | None


def _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, ckpt_every):
    """The kernel's forward pass: the five outputs, the checkpoints every ``ckpt_every`` samples (0:
    none) and, for a stream with checkpoints, the tracks it drew (L + 1, n_tracks, B)."""
    dtype = np.dtype(cfg.dtype)
    attrs = dict(cfg.attrs)
    B = x.shape[1]
    if cfg.stream:
        L = cfg.stream[2]
        gen, q = road, jnp.zeros((1, 4, 1), dtype)                # q not read
    else:
        L = road.shape[0] - 1
        gen, q = _no_stream(dtype), road
    n_ck = (L // ckpt_every + 1) if ckpt_every else 1
    nck = (14 + 4 + acc.shape[0] + 2 * filt.shape[0] + cst.shape[0] * (attrs["kind"] == KINDS["PSMC"])
           if ckpt_every else 1)
    ck_shape = (n_ck, nck, B) if ckpt_every else (1, 1, 1)
    tr_shape = (L + 1, cfg.stream[0], B) if cfg.stream and ckpt_every else (1, 1, 1)
    kernel = jax.ffi.ffi_call(TARGETS[cfg.dtype][0], cfg.shapes + (jax.ShapeDtypeStruct(ck_shape, dtype),
                                                                   jax.ShapeDtypeStruct(tr_shape, dtype)),
                              vmap_method="sequential")
    return kernel(q, x, car, acc, filt, bad, ctl, cst, sos, chains, jnp.zeros((1,), jnp.int32), *gen,
                  with_last=np.int64(1), batch_first=np.int64(0), ckpt_every=np.int64(ckpt_every),
                  **_stream_attrs(cfg.stream), **attrs)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _adjoint_kernel(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains):
    return _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, 0)[:5]


def _adjoint_fwd(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains):
    out = _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, ADJOINT_CHECKPOINT)
    # the replay's road: the stream's tracks as drawn (and its constants), or the given samples
    replay = (out[6],) + tuple(road[1:]) if cfg.stream else (road,)
    return out[:5], (replay, car, ctl, cst, x, acc, filt, bad, sos, chains, out[5])


def _adjoint_bwd(cfg, res, cts):
    replay, car, ctl, cst, x, acc, filt, bad, sos, chains, ckpt = res
    ct_x, ct_acc, ct_filt, _, ct_cst = cts
    dtype = np.dtype(cfg.dtype)
    attrs = dict(cfg.attrs)
    keep = ("dt", "eps", "k0", "travel_limit", "force_limit", "quartic_chain", "quartic_row", "threads", "kind",
            "n_sub", "flags", "n_mf", "model_eps")
    outs = tuple(jax.ShapeDtypeStruct(a.shape, dtype) for a in (x, car, acc, filt, ctl, cst))
    call = jax.ffi.ffi_call(VJP_TARGETS[cfg.dtype][0], outs, vmap_method="sequential")
    if cfg.stream:
        q, rconst, rwhole = replay
        road_ct = (_float0((2, x.shape[1])), jnp.zeros_like(rconst), _float0(rwhole.shape))
    else:
        (q,) = replay
        _, rconst, rwhole = _no_stream(dtype)
        road_ct = jnp.zeros_like(q)
    lx0, lcar, lacc0, lfilt0, lctl, lcst0 = call(
        q, car, ctl, sos, chains, ckpt, ct_x.astype(dtype), ct_acc.astype(dtype), ct_filt.astype(dtype),
        ct_cst.astype(dtype), rconst, rwhole, ckpt_every=np.int64(ADJOINT_CHECKPOINT),
        road_tracks=np.int64(cfg.stream[0] if cfg.stream else 0), **{k: attrs[k] for k in keep})
    if attrs["kind"] != KINDS["PSMC"]:
        lcst0 = jnp.zeros_like(cst)                  # the placeholder row of a stateless controller
    return (road_ct, lcar, lctl, lcst0, lx0, lacc0, lfilt0, _float0(bad.shape), jnp.zeros_like(sos),
            _float0(chains.shape))


def _float0(shape):
    """The cotangent of an integer array of ``shape``."""
    return np.zeros(shape, jax.dtypes.float0)


_adjoint_kernel.defvjp(_adjoint_fwd, _adjoint_bwd)


def road_noise(keys, start: int, length: int, n_tracks: int):
    """The standard normal road increments the kernel draws for a road stream (a check of its generator).

    What :func:`jaxsusp.road.track_noise` draws with ``jax.random``: bit for bit in the threefry bits,
    to float32 rounding in the normals.

    Args:
      keys: key data (2, B) uint32, one key per car.
      start: the first sample.
      length: the number of samples.
      n_tracks: tracks per car.

    Returns:
      The increments, (length, n_tracks, B) float32, at samples ``start .. start + length - 1``.

    Raises:
      RuntimeError: the kernel is not available (why not).
    """
    ok, why = available()
    if not ok:
        raise RuntimeError(why)
    keys = jnp.asarray(keys, jnp.uint32)
    out = jax.ShapeDtypeStruct((length, n_tracks, keys.shape[1]), jnp.float32)
    return jax.ffi.ffi_call(NOISE_TARGET[0], out)(keys, start=np.int64(start), n_tracks=np.int64(n_tracks))
