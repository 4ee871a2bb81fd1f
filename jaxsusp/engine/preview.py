"""The road preview a controller declares (:class:`~jaxsusp.controllers.Preview`): its checks, and the
window of coming road heights the rollout hands ``update`` in ``obs.preview``.

A road source draws (or slices) ``n_sub * H`` samples beyond each chunk (its ``chunk(..., ahead=)``);
:func:`window` cuts wheel ``i``'s heights at ``j = 1 .. H`` control periods ahead out of them, adds the
measurement noise and sets to 0 what the preview's sources do not reach (:func:`known`): the front wheels
``L / (v dt)`` road samples ahead (the look-ahead sensor), the rear wheels the whole samples of their
delay behind the front ones and ``L / (v dt)`` more (``wheelbase``), at the road's speed ``v``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers.base import Controller, Preview
from ..road import ISO8608Stream, split_delay, track_noise

__all__ = ["preview_of", "check_preview", "known", "noise_keys", "chunk_noise", "window", "NOISE_TAG"]

#: folded into a road's key for its preview's measurement noise (the road itself draws from the key)
NOISE_TAG = 0x50524556


def preview_of(controller: Controller) -> Preview | None:
    """The road preview ``controller`` declares.

    Args:
      controller: any controller.

    Returns:
      Its :class:`~jaxsusp.controllers.Preview`, or None.

    Raises:
      TypeError: a ``preview`` attribute that is neither a ``Preview`` nor None, naming it.
    """
    preview = getattr(controller, "preview", None)
    if preview is not None and not isinstance(preview, Preview):
        raise TypeError(f"{type(controller).__name__}.preview = {preview!r:.60} must be a "
                        f"jaxsusp.controllers.Preview or None (static configuration)")
    return preview


def check_preview(controller: Controller, road: Any, speed: Any, preview_key: Any) -> Preview | None:
    """An entry point's checks of a controller's preview against its road, before anything compiles.

    Args:
      controller: the controller.
      road: the road: samples (an array) or an :class:`~jaxsusp.road.ISO8608Stream`.
      speed: the entry point's ``speed`` [m/s] (an array road's), or None.
      preview_key: the entry point's ``preview_key`` (an array road's noise), or None.

    Returns:
      The preview, or None.

    Raises:
      ValueError: wheelbase preview on a stream of the independent layout (naming
        ``Preview.wheelbase``); an array road with preview but no ``speed``, or with measurement
        noise but no ``preview_key`` (naming it); ``speed`` or ``preview_key`` given to a stream,
        or a ``speed`` not positive and finite.
      TypeError: ``controller.preview`` is not a ``Preview``.
    """
    preview = preview_of(controller)
    stream = isinstance(road, ISO8608Stream)
    if stream and (speed is not None or preview_key is not None):
        given = "speed" if speed is not None else "preview_key"
        raise ValueError(f"{given} is for an array road; a road stream carries its own speeds and keys "
                         f"(iso8608_stream's speed and keys); allowed: {given}=None")
    if preview is None:
        return None
    owner = f"{type(controller).__name__}.preview"
    if stream:
        if preview.wheelbase and road.layout != "delayed":
            raise ValueError(f"{owner}.wheelbase = True on a road of layout {road.layout!r}, whose rear tracks "
                             f"are not the front ones; allowed: wheelbase preview on layout='delayed', or "
                             f"wheelbase=False")
        return preview
    if speed is None:
        raise ValueError(f"speed is None, but {owner} = {preview} needs the road's speed to convert its "
                         f"look-ahead and the wheelbase to samples; allowed: the array road's speed [m/s] "
                         f"(speed=...), a scalar or one per car")
    if not isinstance(speed, jax.core.Tracer):
        v = np.asarray(speed, dtype=float)
        if not np.all(np.isfinite(v) & (v > 0)):
            raise ValueError(f"speed = {speed!r} is out of range; allowed: finite and > 0 [m/s]")
    if preview.noise > 0 and preview_key is None:
        raise ValueError(f"preview_key is None, but {owner}.noise = {preview.noise:g} m draws measurement "
                         f"noise; allowed: a jax.random key (car b of the batch draws from fold_in(key, b))")
    return preview


def noise_keys(preview_key, size: int) -> jax.Array:
    """Key data (2, B) of an array road's cars: car ``b`` from ``fold_in(preview_key, b)``.

    Args:
      preview_key: one ``jax.random`` key (typed, or uint32 key data).
      size: the batch's size B.

    Returns:
      The key data, one column per car.
    """
    key = preview_key
    if not jnp.issubdtype(getattr(key, "dtype", np.float64), jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    keys = jax.vmap(lambda b: jax.random.fold_in(key, b))(jnp.arange(size))
    return jax.random.key_data(keys).T


def known(preview: Preview, speed, wheelbase, dt: float, n_sub: int, dtype) -> jax.Array:
    """Which entries of the window a preview's sources reach, as 1.0 and 0.0.

    Args:
      preview: the preview.
      speed: the road's speed per car [m/s], (B,) or (1,).
      wheelbase: the rear wheels' distance behind the front ones per car [m], (B,) or (1,).
      dt: the road's step [s].
      n_sub: road steps per control period.
      dtype: float dtype of the result.

    Returns:
      The mask, shape (H, 4, B or 1): 1 where wheel ``i``'s road ``j`` periods ahead is known.
    """
    ds = jnp.asarray(speed, dtype) * dt                       # road travelled per step [m]
    ahead = (jnp.arange(1, preview.samples + 1) * n_sub).astype(dtype)[:, None]        # (H, 1) road steps
    sensor = preview.lookahead / ds                            # (B,) road steps the sensor sees ahead
    tol = 1e-4                              # a reach within round-off (float32 included) of a whole step counts it
    front = ahead <= sensor + tol
    if preview.wheelbase:
        whole, _ = split_delay(jnp.asarray(wheelbase, dtype) / ds, dtype, np.iinfo(np.int32).max // 2)
        rear = ahead <= whole.astype(dtype) + sensor + tol
    else:
        rear = jnp.zeros_like(front)
    return jnp.stack([front, front, rear, rear], axis=1).astype(dtype)


def window(q_ext: jax.Array, noise_ext: jax.Array | None, mask: jax.Array, offset, preview: Preview,
           n_sub: int) -> jax.Array:
    """The preview at one control instant, cut out of a chunk's samples.

    Args:
      q_ext: the chunk's road samples and ``n_sub * H`` beyond, (length + 1 + n_sub H, 4, B) [m].
      noise_ext: unit normals of the same shape (:func:`chunk_noise`), or None without noise.
      mask: :func:`known`'s mask (H, 4, B or 1).
      offset: the control instant's sample within the chunk (traced int).
      preview: the preview.
      n_sub: road steps per control period.

    Returns:
      ``obs.preview``, shape (H, 4, B) [m].
    """
    size = n_sub * (preview.samples - 1) + 1
    ahead = jax.lax.dynamic_slice_in_dim(q_ext, offset + n_sub, size, 0)[::n_sub]
    if noise_ext is not None:
        ahead = ahead + preview.noise * jax.lax.dynamic_slice_in_dim(noise_ext, offset + n_sub, size, 0)[::n_sub]
    return ahead * mask


def chunk_noise(keys, start, length: int, dtype) -> jax.Array:
    """Unit normals for the road samples ``start .. start + length - 1`` of every car and wheel.

    Drawn per absolute sample (:func:`jaxsusp.road.track_noise`) from ``fold_in(key, NOISE_TAG)`` of
    each car's key, so they do not depend on the chunk length or the batch split.

    Args:
      keys: key data per car, (k, B) uint32.
      start: the first sample (traced int).
      length: samples, static.
      dtype: float dtype of the result.

    Returns:
      The normals, shape (length, 4, B).
    """
    per_car = jax.vmap(lambda k: jax.random.fold_in(k, NOISE_TAG))(
        jax.random.wrap_key_data(jnp.moveaxis(jnp.asarray(keys, jnp.uint32), -1, 0)))
    return jax.vmap(lambda k: track_noise(k, start, length, 4, dtype), out_axes=-1)(per_car)
