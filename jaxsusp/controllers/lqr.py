"""LQR on the linearised car with a road model: the field's standard optimal baseline.

State ``xi = [x (14), q (4)]``: the car's states and the road heights under the wheels, the road
modelled as the article's first-order filter ``dq/dt = -2 pi f0 v q + w`` (so the design knows
the road's low frequencies are not to be fought, and every mode is stabilisable). The cost

    J = E[ sum_k w_k (y_k / s_k)^2 + w_u sum_i (U_i / s_u)^2 ]

weighs body heave, pitch and roll acceleration, the four suspension deflections, the four tyre
deflections (``zu_i - q_i``) and the forces, each normalised by a reference scale ``s`` (1 m/s^2,
1 rad/s^2, the travel limit, the tyre deflection of a third of the static load, the force limit),
so the weights are dimensionless. Accelerations depend on U, so the cost has a cross term.

The design model is :func:`jaxsusp.linearize` of the controller's car (its anti-roll bars included).
The Riccati equation is solved in JAX by Newton-Kleinman iteration (each step a Lyapunov equation
solved as a Kronecker-product linear system), started from the passive car (stable), so the gain
is differentiable with respect to every weight and vehicle parameter.

**Lagging actuators** (``model.actuator_tau``, the first-order lag ``tau dU/dt = U_c - U`` of
:class:`~jaxsusp.VehicleParams`): the delivered forces become four more states,
``xi = [x, q, U]`` (22), and the input is the command ``U_c``. The accelerations' cost rows act on
the state ``U``, the force weight on the command (so that as tau -> 0, where ``U = U_c``, the
design tends to the ideal actuator's). The controller tracks ``U`` by running the lag on its own
(saturated) commands. ``actuator_tau = None`` (the default) or 0 is the 18-state design.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .._math import matvec, positive_or_one, saturate
from ..model import actuator_force, car_matrices, linearize
from ..params import VehicleParams
from .base import Controller, Observation, check_model, check_positive, per_car, real_array, with_model_lag, param

__all__ = ["LQR", "lqr", "solve_care", "lqr_gain", "check_weights"]


def solve_care(A, B, Q, R, N=None, iterations: int = 30):
    """Stabilising solution P of ``A'P + PA - (PB + N) R^-1 (B'P + N') + Q = 0``.

    Newton-Kleinman from the stabilising initial gain ``K0 = -R^-1 N'`` (i.e. u = 0, the open loop,
    which must be stable): each iteration solves ``Acl' P + P Acl + Qk = 0`` exactly; convergence is
    quadratic, ``iterations`` is fixed so the whole solve is a differentiable, jit-able program.

    Args:
      A: state matrix (n, n); the open loop must be stable.
      B: input matrix (n, m).
      Q: state weight (n, n), symmetric positive semi-definite.
      R: input weight (m, m), symmetric positive definite.
      N: cross weight (n, m) (default zero).
      iterations: Newton-Kleinman iterations, static.

    Returns:
      ``(P, K)``: the solution (n, n) and the optimal feedback gain (m, n), ``u = -K x``.
    """
    n = A.shape[0]
    N = jnp.zeros((n, B.shape[1]), A.dtype) if N is None else N
    Rinv = jnp.linalg.inv(R)
    I = jnp.eye(n, dtype=A.dtype)

    def lyapunov(Acl, Qk):
        # vec(Acl' P + P Acl) = (I kron Acl' + Acl' kron I) vec(P)  (row-major vec)
        L = jnp.kron(Acl.T, I) + jnp.kron(I, Acl.T)
        P = jnp.linalg.solve(L, -Qk.reshape(-1)).reshape(n, n)
        return 0.5 * (P + P.T)

    def step(K, _):
        Acl = A - B @ K
        Qk = Q + K.T @ R @ K - N @ K - K.T @ N.T
        P = lyapunov(Acl, Qk)
        return Rinv @ (B.T @ P + N.T), None

    K0 = jnp.zeros((B.shape[1], n), A.dtype)        # u = -K0 x = 0: the (stable) open loop
    K, _ = jax.lax.scan(step, K0, None, length=iterations)
    Acl = A - B @ K
    P = lyapunov(Acl, Q + K.T @ R @ K - N @ K - K.T @ N.T)
    return P, K


def _design_matrices(model: VehicleParams, speed, f0):
    """Augmented (A, B) and the output map y = C xi + D u of the LQR design."""
    A, Bu, E = linearize(model)
    alpha = 2 * math.pi * f0 * speed
    n, dt = 18, A.dtype
    top = jnp.concatenate([A, E], axis=1)
    bottom = jnp.concatenate([jnp.zeros((4, 14), dt), -alpha * jnp.eye(4, dtype=dt)], axis=1)
    A_aug = jnp.concatenate([top, bottom], axis=0)
    B_aug = jnp.concatenate([Bu, jnp.zeros((4, 4), dt)], axis=0)
    P = car_matrices(model).P
    C_acc = top[7:10]                                   # body accelerations (E rows are zero)
    D_acc = Bu[7:10]
    C_defl = jnp.concatenate([P, -jnp.eye(4, dtype=dt), jnp.zeros((4, 11), dt)], axis=1)
    C_tyre = jnp.concatenate([jnp.zeros((4, 3), dt), jnp.eye(4, dtype=dt), jnp.zeros((4, 7), dt),
                              -jnp.eye(4, dtype=dt)], axis=1)
    C = jnp.concatenate([C_acc, C_defl, C_tyre], axis=0)          # (11, 18)
    D = jnp.concatenate([D_acc, jnp.zeros((8, 4), dt)], axis=0)   # (11, 4)
    assert A_aug.shape == (n, n)
    return A_aug, B_aug, C, D


def _lagged_design(A, B, C, D, tau):
    """The design of :func:`_design_matrices` with first-order actuators: states ``[xi, U]`` (22),
    input the command ``U_c``, ``dU/dt = (U_c - U) / tau``; the outputs' force term moves to the
    state ``U`` (``C_lag = [C, D]``)."""
    n, dt = A.shape[0], A.dtype
    A_lag = jnp.concatenate([jnp.concatenate([A, B], axis=1),
                             jnp.concatenate([jnp.zeros((4, n), dt), -jnp.eye(4, dtype=dt) / tau], axis=1)], axis=0)
    B_lag = jnp.concatenate([jnp.zeros((n, 4), dt), jnp.eye(4, dtype=dt) / tau], axis=0)
    return A_lag, B_lag, jnp.concatenate([C, D], axis=1)


def lqr_gain(model, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0):
    """Optimal LQR gain for one car.

    Args:
      model: the design car (scalar leaves), usually ``params.linear()``.
      w_acc: weights on heave, pitch, roll acceleration (3,), per 1 m/s^2 and 1 rad/s^2.
      w_defl: weight on suspension deflection, per ``travel`` (scalar or (4,)).
      w_tyre: weight on tyre deflection, per a third of the static load's (scalar or (4,)).
      w_force: weight on actuator force, per ``force_scale``.
      travel: normalising suspension travel [m].
      force_scale: normalising force [N].
      speed: the road model's speed [m/s].
      f0: the road model's spatial cut-off [cycles/m].

    Returns:
      The gain: (4, 18) on ``[x, q]`` for an ideal actuator (``model.actuator_tau`` None), (4, 22)
      on ``[x, q, U]`` for a lagging one (tau = 0: the ideal gain, zero on U) [N per unit state].
    """
    A, B, C, D = _design_matrices(model, speed, f0)
    static = model.static_wheel_load()
    tyre_scale = static / (3.0 * model.kt)
    scale = jnp.concatenate([jnp.ones(3, A.dtype), jnp.full((4,), travel, A.dtype), tyre_scale])
    w = jnp.concatenate([w_acc, jnp.broadcast_to(w_defl, (4,)), jnp.broadcast_to(w_tyre, (4,))]) / scale ** 2
    r_force = (w_force / force_scale ** 2) * jnp.eye(4, dtype=A.dtype)
    Q = C.T @ (w[:, None] * C)
    N = C.T @ (w[:, None] * D)
    R = D.T @ (w[:, None] * D) + r_force
    _, K = solve_care(A, B, Q, R, N)
    tau = model.actuator_tau
    if tau is None:
        return K
    lagging, tau_safe = positive_or_one(tau)
    A_lag, B_lag, C_lag = _lagged_design(A, B, C, D, tau_safe)
    _, K_lag = solve_care(A_lag, B_lag, C_lag.T @ (w[:, None] * C_lag), r_force)
    K_ideal = jnp.concatenate([K, jnp.zeros((4, 4), K.dtype)], axis=1)
    return jnp.where(lagging, K_lag, K_ideal)


class LQR(Controller):
    """``U = -K [x; q]`` with K from :func:`lqr_gain`, computed at ``init`` from the weights."""

    model: VehicleParams = param(doc="the car the gain is designed for (linearised)")
    w_acc: jax.Array = param(shape=(3,), doc="weights on heave, pitch, roll acceleration (3,)")
    w_defl: jax.Array = param(shape=(), doc="weight on suspension deflection (scale: travel)")
    w_tyre: jax.Array = param(shape=(), doc="weight on tyre deflection (scale: a third of the static load)")
    w_force: jax.Array = param(shape=(), doc="weight on actuator force (scale: force_scale)")
    travel: jax.Array = param(shape=(), doc="suspension travel scale [m]")
    force_scale: jax.Array = param(shape=(), doc="force scale [N]")
    speed: jax.Array = param(shape=(), doc="design speed of the road model [m/s]")
    f0: jax.Array = param(shape=(), doc="road cut-off spatial frequency [1/m]")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N]")
    gain: jax.Array | None = param(None, shape=(4, None), doc="K (4, 18), or (4, 22) with the model's "
                                   "actuator lag, filled in by prepare()")

    name = "lqr"

    def prepare(self):
        """Solve the Riccati equation per car (:func:`lqr_gain`) and fill in ``gain``."""
        K = per_car(lqr_gain, self.model, self.w_acc, self.w_defl, self.w_tyre, self.w_force,
                    self.travel, self.force_scale, self.speed, self.f0)
        return self.replace(gain=K)

    def init(self, obs: Observation):
        """No state for ideal actuators; the model actuator's delivered force (zero) otherwise."""
        # with a lagging model actuator: the force it delivers (starting at rest, as the rollout's)
        return () if self.model.actuator_tau is None else jnp.zeros_like(obs.x.wheel)

    def update(self, state, obs: Observation):
        """``U = -K xi``, saturated; with a lagging model the delivered force runs on."""
        parts = [obs.x.to_vector(), jnp.broadcast_to(obs.q, obs.x.wheel.shape)]
        lagging = self.model.actuator_tau is not None
        xi = jnp.concatenate(parts + ([state] if lagging else []), axis=0)
        u = saturate(-matvec(self.gain, xi), self.u_max)
        # the force at the next control instant: the lag's exact response to the held command
        return u, (actuator_force(self.model, state, u, obs.dt) if lagging else state)

    def validate(self):
        """Check the concrete parameters; returns ``self`` (see :meth:`Controller.validate`)."""
        check_weights(self)
        self.model.validate()
        return self


