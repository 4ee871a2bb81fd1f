"""Preview LQR: the optimal linear controller of the linear car that sees the coming road.

The design is discrete, at the control period ``T``: the linear car (:func:`jaxsusp.linearize` of the
controller's car) sampled exactly, the force held over the period and the road linear between its
samples (the rollout's zero-order hold and road interpolation), so the design model is exact for the
linear car under the engine's RK4 (to its truncation error)::

    x[k+1] = Phi x[k] + Gamma u[k] + Gamma0 q[k] + Gamma1 q[k+1]

The road enters as a shift register per wheel, ``r_i = [q_i[k], q_i[k+1], .., q_i[k+N_i]]``: the road
now and the ``N_i`` periods the preview shows (``obs.preview``). Each step shifts the register by one;
what enters at its far end is the ISO 8608 road itself, the Ornstein-Uhlenbeck process of
:func:`jaxsusp.road.ou_parameters` sampled at ``v T`` (``q[N+1] = a q[N] + b xi``, ``a = exp(-2 pi f0 v
T)``). With wheelbase preview the rear wheel's register reaches as far as the front wheel's road plus
the rear wheels' delay ``D = (a + b) / (v T)`` periods (``N_rear = floor(D) + N_front``), and what
enters it is the front track's road, read between its samples as the engine reads it: ``q_rear[k +
N_rear + 1] = (1 - f) q_front[k + N_front + 1] + f q_front[k + N_front]``, ``f = D - floor(D)``. This is
the road the engine generates, exactly: the closed loop's covariance (a discrete Lyapunov equation)
is the Monte Carlo answer's limit.

The cost is :func:`~jaxsusp.controllers.lqr`'s, sampled every period: the same dimensionless weights
on the body accelerations, suspension and tyre deflections and forces, each per its scale.

The gain ``u = -K_x x - sum_(i, j) K_r[:, j, i] q_i[k + j]`` comes in two parts (Tomizuka's preview
control, Hazell and Sharp's discrete form). The register is exogenous, so the car's block ``P`` of
the Riccati solution is the discrete Riccati equation of the car alone, solved in JAX by the
structured doubling algorithm (a fixed number of iterations, differentiable by plain autodiff), and
``K_x`` is the feedback LQR without preview. The cross block ``P_xr`` solves a Stein equation
``P_xr = C + A_cl' P_xr S`` whose shift ``S`` makes it a recursion along each register,
``v_j = A_cl' v_(j-1)`` (``A_cl = Phi - Gamma K_x``), with one small linear solve at the far end: the
cost of the preview gains grows linearly with the horizon, not as a Riccati equation of the whole
register.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._math import matvec, positive_or_one, saturate
from ..model import actuator_force, car_matrices, linearize
from ..params import VehicleParams
from .base import (Controller, Observation, Preview, check_flag, check_model, check_positive, param, per_car,
                   real_array, static, with_model_lag)
from .lqr import check_weights

__all__ = ["PreviewLQR", "preview_lqr", "solve_dare", "discretise", "design_model", "preview_gains",
           "preview_horizons", "check_preview_numbers"]

#: fixed iterations of the structured doubling algorithm: its error falls like ``rho^(2^k)`` with
#: ``rho`` the slowest closed-loop pole, and 48 doublings cover poles as slow as ``1 - 1e-12``
SDA_ITERATIONS = 48


def solve_dare(A, B, Q, R, N=None, iterations: int = SDA_ITERATIONS):
    """Stabilising solution of the discrete Riccati equation, and the optimal gain.

    ``P = A'PA - (A'PB + N)(R + B'PB)^-1 (B'PA + N') + Q`` for the cost
    ``sum_k x'Qx + 2 x'N u + u'R u`` of ``x[k+1] = A x + B u``, by the structured doubling
    algorithm (Chu, Fan and Lin) after the cross term is removed: a fixed number of iterations,
    each a few matrix products and two linear solves, so the solution is jit-able and
    differentiable by plain autodiff.

    Args:
      A: state matrix (n, n); (A, B) stabilisable.
      B: input matrix (n, m).
      Q: state weight (n, n), symmetric.
      R: input weight (m, m), symmetric positive definite.
      N: cross weight (n, m) (default zero); ``Q - N R^-1 N'`` positive semi-definite.
      iterations: doublings, static.

    Returns:
      ``(P, K)``: the solution (n, n) and the gain (m, n), ``u = -K x``.
    """
    n = A.shape[0]
    N = jnp.zeros((n, B.shape[1]), A.dtype) if N is None else N
    sym = lambda X: 0.5 * (X + X.T)  # noqa: E731
    RiN = jnp.linalg.solve(R, N.T)
    Ak = A - B @ RiN
    Gk = sym(B @ jnp.linalg.solve(R, B.T))
    Hk = sym(Q - N @ RiN)
    I = jnp.eye(n, dtype=A.dtype)

    def double(carry, _):
        Ak, Gk, Hk = carry
        W = I + Gk @ Hk
        V1 = jnp.linalg.solve(W, Ak)
        V2 = jnp.linalg.solve(W, Gk)
        return (Ak @ V1, sym(Gk + Ak @ V2 @ Ak.T), sym(Hk + Ak.T @ Hk @ V1)), None

    (_, _, P), _ = jax.lax.scan(double, (Ak, Gk, Hk), None, length=iterations)
    K = jnp.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    return P, K


def discretise(A, B, E, T):
    """The exact sampled model of ``dx/dt = A x + B u + E q``: ``u`` held over the period (zero-order
    hold), ``q`` linear between its samples (first-order hold).

    ``x[k+1] = Phi x[k] + Gamma u[k] + Gamma0 q[k] + Gamma1 q[k+1]``, from one matrix exponential:
    ``exp([[A, I, 0], [0, 0, I], [0, 0, 0]] T)`` holds ``Phi``, ``F1 = int_0^T e^(A s) ds`` and
    ``F2 = int_0^T e^(A s) (T - s) ds``; ``Gamma = F1 B``, ``Gamma0 = (F1 - F2 / T) E``,
    ``Gamma1 = (F2 / T) E``.

    Args:
      A: (n, n).
      B: (n, m).
      E: (n, p).
      T: the period [s].

    Returns:
      ``(Phi, Gamma, Gamma0, Gamma1)``: (n, n), (n, m), (n, p), (n, p).
    """
    n = A.shape[0]
    I, Z = jnp.eye(n, dtype=A.dtype), jnp.zeros((n, n), A.dtype)
    M = jnp.block([[A, I, Z], [Z, Z, I], [Z, Z, Z]]) * T
    X = jax.scipy.linalg.expm(M)
    Phi, F1, F2 = X[:n, :n], X[:n, n:2 * n], X[:n, 2 * n:]
    return Phi, F1 @ B, (F1 - F2 / T) @ E, (F2 / T) @ E


def design_model(model: VehicleParams, tau=None):
    """The continuous linear car of the design and its cost outputs.

    Args:
      model: the design car (scalar leaves).
      tau: the actuator lag [s] (> 0), or None for ideal actuators.

    Returns:
      ``(A, B, E, C, D, F)``: ``dx/dt = A x + B u + E q`` with x the 14 states (and, with ``tau``,
      the four delivered forces: 18), u the commands [N], q the road [m]; the outputs
      ``y = C x + D u + F q`` are the heave, pitch and roll accelerations, the four suspension
      deflections and the four tyre deflections (11).
    """
    A, B, E = linearize(model)
    dt = A.dtype
    P = car_matrices(model).P
    C_acc, D_acc = A[7:10], B[7:10]                     # body accelerations (E's rows are zero)
    C_defl = jnp.concatenate([P, -jnp.eye(4, dtype=dt), jnp.zeros((4, 7), dt)], axis=1)
    C_tyre = jnp.concatenate([jnp.zeros((4, 3), dt), jnp.eye(4, dtype=dt), jnp.zeros((4, 7), dt)], axis=1)
    C = jnp.concatenate([C_acc, C_defl, C_tyre], axis=0)                       # (11, 14)
    D = jnp.concatenate([D_acc, jnp.zeros((8, 4), dt)], axis=0)               # (11, 4)
    F = jnp.concatenate([jnp.zeros((7, 4), dt), -jnp.eye(4, dtype=dt)], axis=0)  # (11, 4)
    if tau is None:
        return A, B, E, C, D, F
    # first-order actuators: the delivered force U a state, the command its input
    A_lag = jnp.block([[A, B], [jnp.zeros((4, 14), dt), -jnp.eye(4, dtype=dt) / tau]])
    B_lag = jnp.concatenate([jnp.zeros((14, 4), dt), jnp.eye(4, dtype=dt) / tau], axis=0)
    E_lag = jnp.concatenate([E, jnp.zeros((4, 4), dt)], axis=0)
    return A_lag, B_lag, E_lag, jnp.concatenate([C, D], axis=1), jnp.zeros_like(D), F


def preview_horizons(model: VehicleParams, speed: float, dt: float, lookahead: float, wheelbase: bool):
    """The periods of road each wheel's register shows, from concrete design values.

    Args:
      model: the design car (concrete ``a`` and ``b``).
      speed: the design speed [m/s].
      dt: the control period [s].
      lookahead: the sensor's distance ahead of the front wheels [m].
      wheelbase: preview the rear wheels from the front tracks.

    Returns:
      ``(horizons, delay)``: ``N_i`` per wheel (FL, FR, RL, RR) and the whole periods of the rear
      wheels' delay ``floor((a + b) / (v T))``.
    """
    ds = float(speed) * float(dt)
    snap = 1e-4             # a reach within round-off (float32 included) of a whole period counts it
    front = int(math.floor(float(lookahead) / ds + snap))
    delay = int(math.floor((float(np.asarray(model.a)) + float(np.asarray(model.b))) / ds + snap))
    rear = delay + front if wheelbase else 0
    return (front, front, rear, rear), delay


def check_preview_numbers(owner: str, **values) -> None:
    """Check the numbers that fix a preview's horizons: each one concrete real number, ``lookahead``
    and ``noise`` >= 0, the others > 0.

    Args:
      owner: the controller's name, for the message.
      **values: name -> value (``lookahead`` [m], ``noise`` [m], ``dt`` [s], ``speed`` [m/s], ...).

    Raises:
      ValueError: a traced or non-scalar value, or one out of range, naming ``{owner}.{name}``.
      TypeError: a value that is not a real number.
    """
    for name, value in values.items():
        if isinstance(value, jax.core.Tracer) or np.ndim(value) != 0:
            raise ValueError(f"{owner}.{name} = {value!r} must be one concrete number (it sets the "
                             f"preview's horizons, static sizes of the compiled program)")
        check_positive(owner, name, real_array(owner, name, value), allow_zero=name in ("lookahead", "noise"))


def preview_gains(model, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0, *, dt: float,
                  horizons: tuple, delay: int, wheelbase: bool):
    """The optimal preview gains for one car.

    Args:
      model: the design car (scalar leaves), usually ``params.linear()``; its ``actuator_tau`` the
        lag designed for (None: ideal actuators).
      w_acc: weights on heave, pitch, roll acceleration (3,), per 1 m/s^2 and 1 rad/s^2.
      w_defl: weight on suspension deflection, per ``travel``.
      w_tyre: weight on tyre deflection, per a third of the static load's.
      w_force: weight on actuator force, per ``force_scale``.
      travel: normalising suspension travel [m].
      force_scale: normalising force [N].
      speed: the road model's speed [m/s].
      f0: the road model's spatial cut-off [cycles/m].
      dt: the control period T [s], static.
      horizons: ``N_i`` per wheel (:func:`preview_horizons`), static.
      delay: the whole periods of the rear wheels' delay, static.
      wheelbase: the rear registers are fed by the front tracks, static.

    Returns:
      ``(K_x, K_r)``: the feedback gain (4, 14), or (4, 18) on ``[x, U]`` with a lag, and the road
      gains (4, H + 1, 4) on ``q_i[k + j]`` (force, j, wheel), zero beyond each wheel's ``N_i``.
    """
    tau = model.actuator_tau
    if tau is None:
        return _gains(model, None, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0, dt,
                      horizons, delay, wheelbase)
    lagging, tau_safe = positive_or_one(tau)
    Kx, Kr = _gains(model, tau_safe, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0, dt,
                    horizons, delay, wheelbase)
    Kx0, Kr0 = _gains(model, None, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0, dt,
                      horizons, delay, wheelbase)
    Kx0 = jnp.concatenate([Kx0, jnp.zeros((4, 4), Kx0.dtype)], axis=1)    # tau = 0: the ideal design
    return jnp.where(lagging, Kx, Kx0), jnp.where(lagging, Kr, Kr0)


def _gains(model, tau, w_acc, w_defl, w_tyre, w_force, travel, force_scale, speed, f0, T, horizons, delay,
           wheelbase):
    A, B, E, C, D, F = design_model(model, tau)
    dtype = A.dtype
    Phi, Gam, G0, G1 = discretise(A, B, E, T)
    static_load = model.static_wheel_load()
    scale = jnp.concatenate([jnp.ones(3, dtype), jnp.full((4,), travel, dtype), static_load / (3.0 * model.kt)])
    w = jnp.concatenate([w_acc, jnp.broadcast_to(w_defl, (4,)), jnp.broadcast_to(w_tyre, (4,))]) / scale ** 2
    W = w[:, None]
    # the sampled cost, T per period: y = C x + D u + F q[k]
    Qxx = T * C.T @ (W * C)
    Nx = T * C.T @ (W * D)
    R = T * (D.T @ (W * D) + (w_force / force_scale ** 2) * jnp.eye(4, dtype=dtype))
    Qxq = T * C.T @ (W * F)            # (n, 4): state x road now
    Nuq = T * D.T @ (W * F)            # (4 forces, 4 wheels): force x road now
    P, Kx = solve_dare(Phi, Gam, Qxx, R, Nx)
    M = R + Gam.T @ P @ Gam
    Acl_t = (Phi - Gam @ Kx).T
    a = jnp.exp(-2 * math.pi * f0 * speed * T)                            # the road's decay per period
    H = max(horizons)
    n = Phi.shape[0]
    N = np.asarray(horizons)
    ou = [not (wheelbase and i >= 2) for i in range(4)]                   # the far end fed by the OU road
    # how the register's entries enter x[k+1]: q[k] and q[k+1] (the OU's a q[k] where q[k+1] is unknown)
    g0 = G0 + jnp.where(jnp.asarray(N == 0), a, 0.0) * G1                   # (n, 4)
    g1 = jnp.where(jnp.asarray(N >= 1), 1.0, 0.0) * G1
    c0 = Acl_t @ P @ g0 + Qxq - Kx.T @ Nuq                                  # the Stein equation's columns 0, 1
    c1 = Acl_t @ P @ g1

    def along(v, c):                                                        # v_j = c_j + A_cl' v_(j-1)
        v = c + Acl_t @ v
        return v, v

    cs = jnp.concatenate([c0[None], c1[None], jnp.zeros((max(H - 1, 0), n, 4), dtype)], axis=0)[:H + 1]
    _, V = jax.lax.scan(along, jnp.zeros((n, 4), dtype), cs)                # (H + 1, n, 4): v_j, not yet the ends
    I = jnp.eye(n, dtype=dtype)
    f = jnp.clip((model.a + model.b) / (speed * T) - delay, 0.0, 1.0)      # the rear delay's fraction
    coupling = (1 - f) * a + f                                               # q_rear's end from q_front's
    ends = {}
    for i in ((2, 3, 0, 1) if wheelbase else range(4)):                      # the rear ends first: the front's read them
        Ni = int(N[i])
        rhs = cs[Ni, :, i] + (Acl_t @ V[Ni - 1, :, i] if Ni >= 1 else 0.0)
        if ou[i] and wheelbase and i < 2:
            rhs = rhs + coupling * Acl_t @ ends[i + 2]
        ends[i] = jnp.linalg.solve(I - a * Acl_t, rhs) if ou[i] else rhs
    V = jnp.stack([V[:, :, i].at[int(N[i])].set(ends[i]) for i in range(4)], axis=-1)   # (H + 1, n, 4)
    # K_r[:, j, i] = M^-1 (Gamma' (P g_(j, i) + (P_xr S)_(j, i)) + N_r'): (P_xr S) is v_(j-1), and at
    # the far end also a v_N (the OU) and, at a front wheel's, the coupling times its rear's end
    PS = jnp.concatenate([jnp.zeros((1, n, 4), dtype), V[:-1]], axis=0)
    for i in range(4):
        Ni = int(N[i])
        extra = (a * ends[i] if ou[i] else 0.0) + (coupling * ends[i + 2] if wheelbase and i < 2 else 0.0)
        PS = PS.at[Ni, :, i].add(extra)
    g = jnp.concatenate([g0[None], g1[None], jnp.zeros((max(H - 1, 0), n, 4), dtype)], axis=0)[:H + 1]
    nuq = jnp.concatenate([Nuq[None], jnp.zeros((H, 4, 4), dtype)], axis=0)           # (H + 1, 4, 4)
    rhs = jnp.einsum("nf,jni->fji", Gam, jnp.einsum("nm,jmi->jni", P, g) + PS) + jnp.moveaxis(nuq, 0, 1)
    Kr = jnp.linalg.solve(M, rhs.reshape(4, -1)).reshape(4, H + 1, 4)
    reach = jnp.arange(H + 1)[:, None] <= jnp.asarray(N)[None, :]                  # (H + 1, 4)
    return Kx, jnp.where(reach[None], Kr, 0.0)


class PreviewLQR(Controller):
    """``U = -K_x x - sum K_r q_(i)[k + j]``: LQR of the sampled linear car with the road preview as
    a shift register, its gains filled in by :meth:`prepare` from the weights
    (:func:`preview_gains`)."""

    model: VehicleParams = param(doc="the car the gains are designed for (linearised)")
    w_acc: jax.Array = param(shape=(3,), doc="weights on heave, pitch, roll acceleration (3,)")
    w_defl: jax.Array = param(shape=(), doc="weight on suspension deflection (scale: travel)")
    w_tyre: jax.Array = param(shape=(), doc="weight on tyre deflection (scale: a third of the static load)")
    w_force: jax.Array = param(shape=(), doc="weight on actuator force (scale: force_scale)")
    travel: jax.Array = param(shape=(), doc="suspension travel scale [m]")
    force_scale: jax.Array = param(shape=(), doc="force scale [N]")
    speed: jax.Array = param(shape=(), doc="design speed of the road model [m/s] (the horizons are fixed "
                                          "when the controller is built)")
    f0: jax.Array = param(shape=(), doc="road cut-off spatial frequency [1/m]")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N]")
    gain: jax.Array | None = param(None, shape=(4, None), doc="K_x (4, 14), or (4, 18) with the model's lag, "
                                   "filled in by prepare()")
    preview_gain: jax.Array | None = param(None, shape=(4, None, 4), doc="K_r (4, H + 1, 4) on the road now and "
                                           "ahead (force, period, wheel), filled in by prepare()")
    preview: Preview | None = static(None, doc="the road preview it reads (None: the road now only)")
    dt: float = static(1e-3, doc="the control period the design samples at [s]")
    horizons: tuple = static((0, 0, 0, 0), doc="periods of road ahead each wheel's register holds")
    delay: int = static(0, doc="whole periods of the rear wheels' delay behind the front ones")

    name = "preview_lqr"

    def prepare(self):
        """Design the gains per car (:func:`preview_gains`) and fill in ``gain`` and ``preview_gain``."""
        wheelbase = self.preview is not None and self.preview.wheelbase
        fn = lambda *a: preview_gains(*a, dt=self.dt, horizons=self.horizons, delay=self.delay,  # noqa: E731
                                      wheelbase=wheelbase)
        Kx, Kr = per_car(fn, self.model, self.w_acc, self.w_defl, self.w_tyre, self.w_force, self.travel,
                         self.force_scale, self.speed, self.f0)
        return self.replace(gain=Kx, preview_gain=Kr)

    def init(self, obs: Observation):
        """No state for ideal actuators; the model actuator's delivered force (zero) otherwise."""
        return () if self.model.actuator_tau is None else jnp.zeros_like(obs.x.wheel)

    def update(self, state, obs: Observation):
        """The force from the state and the road now and ahead, saturated.

        Raises:
          ValueError: the control period is not the design's ``dt``.
        """
        if abs(float(obs.dt) - self.dt) > 1e-9 * self.dt:
            raise ValueError(f"preview_lqr.dt = {self.dt:g} s, but the control period is {float(obs.dt):g} s; "
                             f"allowed: the control period the gains are designed for (preview_lqr(dt=...))")
        lagging = self.model.actuator_tau is not None
        xi = jnp.concatenate([obs.x.to_vector()] + ([state] if lagging else []), axis=0)
        q = jnp.broadcast_to(obs.q, obs.x.wheel.shape)[None]
        H = self.preview_gain.shape[1] - 1
        road = q if H == 0 else jnp.concatenate([q, obs.preview[:H]], axis=0)           # (H + 1, 4, B)
        Kr = self.preview_gain
        if Kr.ndim == 3:
            feed = jnp.tensordot(Kr, road, axes=2)
        else:
            feed = jnp.einsum("fjib,jib->fb", Kr, road)
        u = saturate(-matvec(self.gain, xi) - feed, self.u_max)
        return u, (actuator_force(self.model, state, u, obs.dt) if lagging else state)

    def validate(self):
        """Check the concrete parameters; returns ``self`` (see :meth:`Controller.validate`)."""
        check_weights(self)
        check_positive("preview_lqr", "dt", self.dt)
        self.model.validate()
        return self


def preview_lqr(params: VehicleParams | None = None, *, lookahead=0.0, wheelbase=True, noise=0.0, dt=1e-3,
                heave=1.0, pitch=1.0, roll=1.0, susp_defl=1.0, tyre_defl=0.5, force=1.0, travel=0.08,
                force_scale=3000.0, speed=20.0, f0=0.01, u_max=3000.0, model_actuator_tau="car") -> PreviewLQR:
    """Preview LQR designed on ``params.linear()`` (default the article's car), with LQR's weights.

    The preview it declares (:class:`~jaxsusp.controllers.Preview`) covers the front wheels
    ``floor(L / (v dt))`` control periods ahead and, with ``wheelbase``, the rear wheels the whole
    periods of their delay ``(a + b) / (v dt)`` more; with neither it is the discrete LQR of the
    same cost, which reads the road now only. The horizons are fixed here, from the concrete
    ``speed``, ``dt`` and car; the engine hands what the road's own speed lets the sources see.

    Args:
      params: the car the controller is designed for (default :meth:`VehicleParams.paper`).
      lookahead: the look-ahead sensor's distance ahead of the front wheels ``L`` [m] (0: none).
      wheelbase: preview the rear wheels from the front tracks (the delayed layout's roads).
      noise: the preview's measurement noise [m] (the engine adds it; the design ignores it).
      dt: the control period the design samples at [s] (the run's ``control_dt``, default its ``dt``).
      heave: weight on body heave acceleration, per 1 m/s^2.
      pitch: weight on body pitch acceleration, per 1 rad/s^2.
      roll: weight on body roll acceleration, per 1 rad/s^2.
      susp_defl: weight on suspension deflection, per ``travel``.
      tyre_defl: weight on tyre deflection, per the tyre deflection of a third of the static
        wheel load.
      force: weight on actuator force, per ``force_scale``.
      travel: normalising suspension travel [m].
      force_scale: normalising actuator force [N].
      speed: the design speed ``v`` [m/s]: the road model's corner and the horizons.
      f0: the road model's spatial cut-off [cycles/m].
      u_max: actuator force limit [N] (None: unlimited).
      model_actuator_tau: the lag the design assumes: ``"car"`` (default) the car's own, ``None`` or
        0 ideal actuators, any other value the lag given [s].

    Returns:
      The controller (its gains are computed by :meth:`PreviewLQR.prepare`).

    Raises:
      TypeError: a non-real weight or scale, ``params`` not a ``VehicleParams``, ``wheelbase`` not
        a bool.
      ValueError: ``lookahead``, ``noise``, ``dt`` or ``speed`` out of range (or traced), or
        wheelbase preview on a car whose rear wheels are less than one period behind the front
        ones, naming the parameter.
    """
    params = VehicleParams.paper() if params is None else check_model("preview_lqr", params, "params")
    wheelbase = check_flag("preview_lqr", "wheelbase", wheelbase)
    check_preview_numbers("preview_lqr", lookahead=lookahead, noise=noise, dt=dt, speed=speed)
    f = jnp.result_type(float)
    a = lambda name, v: real_array("preview_lqr", name, v, f)  # noqa: E731
    model = with_model_lag("preview_lqr", params.linear(), model_actuator_tau)
    if model.actuator_tau is not None and not isinstance(model.actuator_tau, jax.core.Tracer) \
            and float(np.asarray(model.actuator_tau)) == 0.0:
        model = model.replace(actuator_tau=None)
    horizons, delay = preview_horizons(params, float(speed), float(dt), float(lookahead), wheelbase)
    if wheelbase and delay < 1:
        raise ValueError(f"preview_lqr.wheelbase = True, but the rear wheels are {delay} whole periods behind the "
                         f"front ones at speed {float(speed):g} m/s and dt {float(dt):g} s; allowed: a delay "
                         f"(a + b) / (speed dt) of at least one period, or wheelbase=False")
    H = max(horizons)
    if H == 0 and noise:
        raise ValueError(f"preview_lqr.noise = {noise!r}, but there is no preview (lookahead 0, wheelbase False); "
                         f"allowed: 0")
    preview = Preview(samples=H, wheelbase=wheelbase, lookahead=float(lookahead), noise=float(noise)) if H else None
    w_acc = jnp.stack(jnp.broadcast_arrays(a("heave", heave), a("pitch", pitch), a("roll", roll)), axis=-1)
    return PreviewLQR(model=model, w_acc=w_acc, w_defl=a("susp_defl", susp_defl), w_tyre=a("tyre_defl", tyre_defl),
                      w_force=a("force", force), travel=a("travel", travel), force_scale=a("force_scale", force_scale),
                      speed=a("speed", speed), f0=a("f0", f0), u_max=None if u_max is None else a("u_max", u_max),
                      preview=preview, dt=float(dt), horizons=horizons, delay=delay)
