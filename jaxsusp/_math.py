"""Smooth, gradient-safe elementary functions used by the physics."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["signed_sqrt", "matvec", "saturate", "positive_or_one"]

def signed_sqrt(v, eps: float):
    """``v / sqrt(|v| + eps)``: equals ``sqrt(|v|) * sgn(v)`` for |v| >> eps, finite slope at 0.

    Args:
      v: any array (units u).
      eps: the regulariser (units u), > 0.

    Returns:
      The array, ``v``'s shape (units u^1/2).
    """
    return v * jax.lax.rsqrt(jnp.abs(v) + eps)


def matvec(M, v):
    """Apply a small matrix to a batch-last vector.

    ``M`` has shape (r, c) or (r, c, B) (a matrix per batch element, when the parameters it is
    built from are batched); ``v`` has shape (c, ...) with, in the batched case, B last. The
    unbatched case is a dot product, which XLA keeps as its own kernel: that stops the fusion pass
    from duplicating the whole RK4 stage into every consumer, which makes the elementwise form
    much slower.

    Args:
      M: the matrix, shape (r, c) or (r, c, B).
      v: the vector, shape (c, ...) (with B last where ``M`` is batched).

    Returns:
      ``M v``, shape (r, ...).
    """
    if M.ndim == 2:
        return jnp.tensordot(M, v, axes=1)
    return jnp.einsum("ijb,j...b->i...b", M, v)


def positive_or_one(x):
    """``(x > 0, where(x > 0, x, 1))``: the mask and a stand-in that is safe to divide by.

    For laws with a limit at ``x = 0`` (a lag time constant of 0 is the ideal actuator): the
    caller selects the limit with the mask, and the untaken branch, evaluated on 1 instead of 0,
    stays finite, so ``where`` passes no NaN into the gradient.

    Args:
      x: any array.

    Returns:
      ``(mask, safe)``, each ``x``'s shape.
    """
    positive = x > 0
    return positive, jnp.where(positive, x, jnp.ones_like(x))


def saturate(u, u_max):
    """Clip actuator forces to ``[-u_max, u_max]``; ``u_max=None`` means no limit.

    Args:
      u: forces [N], any shape.
      u_max: the limit [N], broadcast against ``u``, or None.

    Returns:
      The clipped forces [N].
    """
    if u_max is None:
        return u
    return jnp.clip(u, -u_max, u_max)