def check_weights(c) -> None:
    """Check the concrete LQR weights, scales and force limit of ``c`` (an LQR or a preview LQR), by ``c.name``.

    Raises:
      ValueError: a weight below 0, a scale or ``u_max`` not above 0, naming it.
    """
    for name in ("w_acc", "w_defl", "w_tyre"):
        check_positive(c.name, name, getattr(c, name), allow_zero=True)
    for name in ("w_force", "travel", "force_scale", "speed", "f0"):
        check_positive(c.name, name, getattr(c, name))
    check_positive(c.name, "u_max", c.u_max, allow_none=True)


def lqr(params: VehicleParams | None = None, *, heave=1.0, pitch=1.0, roll=1.0, susp_defl=1.0,
        tyre_defl=0.5, force=1.0, travel=0.08, force_scale=3000.0, speed=20.0, f0=0.01,
        u_max=3000.0, model_actuator_tau="car") -> LQR:
    """LQR baseline designed on ``params.linear()`` (default the article's car).

    The design keeps the car's ``actuator_tau``: on a car with lagging actuators it is the 22-state
    design of the module docstring. The weights are dimensionless, on normalised outputs (every
    weight may be an array of leading batch axes).

    The default ``force = 1`` keeps the loop within an actuator's reach; a much cheaper force buys
    little comfort for a fast closed-loop mode and a force no actuator delivers, so watch
    ``force_rate_rms`` when lowering it (the default's force and force rate:
    docs/findings.md#the-articles-comparison-reproduced).

    Args:
      params: the car the controller is designed for (default :meth:`VehicleParams.paper`).
      heave: weight on body heave acceleration, per 1 m/s^2.
      pitch: weight on body pitch acceleration, per 1 rad/s^2.
      roll: weight on body roll acceleration, per 1 rad/s^2.
      susp_defl: weight on suspension deflection, per ``travel``.
      tyre_defl: weight on tyre deflection, per the tyre deflection of a third of the static
        wheel load.
      force: weight on actuator force, per ``force_scale``.
      travel: normalising suspension travel [m].
      force_scale: normalising actuator force [N].
      speed: the road model's speed ``v`` [m/s]; with ``f0`` it sets the corner ``2 pi f0 v``.
      f0: the road model's spatial cut-off [cycles/m].
      u_max: actuator force limit [N] (None: unlimited).
      model_actuator_tau: the lag the design assumes: ``"car"`` (default) the car's own, ``None``
        or 0 ideal actuators, any other value the lag given [s].

    Returns:
      The controller (its gain is computed by :meth:`LQR.prepare`).

    Raises:
      TypeError: a non-real weight or scale, or ``params`` not a ``VehicleParams``.
      ValueError: a negative or non-finite ``model_actuator_tau``.
    """
    params = VehicleParams.paper() if params is None else check_model("lqr", params, "params")
    f = jnp.result_type(float)
    a = lambda name, v: real_array("lqr", name, v, f)  # noqa: E731
    model = with_model_lag("lqr", params.linear(), model_actuator_tau)
    w_acc = jnp.stack(jnp.broadcast_arrays(a("heave", heave), a("pitch", pitch), a("roll", roll)), axis=-1)
    return LQR(model=model, w_acc=w_acc, w_defl=a("susp_defl", susp_defl),
               w_tyre=a("tyre_defl", tyre_defl), w_force=a("force", force), travel=a("travel", travel),
               force_scale=a("force_scale", force_scale), speed=a("speed", speed), f0=a("f0", f0),
               u_max=None if u_max is None else a("u_max", u_max))
