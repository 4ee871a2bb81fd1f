"""The fuzzy logic system of the article (eqs 27-37): Gaussian memberships, product inference,
normalised firing strengths, and the projected adaptive law.

Shapes are batch-last. For ``n_out`` outputs with two inputs each and ``n_mf`` memberships per
input there are ``n_mf**2`` rules per output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["memberships", "firing_strengths", "estimate", "adapt", "default_centres"]


def log_memberships(xi, centres, widths):
    """Logarithms of the Gaussian memberships ``F(x) = exp(-(x - p)^2 / (2 q^2))`` (eq 31).

    Args:
      xi: inputs (error, error rate), shape (n_out, 2, B).
      centres: the centres p, shape (n_out, 2, n_mf) or with a trailing batch axis B.
      widths: the widths q, shape (n_out, 2, n_mf) or with a trailing batch axis B.

    Returns:
      ``log F``, shape (n_out, 2, n_mf, B).
    """
    x = xi[:, :, None, :]
    p = centres if centres.ndim == 4 else centres[..., None]
    q = widths if widths.ndim == 4 else widths[..., None]
    return -0.5 * ((x - p) / q) ** 2


def memberships(xi, centres, widths):
    """The Gaussian memberships ``F(x)`` of eq 31.

    Args:
      xi: inputs (error, error rate), shape (n_out, 2, B).
      centres: the centres p, shape (n_out, 2, n_mf) or with a trailing batch axis B.
      widths: the widths q, shape (n_out, 2, n_mf) or with a trailing batch axis B.

    Returns:
      The memberships, shape (n_out, 2, n_mf, B), in ``(0, 1]``.
    """
    return jnp.exp(log_memberships(xi, centres, widths))


def firing_strengths(xi, centres, widths):
    """Normalised rule strengths ``mu(xi)`` (eq 30), one rule per pair of memberships.

    With product inference (eq 28) the rule strengths factorise, ``prod_ij = F1_i F2_j``, and so
    does their sum, ``sum_ij prod_ij = (sum_i F1_i)(sum_j F2_j)``: eq 30 is computed as the product
    of each input's memberships normalised over that input (two sums of 5 and 10 divisions instead
    of a sum of 25 and 25 divisions).
    Each input's memberships are also divided by their largest before the sum, which leaves the
    quotient unchanged: the best membership is then 1, so the sum never underflows. Written plainly
    it does (float32: 13 widths from every centre), and its derivative ``-prod / sum^2`` overflows
    before that, which made float32 gradients NaN on rare roads.

    Args:
      xi: inputs (error, error rate), shape (n_out, 2, B).
      centres: the centres p, shape (n_out, 2, n_mf) or with a trailing batch axis B.
      widths: the widths q, shape (n_out, 2, n_mf) or with a trailing batch axis B.

    Returns:
      The strengths, shape (n_out, n_mf**2, B); they sum to one over the rules.
    """
    log_m = log_memberships(xi, centres, widths)
    # the shift cancels in the quotient: no gradient needs to flow through it
    m = jnp.exp(log_m - jax.lax.stop_gradient(jnp.max(log_m, axis=2, keepdims=True)))
    m = m / jnp.sum(m, axis=2, keepdims=True)                    # each input's sum to one
    rules = m[:, 0, :, None, :] * m[:, 1, None, :, :]            # product inference (eq 28)
    return rules.reshape(rules.shape[0], -1, rules.shape[-1])


def estimate(w, mu):
    """Fuzzy estimate ``D_hat_i = w_i^T mu_i`` (eq 32).

    Args:
      w: weights, shape (n_out, n_rules, B).
      mu: rule strengths, shape (n_out, n_rules, B).

    Returns:
      The estimate, shape (n_out, B).
    """
    return jnp.sum(w * mu, axis=1)


def adapt(w, mu, sigma, rate, bound, dt):
    """One step of the adaptive law ``dw_i = lambda mu_i sigma_i`` (eq 37), then projection onto
    ``||w_i|| <= M0`` (eq 34).

    Args:
      w: weights, shape (n_out, n_rules, B).
      mu: rule strengths, shape (n_out, n_rules, B).
      sigma: the sliding variables, shape (n_out, B).
      rate: the adaptation rate lambda_mu.
      bound: the norm bound M0 of each output's weights.
      dt: the control period [s].

    Returns:
      The new weights, shape (n_out, n_rules, B).
    """
    w = w + dt * rate * mu * sigma[:, None, :]
    # written with the squared norm: sqrt'(0) is infinite and the weights start at zero
    n2 = jnp.sum(w * w, axis=1, keepdims=True)
    b2 = bound * bound
    return w * jnp.where(n2 > b2, bound * jax.lax.rsqrt(jnp.maximum(n2, b2)), 1.0)


def default_centres(spans, n_mf: int = 5):
    """Centres evenly spread over ``[-span, span]`` and widths ``span / (n_mf - 1) * 2``.

    Args:
      spans: the half-range of each input, shape (n_out, 2) (units of the input).
      n_mf: memberships per input.

    Returns:
      ``(centres, widths)``, each shape (n_out, 2, n_mf).
    """
    spans = jnp.asarray(spans)
    grid = jnp.linspace(-1.0, 1.0, n_mf)
    centres = spans[..., None] * grid
    widths = jnp.broadcast_to(spans[..., None] * (2.0 / (n_mf - 1)), centres.shape)
    return centres, widths
