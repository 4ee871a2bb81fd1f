"""Fixed-step RK4 with a first-order-hold input, and a checkpointed ``lax.scan``."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "chunked_scan"]


def _axpy(x, k, s):
    return jax.tree_util.tree_map(lambda xi, ki: xi + s * ki, x, k)


def rk4_step(f: Callable, x, q0, q1, dt: float):
    """One classical RK4 step of ``dx/dt = f(x, q(t))`` with ``q`` linear between samples.

    The road is sampled at the step ends (``q0`` at t, ``q1`` at t + dt) and linearly interpolated
    inside: stages 2 and 3 see ``(q0 + q1)/2``. Holding ``q0`` over the step instead costs 3-5% in
    body acceleration on a bump at dt = 1 ms (the road velocity is then wrong by half a step);
    interpolating costs 0.02%.

    Returns ``(x_next, k1)``; ``k1 = f(x, q0)`` is the derivative at the start of the step, which
    the rollout records as the accelerations at that sample for free.
    """
    qm = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), q0, q1)
    k1 = f(x, q0)
    k2 = f(_axpy(x, k1, 0.5 * dt), qm)
    k3 = f(_axpy(x, k2, 0.5 * dt), qm)
    k4 = f(_axpy(x, k3, dt), q1)
    x_next = jax.tree_util.tree_map(
        lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
    return x_next, k1


def chunked_scan(body: Callable, carry, xs, length: int, chunk: int | None = None):
    """``lax.scan(body, carry, xs)`` whose reverse-mode memory is bounded by checkpointing.

    With ``chunk = None`` this is a plain scan. Otherwise the steps are grouped into chunks of
    ``chunk`` steps, each wrapped in :func:`jax.checkpoint`: the backward pass stores the carry only
    at chunk boundaries and recomputes each chunk once, so the memory of a gradient grows like
    ``length/chunk + chunk`` carries instead of ``length`` sets of residuals. A remainder shorter
    than a chunk runs as its own scan. Outputs are identical to the plain scan.
    """
    if chunk is None or chunk >= length:
        return jax.lax.scan(body, carry, xs, length=length)
    n_chunks, rem = divmod(length, chunk)
    head = jax.tree_util.tree_map(lambda a: a[: n_chunks * chunk].reshape((n_chunks, chunk) + a.shape[1:]), xs)

    @jax.checkpoint
    def run_chunk(c, x_chunk):
        return jax.lax.scan(body, c, x_chunk, length=chunk)

    carry, ys = jax.lax.scan(run_chunk, carry, head, length=n_chunks)
    ys = jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:]), ys)
    if rem:
        tail = jax.tree_util.tree_map(lambda a: a[n_chunks * chunk:], xs)
        carry, ys_tail = jax.lax.scan(body, carry, tail, length=rem)
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], axis=0), ys, ys_tail)
    return carry, ys
