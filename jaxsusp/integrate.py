"""Fixed-step RK4 with a first-order-hold input (the scan around it lives in :mod:`jaxsusp.simulate`)."""

from __future__ import annotations

from typing import Callable

import jax

__all__ = ["rk4_step"]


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
