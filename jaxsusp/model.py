"""The nonlinear 7-DOF full car (article eqs 1-9), its linearisation and its energy.

State order everywhere (article eq 9)::

    x = [z, theta, phi, zu1, zu2, zu3, zu4, dz, dtheta, dphi, dzu1, dzu2, dzu3, dzu4]

Corners 1 front-left, 2 front-right, 3 rear-left, 4 rear-right. States are deviations from static
equilibrium (gravity cancels), heights positive up, positive pitch lowers the nose, positive roll
raises the left side. ``U_i > 0`` pushes body and wheel apart.

Layout: every function takes arrays whose *leading* axis is the physical one (3 body coordinates,
4 corners, 14 states) and any number of *trailing* batch axes; parameter leaves are scalars, or
carry one trailing batch axis of size 1 or B. A single car is simply the case with no batch axes.
The batch-last layout is what the rollout engine uses, because it lets XLA vectorise over cars.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._math import matvec, positive_or_one, signed_sqrt
from .params import VehicleParams

__all__ = ["CarState", "CarMatrices", "car_matrices", "corner_heights", "suspension_deflection",
           "suspension_force", "anti_roll_force", "anti_roll_stiffness", "tyre_force", "actuator_force",
           "state_derivative", "dynamics", "linearize", "modal_frequencies", "energy", "N_STATES"]

N_STATES = 14


class CarState(NamedTuple):
    """The 14 states in four blocks, each with trailing batch axes."""

    body: jax.Array        #: (3, ...) heave z [m], pitch theta [rad], roll phi [rad]
    wheel: jax.Array       #: (4, ...) wheel heights zu_i [m]
    body_rate: jax.Array   #: (3, ...) dz [m/s], dtheta, dphi [rad/s]
    wheel_rate: jax.Array  #: (4, ...) dzu_i [m/s]

    @classmethod
    def from_vector(cls, x) -> "CarState":
        """Split a state vector into blocks.

        Args:
          x: the state vector, shape (14, ...), in the order of eq 9.

        Returns:
          The four blocks.
        """
        return cls(x[0:3], x[3:7], x[7:10], x[10:14])

    def to_vector(self) -> jax.Array:
        """The state vector, shape (14, ...)."""
        return jnp.concatenate(list(self), axis=0)

    @classmethod
    def zeros(cls, batch_shape=(), dtype=None) -> "CarState":
        """The car at rest, every block zero.

        Args:
          batch_shape: trailing axes of every block.
          dtype: float dtype (default: JAX's default float).

        Returns:
          The zero state.
        """
        z = lambda n: jnp.zeros((n,) + tuple(batch_shape), dtype)  # noqa: E731
        return cls(z(3), z(4), z(3), z(4))


class CarMatrices(NamedTuple):
    """Kinematic and inertial matrices of the car, precomputed once per rollout.

    ``P`` maps body coordinates to corner heights (eqs 7-8, small angles): rows
    ``[1, -a, l/2], [1, -a, -l/2], [1, b, l/2], [1, b, -l/2]``. ``G = -M^-1 P^T`` maps the four
    suspension forces to body accelerations (eq 1). Shapes (4, 3) and (3, 4), or with a trailing
    batch axis when a, b, l or the inertias are batched. ``static_load`` is
    :meth:`VehicleParams.static_wheel_load`.
    """

    P: jax.Array             #: (4, 3, ...) body coordinates to corner heights
    G: jax.Array             #: (3, 4, ...) suspension forces to body accelerations [per kg, kg m^2]
    inv_mu: jax.Array        #: 1 / m_u [1/kg], a scalar or (4, ...)
    static_load: jax.Array   #: static wheel loads F_s [N], (4, ...): the one-sided tyre's preload


def _single(x):
    """Drop a size-1 trailing batch axis so unbatched matrices stay plain 2-D."""
    x = jnp.asarray(x)
    return x.reshape(()) if x.size == 1 else x


def _trailing(a, like):
    """``a`` with size-1 axes appended so that it broadcasts against ``like``'s trailing batch axes
    (per-corner parameters of an unbatched car against a (4, N) time series, say)."""
    a = jnp.asarray(a)
    return a.reshape(a.shape + (1,) * (jnp.ndim(like) - a.ndim))


def car_matrices(p: VehicleParams) -> CarMatrices:
    """Build :class:`CarMatrices` from the parameters.

    Args:
      p: vehicle parameters (scalar or batch-last leaves).

    Returns:
      The geometry and inertia matrices of :class:`CarMatrices`.
    """
    a, b, h = _single(p.a), _single(p.b), _single(p.l) / 2
    m, Jy, Jx = _single(p.m), _single(p.Jy), _single(p.Jx)
    a, b, h, m, Jy, Jx = jnp.broadcast_arrays(a, b, h, m, Jy, Jx)
    one = jnp.ones_like(a)
    P = jnp.stack([jnp.stack([one, -a, h]), jnp.stack([one, -a, -h]),
                   jnp.stack([one, b, h]), jnp.stack([one, b, -h])])
    inv_M = jnp.stack([1 / m, 1 / Jy, 1 / Jx])
    G = -inv_M[:, None] * jnp.swapaxes(P, 0, 1)
    return CarMatrices(P, G, 1 / jnp.asarray(p.mu), p.static_wheel_load())


def corner_heights(p: VehicleParams, body, mats: CarMatrices | None = None):
    """Body heights above the four suspensions, ``z_i = P @ [z, theta, phi]`` (eqs 7-8) [m].

    Args:
      p: vehicle parameters.
      body: body heave [m], pitch and roll [rad], shape (3, ...).
      mats: optional precomputed :func:`car_matrices`.

    Returns:
      The corner heights, shape (4, ...) [m] (FL, FR, RL, RR).
    """
    mats = car_matrices(p) if mats is None else mats
    return matvec(mats.P, body)


def suspension_deflection(p: VehicleParams, x: CarState, mats: CarMatrices | None = None):
    """Suspension deflection ``d_i = z_i - zu_i`` [m] and its rate ``v_i`` [m/s], each (4, ...).

    Positive deflection is extension (rebound).

    Args:
      p: vehicle parameters.
      x: state blocks.
      mats: optional precomputed :func:`car_matrices`.

    Returns:
      ``(d, v)``: deflection [m] and deflection rate [m/s], each shape (4, ...).
    """
    mats = car_matrices(p) if mats is None else mats
    d = matvec(mats.P, x.body) - x.wheel
    v = matvec(mats.P, x.body_rate) - x.wheel_rate
    return d, v


def suspension_force(p: VehicleParams, d, v, u):
    """Force of each suspension on the body, eqs 2-4 [N].

    ``F = ks d + kn d^3 + c1 v + c2 |v| + c3 sqrt(|v|) sgn(v) - U``. The ``c2 |v|`` term makes the
    damper asymmetric (c1 + c2 in rebound, c1 - c2 in compression). The square root is the smooth
    :func:`~jaxsusp._math.signed_sqrt` with ``p.damper_eps``, so gradients are finite at rest.

    Args:
      p: vehicle parameters.
      d: suspension deflection [m], shape (4, ...).
      v: deflection rate [m/s], shape (4, ...).
      u: actuator force [N], shape (4, ...).

    Returns:
      The suspension forces, shape (4, ...) [N].
    """
    return (p.ks * d + p.kn * (d * d * d) + p.c1 * v + p.c2 * jnp.abs(v)
            + p.c3 * signed_sqrt(v, p.damper_eps) - u)


def anti_roll_force(p: VehicleParams, d):
    """Force of the front and rear anti-roll bars at each corner, on the body [N].

    The bar of an axle of track l, torsional stiffness k [N m/rad] (``p.arb_front``, ``p.arb_rear``), is
    twisted by the roll of the body ``phi`` against the axle's ``phi_a = (zu_left - zu_right) / l`` (the
    body's roll when the wheels follow their corners): ``phi - phi_a = (d_left - d_right) / l`` with the
    deflections ``d = z_i - zu_i`` of its two corners. Its potential ``k (phi - phi_a)^2 / 2`` gives the
    force ``f = k / l^2 (d_left - d_right)`` on the left corner and ``-f`` on the right, entering like the
    suspension force :func:`suspension_force` (``M ddy = -P^T F`` on the body, ``+F`` on the wheels): the
    torque ``-k (phi - phi_a)`` on the body, nothing in heave or pitch. Zero for the article's car
    (no bars).

    Computed as ``K d`` with :func:`anti_roll_stiffness` (for one car a dot product, which XLA keeps as
    its own kernel: the suspension force's fusion is then compiled as without the bars, so the
    article's car, ``K = 0``, gives the results it gave before the bars to the bit).

    Args:
      p: vehicle parameters (scalar or batch-last leaves).
      d: suspension deflection [m], shape (4, ...) (FL, FR, RL, RR).

    Returns:
      The bars' forces ``[f_front, -f_front, f_rear, -f_rear]``, shape (4, ...) [N].
    """
    return matvec(anti_roll_stiffness(p), d)


def anti_roll_stiffness(p: VehicleParams):
    """The anti-roll bars as a stiffness matrix on the suspension deflections, ``F_bar = K d``.

    Args:
      p: vehicle parameters (scalar leaves, or batch-last ones with one trailing axis of size 1 or B).

    Returns:
      ``K`` [N/m], (4, 4), or (4, 4, B) for batched leaves: ``k_af / l^2 [[1, -1], [-1, 1]]`` on the
      front corners, the same with ``k_ar`` on the rear ones (:func:`anti_roll_force` is ``K @ d``).
    """
    inv_l2 = 1.0 / (_single(p.l) * _single(p.l))
    kf, kr = jnp.broadcast_arrays(_single(p.arb_front) * inv_l2, _single(p.arb_rear) * inv_l2)
    z = jnp.zeros_like(kf)
    return jnp.stack([jnp.stack([kf, -kf, z, z]), jnp.stack([-kf, kf, z, z]),
                      jnp.stack([z, z, kr, -kr]), jnp.stack([z, z, -kr, kr])])


#: width of the one-sided tyre's touch-down transition, as a fraction of the static wheel load:
#: 1 % (~45 N, 0.2 mm of tyre deflection) keeps the contact force smooth enough for finite
#: gradients and moves the force by at most 0.7 % of F_s, and only within 0.2 mm of lift-off
TYRE_CONTACT_SMOOTHING = 0.01


def tyre_force(p: VehicleParams, zt, static_load):
    """Dynamic tyre force on the wheels, upward positive, relative to static equilibrium (eq 6) [N].

    ``zt = zu_i - q_i`` is the tyre deflection from static equilibrium [m] (positive when the wheel
    rises off its static position), ``static_load`` the static wheel loads F_s [N], (4, ...). The
    article's tyre is linear and two-sided: ``-kt zt``, which pulls the wheel down once
    ``kt zt > F_s``, where a real tyre leaves the road. With ``p.tyre_liftoff`` the contact force
    ``F_s - kt zt`` cannot turn negative: ``w softplus((F_s - kt zt) / w) - F_s`` with
    ``w = TYRE_CONTACT_SMOOTHING F_s`` (exactly ``-kt zt`` in contact, ``-F_s`` in flight, a smooth
    corner of width w between, so gradients stay finite through touch-down).

    Args:
      p: vehicle parameters.
      zt: tyre deflection ``zu_i - q_i`` [m], shape (4, ...).
      static_load: static wheel loads F_s [N], shape (4, ...).

    Returns:
      The dynamic tyre forces, shape (4, ...) [N].
    """
    if not p.tyre_liftoff:
        return -p.kt * zt
    static_load = _trailing(static_load, zt)
    w = TYRE_CONTACT_SMOOTHING * static_load
    return w * jax.nn.softplus((static_load - p.kt * zt) / w) - static_load


def actuator_force(p: VehicleParams, f0, command, s: float):
    """Force of a first-order actuator s seconds into an integration step [N], (4, ...).

    The actuator follows its command with the lag ``tau dU/dt = U_c - U`` (``tau = p.actuator_tau``
    [s], bandwidth ``1 / (2 pi tau)`` Hz): with the command ``U_c`` held over the step and the force
    ``f0`` at its start, ``U(s) = U_c + (f0 - U_c) exp(-s / tau)`` exactly (the lag is linear and
    independent of the car's motion, so the rollout evaluates it in closed form at RK4's stage
    times rather than integrating it). ``tau = 0`` is the ideal actuator (``U = U_c`` from the start
    of the step). ``s`` is a static number of seconds, 0 <= s.

    Args:
      p: vehicle parameters (for ``actuator_tau``).
      f0: delivered force at the step's start [N], shape (4, ...).
      command: the held command ``U_c`` [N], shape (4, ...).
      s: seconds into the step, static, >= 0.

    Returns:
      The delivered force, shape (4, ...) [N].
    """
    lagging, tau_safe = positive_or_one(p.actuator_tau)
    start = jnp.where(lagging, f0, command)
    if s == 0:
        return start
    return command + (start - command) * jnp.where(lagging, jnp.exp(-s / tau_safe), 0.0)


def state_derivative(p: VehicleParams, x: CarState, u, q, mats: CarMatrices | None = None) -> CarState:
    """Time derivative of the state, eqs 1, 5, 6: body ``M ddy = -P^T F``, wheels
    ``mu ddzu_i = F_i - kt (zu_i - q_i)`` (the tyre term is :func:`tyre_force`), with ``F`` the
    suspension forces :func:`suspension_force` plus the anti-roll bars' :func:`anti_roll_force`.

    Args:
      p: vehicle parameters (plant).
      x: state blocks.
      u: actuator forces U_i [N] acting on the car, shape (4, ...) (a lagging actuator's delivered
        force, :func:`actuator_force`, not its command).
      q: road heights under the wheels [m], shape (4, ...).
      mats: optional precomputed :func:`car_matrices` (the rollout computes them once).

    Returns:
      The derivative as state blocks: body and wheel rates [m/s, rad/s] and accelerations
      [m/s^2, rad/s^2].
    """
    mats = car_matrices(p) if mats is None else mats
    d, v = suspension_deflection(p, x, mats)
    F = suspension_force(p, d, v, u) + anti_roll_force(p, d)
    body_acc = matvec(mats.G, F)
    wheel_acc = (F + tyre_force(p, x.wheel - q, mats.static_load)) * mats.inv_mu
    return CarState(x.body_rate, x.wheel_rate, body_acc, wheel_acc)


def dynamics(params: VehicleParams, x, u, q):
    """``dx/dt`` of one car as a 14-vector (article eq 10 with its nonlinear terms).

    Args:
      params: :class:`VehicleParams` with scalar leaves.
      x: state (14,) in the order of eq 9 (trailing batch axes allowed: (14, B)).
      u: actuator forces (4,) [N] (or a scalar, the same at every corner).
      q: road heights under the four wheels (4,) [m] (or a scalar).

    Returns:
      dx (14,) (or (14, B)): ``[dz, dtheta, dphi, dzu1..4, ddz, ddtheta, ddphi, ddzu1..4]``
      [m/s, rad/s, m/s^2, rad/s^2].

    Raises:
      ValueError: the leading axes are not 14, 4 and 4.
    """
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[0] != N_STATES:
        hint = ("; these look batch-first: pass x.T, u.T, q.T (batch last) or use "
                "jax.vmap(js.dynamics, in_axes=(None, 0, 0, 0))" if x.ndim > 1 and x.shape[-1] == N_STATES
                else "")
        raise ValueError(f"x must have shape (14, ...): the 14 states of eq 9 first, any batch axes "
                         f"after them; got {x.shape}{hint}")
    for name, a in (("u", u), ("q", q)):
        shape = jnp.shape(a)
        if len(shape) and shape[0] != 4:
            raise ValueError(f"{name} must have shape (4, ...) (one value per corner FL, FR, RL, RR, "
                             f"batch axes after), or be a scalar; got {shape}")
    dtype = jnp.result_type(x.dtype, jnp.float32)
    return state_derivative(params, CarState.from_vector(x.astype(dtype)), jnp.asarray(u, dtype),
                            jnp.asarray(q, dtype)).to_vector()


def linearize(params: VehicleParams):
    """State-space matrices ``dx = A x + B u + E q`` of the car linearised at rest.

    The spring's cubic term and the ``c2 |v|`` and ``c3 sqrt(|v|)`` damper terms are dropped (the
    cubic has zero slope at rest; the two damper terms have no linearisation at v = 0), leaving the
    linear spring ``ks``, damper ``c1`` and the anti-roll bars (linear: :func:`anti_roll_stiffness`).
    Differentiable with respect to every parameter.

    Args:
      params: vehicle parameters with scalar leaves.

    Returns:
      ``(A, B, E)``: jnp arrays (14, 14), (14, 4) [per N] and (14, 4) [per m of road].

    Raises:
      ValueError: a concrete parameter out of range (:meth:`VehicleParams.validate`).
    """
    mats = car_matrices(params.validate())   # concrete fields only: traced ones pass
    P, G = mats.P, mats.G
    ks, c1, kt, inv_mu = params.ks, params.c1, params.kt, mats.inv_mu
    I4 = jnp.eye(4, dtype=P.dtype)
    Z = jnp.zeros
    # suspension force F = ks (P yb - zu) + K_bar (P yb - zu) + c1 (P vb - vu) - u; the bars' terms
    # added to the springs' (exact zeros without bars: the matrices are those of the car without)
    Kb = anti_roll_stiffness(params).astype(P.dtype)
    top = jnp.concatenate([Z((7, 7), P.dtype), jnp.eye(7, dtype=P.dtype)], axis=1)
    body = jnp.concatenate([ks * G @ P + G @ (Kb @ P), -ks * G - G @ Kb, c1 * G @ P, -c1 * G], axis=1)
    wheel = inv_mu * jnp.concatenate([ks * P + Kb @ P, -(ks + kt) * I4 - Kb, c1 * P, -c1 * I4], axis=1)
    A = jnp.concatenate([top, body, wheel], axis=0)
    B = jnp.concatenate([Z((7, 4), P.dtype), -G, -inv_mu * I4], axis=0)
    E = jnp.concatenate([Z((10, 4), P.dtype), inv_mu * kt * I4], axis=0)
    return A, B, E


def modal_frequencies(params: VehicleParams):
    """Undamped natural frequencies [Hz] of the linearised car, sorted (7 values).

    From the generalised eigenproblem ``K phi = w^2 M phi`` of the 7 degrees of freedom (the
    stiffness block of :func:`linearize`): heave, pitch and roll near 1 Hz, four wheel-hop modes near
    12 Hz for the article's car.

    Args:
      params: vehicle parameters with scalar, concrete leaves.

    Returns:
      A numpy array (7,) [Hz], ascending.

    Raises:
      ValueError: a parameter out of range (:meth:`VehicleParams.validate`).
    """
    import numpy as np

    A, _, _ = linearize(params)            # which validates the car
    K_over_M = -np.asarray(A)[7:, :7]
    w2 = np.linalg.eigvals(K_over_M).real
    return np.sort(np.sqrt(np.maximum(w2, 0.0)) / (2 * np.pi))


def energy(p: VehicleParams, x: CarState, q, mats: CarMatrices | None = None):
    """Mechanical energy [J] of the car: kinetic energy plus spring, anti-roll bar and tyre potential.

    Kinetic energy of body (heave, pitch, roll) and wheels, plus the potential of the springs
    (``ks d^2/2 + kn d^4/4``), the anti-roll bars (``k (phi - phi_axle)^2 / 2`` per axle, with
    ``phi - phi_axle = (d_left - d_right) / l``: :func:`anti_roll_force`) and tyres
    (``kt (zu - q)^2 / 2``). With ``p.tyre_liftoff`` the tyre's potential is that of the hard one-sided
    contact: ``kt zt^2/2`` in contact, ``F_s zt - F_s^2 / (2 kt)`` in flight (the preload's work; the contact smoothing of
    :func:`tyre_force` changes it by at most ~``w^2 / kt``, a few mJ).

    Args:
      p: vehicle parameters.
      x: state blocks.
      q: road heights under the wheels [m], shape (4, ...).
      mats: optional precomputed :func:`car_matrices`.

    Returns:
      The energy [J], the batch shape.
    """
    mats = car_matrices(p) if mats is None else mats
    d, _ = suspension_deflection(p, x, mats)
    dz, dth, dph = x.body_rate[0], x.body_rate[1], x.body_rate[2]
    kinetic = 0.5 * (p.m * dz**2 + p.Jy * dth**2 + p.Jx * dph**2) + 0.5 * p.mu * jnp.sum(x.wheel_rate**2, 0)
    spring = jnp.sum(0.5 * p.ks * d**2 + 0.25 * p.kn * d**4, 0)
    twist_f, twist_r = (d[0] - d[1]) / p.l, (d[2] - d[3]) / p.l      # phi - phi_axle, front and rear
    bars = 0.5 * p.arb_front * twist_f**2 + 0.5 * p.arb_rear * twist_r**2
    zt = x.wheel - q
    tyre = 0.5 * p.kt * zt ** 2
    if p.tyre_liftoff:
        S = _trailing(mats.static_load, zt)
        tyre = jnp.where(p.kt * zt > S, S * zt - S * S / (2 * p.kt), tyre)
    return kinetic + spring + bars + jnp.sum(tyre, 0)
