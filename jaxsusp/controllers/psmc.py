"""Nonlinear predictive sliding-mode control with fuzzy adaptive compensation (article eqs 18-50).

Controlled outputs ``y = [z, theta, phi]`` (relative degree 2 from U), ``ddy = F(x) + G u`` with
the constant input matrix ``G = M^-1 P^T`` (:mod:`jaxsusp.model`). With the error ``e = y - y_r``
and the sliding variable (eq 22, rho = 2) ``sigma = de + k1 e + k0 int(e)``, the prediction
``sigma(t+T) ~ sigma + T dsigma`` (eq 26) and the cost
``J = 1/2 sigma(t+T)' Q sigma(t+T) + 1/2 u' R u`` (eq 44), dJ/du = 0 gives (eqs 46-48)::

    u_P = -K [sigma/T + F_hat(x) + Z_k - ddy_r],   K = (T^2 G'QG + R)^-1 T^2 G'Q,   Z_k = k1 de + k0 e

with ``F_hat`` the controller's *nominal* model (by default only the linear spring and damper, the
anti-roll bars of the car it is built for and the nominal masses). The mismatch is learnt by a fuzzy
system per output (two inputs ``e_i, de_i``, 5 Gaussian memberships each, 25 rules, eqs 27-32) with
the projected adaptive law (eqs 34, 37), and a robust term with a boundary layer (eq 49 with ``sat``
instead of ``sign``)::

    u_A = -K [D_hat + eta sat(sigma / eps)],   u = clip(u_P + u_A, -U_max, U_max)      (eq 50)

Every gain is a pytree leaf; the fuzzy weights, the integral of the error and the reference filter
are controller state carried through the rollout.

**Lagging actuators** (not in the article). When the nominal car ``model`` has an
``actuator_tau`` (the first-order lag ``tau dU/dt = U_c - U`` of :class:`~jaxsusp.VehicleParams`),
the prediction integrates the force the actuator will deliver over the horizon instead of assuming
it equals the command: with the command held, ``int_0^T U dt = T [a U_c + (1 - a) U]`` with
``a = 1 - (tau/T)(1 - exp(-T/tau))`` (:func:`lag_factor`), so ``sigma(t+T) = b + T a G U_c`` and
dJ/dU_c = 0 gives::

    U_c = -K_a [sigma/T + F_hat(x, (1 - a) U) + Z_k - ddy_r + D_hat + eta sat],
    K_a = (T^2 a^2 G'QG + R)^-1 T^2 a G'Q

with ``U`` the delivered force, which the controller tracks by running the same lag on its own
(saturated) commands (state ``force``; exact when the model's tau is the plant's). ``a = 1`` at
``tau = 0`` gives the law above; ``tau = None`` (the default) adds nothing to the program.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._math import matvec, positive_or_one, saturate
from ..model import actuator_force, anti_roll_force, car_matrices, suspension_deflection, suspension_force
from ..params import VehicleParams
from . import fuzzy
from .base import Controller, Observation, check_model, check_positive, per_car, real_array, with_model_lag, param, static

__all__ = ["PSMC", "PSMCState", "psmc", "predictive_gain", "lag_factor"]

#: membership half-ranges (error e, error rate de) per output, from the prototype's tuning:
#: heave [m, m/s], pitch and roll [rad, rad/s]
DEFAULT_SPANS = ((1.2e-3, 9e-3), (5e-4, 1e-2), (2.6e-3, 2.4e-2))


class PSMCState(NamedTuple):
    """The controller's state, batch-last (B cars)."""

    int_e: jax.Array      #: (3, B) integral of the tracking error
    w: jax.Array          #: (3, 25, B) fuzzy weights
    y_r: jax.Array        #: (3, B) reference
    dy_r: jax.Array       #: (3, B) its rate
    sigma: jax.Array      #: (3, B) the last sliding variable
    sigma_sq: jax.Array   #: (3, B) running sum of sigma^2 after ``stats_after`` (diagnostics)
    n_stats: jax.Array    #: number of samples in sigma_sq
    force: jax.Array | tuple = ()   #: (4, B) the lagging actuators' force as the model predicts it
                                    #: (``()`` when the model's actuator is ideal, ``actuator_tau = None``)


def predictive_gain(G, Q, R, T):
    """The predictive gain ``K = (T^2 G' Q G + R)^-1 T^2 G' Q`` (eq 48), for one car.

    Args:
      G: forces to body accelerations, shape (3, 4).
      Q: weights on the predicted sliding variable, shape (3,).
      R: weights on the actuator forces, shape (4,).
      T: prediction horizon [s].

    Returns:
      The gain, shape (4, 3).
    """
    GtQ = G.T * Q[None, :]
    H = T * T * GtQ @ G + jnp.diag(R)
    return jnp.linalg.solve(H, T * T * GtQ)


def lag_factor(tau, T):
    """``a = 1 - (tau/T)(1 - exp(-T/tau))``, the share of a held command delivered over the horizon.

    The share that a first-order actuator of time constant ``tau`` delivers on average over the
    horizon ``T`` (the rest, ``1 - a``, is the force it already delivers). ``a = 1`` at ``tau = 0``
    (ideal), ``a ~ T/(2 tau)`` for ``tau >> T``.

    Args:
      tau: actuator time constant [s], any shape (0: ideal).
      T: prediction horizon [s].

    Returns:
      ``a`` (dimensionless, in ``(0, 1]``), ``tau``'s shape.
    """
    lagging, tau_safe = positive_or_one(tau)
    return jnp.where(lagging, 1.0 + (tau_safe / T) * jnp.expm1(-T / tau_safe), 1.0)


class PSMC(Controller):
    """Predictive sliding-mode controller; see the module docstring for the law."""

    model: VehicleParams = param(doc="the controller's nominal car")
    k1: jax.Array = param(shape=(3,), doc="sliding gain on e, per output (3,) [1/s]")
    k0: jax.Array = param(shape=(3,), doc="sliding gain on int(e), per output (3,) [1/s^2]")
    T: jax.Array = param(shape=(), doc="prediction horizon T [s]")
    Q: jax.Array = param(shape=(3,), doc="weights on the predicted sliding variable (3,)")
    R: jax.Array = param(shape=(4,), doc="weights on the actuator forces (4,)")
    eta: jax.Array = param(shape=(3,), doc="robust gain per output (3,) [m/s^2, rad/s^2]")
    eps: jax.Array = param(shape=(3,), doc="boundary-layer width per output (3,) [m/s, rad/s]")
    rate: jax.Array = param(shape=(), doc="adaptation rate lambda_mu")
    M0: jax.Array = param(shape=(), doc="bound of the fuzzy weights' norm per output")
    centres: jax.Array = param(shape=(3, 2, None), doc="membership centres p (3, 2, 5)")
    widths: jax.Array = param(shape=(3, 2, None), doc="membership widths q (3, 2, 5)")
    ref_hz: jax.Array = param(shape=(), doc="cut-off of the reference low-pass [Hz]")
    ref_zeta: jax.Array = param(shape=(), doc="damping ratio of the reference low-pass")
    groundhook: jax.Array = param(shape=(), doc="road-holding wheel damping c_g [N s/m] (0: the article's law)")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N]")
    reference: str = static("lowpass", doc="'lowpass' (wheel attitude, 2nd order) or 'zero'")
    robust: str = static("sat", doc="'sat' (boundary layer) or 'sign' (the article's literal law)")
    stats_after: float = static(0.0, doc="start of the sigma statistics in the state [s]")
    gain: jax.Array | None = param(None, shape=(4, 3), doc="K (4, 3), filled in by prepare()")
    attitude: jax.Array | None = param(None, shape=(3, 4), doc="(P'P)^-1 P' (3, 4), by prepare()")

    name = "psmc"

    def prepare(self):
        """The predictive gain (eq 48, with the lag factor for a lagging model) and the wheels'
        attitude map, per car."""
        def design(model, Q, R, T):
            P = car_matrices(model).P
            G = -car_matrices(model).G               # ddy = F(x) + G U: U enters F as -U
            if model.actuator_tau is not None:
                G = lag_factor(model.actuator_tau, T) * G
            return predictive_gain(G, Q, R, T), jnp.linalg.solve(P.T @ P, P.T)

        K, Pinv = per_car(design, self.model, self.Q, self.R, self.T)
        return self.replace(gain=K, attitude=Pinv)

    def init(self, obs: Observation) -> PSMCState:
        """Zero errors and fuzzy weights; the reference starts at the wheels' attitude."""
        B = obs.x.wheel.shape[-1]
        dtype = obs.x.wheel.dtype
        y_r = (matvec(self.attitude, obs.x.wheel) if self.reference == "lowpass"
               else jnp.zeros((3, B), dtype))
        zeros3 = jnp.zeros((3, B), dtype)
        n_rules = self.centres.shape[2] ** 2
        # a lagging actuator starts at rest, as the rollout's does
        force = () if self.model.actuator_tau is None else jnp.zeros((4, B), dtype)
        return PSMCState(int_e=zeros3, w=jnp.zeros((3, n_rules, B), dtype), y_r=y_r,
                         dy_r=zeros3, sigma=zeros3, sigma_sq=zeros3, n_stats=jnp.zeros((), dtype),
                         force=force)

    def update(self, state: PSMCState, obs: Observation):
        """One step of the law: reference, sliding variable, fuzzy compensation, predictive force."""
        h = obs.dt
        x = obs.x
        mats = car_matrices(self.model)
        if self.reference == "lowpass":
            om = 2 * math.pi * self.ref_hz
            y_wheels = matvec(self.attitude, x.wheel)
            ddy_r = om * om * (y_wheels - state.y_r) - 2 * self.ref_zeta * om * state.dy_r
        else:
            ddy_r = jnp.zeros_like(x.body)
        e = x.body - state.y_r
        de = x.body_rate - state.dy_r
        int_e = state.int_e + h * e
        sigma = de + self.k1 * e + self.k0 * int_e
        Zk = self.k1 * de + self.k0 * e
        # nominal model: body accelerations of the passive car F_hat(x) (no actuator force), its
        # anti-roll bars included; with a lagging actuator, plus the share (1 - a) of its present
        # force that persists over T
        d, v = suspension_deflection(self.model, x, mats)
        lagging = self.model.actuator_tau is not None
        persisting = (1.0 - lag_factor(self.model.actuator_tau, self.T)) * state.force if lagging else 0.0
        F_hat = matvec(mats.G, suspension_force(self.model, d, v, persisting) + anti_roll_force(self.model, d))
        # optional groundhook U_g = c_g dzu: damps wheel hop, which the law itself undamps by
        # cancelling the suspension forces. Added after the optimisation on purpose: inside the
        # prediction the optimiser would cancel its effect on the body and with it the damping
        u_g = self.groundhook * x.wheel_rate
        xi = jnp.stack([e, de], axis=1)                                  # (3, 2, B)
        mu = fuzzy.firing_strengths(xi, self.centres, self.widths)
        D_hat = fuzzy.estimate(state.w, mu)
        s = sigma / self.eps
        switching = jnp.clip(s, -1.0, 1.0) if self.robust == "sat" else jnp.sign(s)
        u = -matvec(self.gain, sigma / self.T + F_hat + Zk - ddy_r + D_hat + self.eta * switching) + u_g
        u = saturate(u, self.u_max)
        w = fuzzy.adapt(state.w, mu, sigma, self.rate, self.M0, h)
        dy_r = state.dy_r + h * ddy_r                                    # semi-implicit Euler
        y_r = state.y_r + h * dy_r if self.reference == "lowpass" else state.y_r
        on = (obs.t >= self.stats_after).astype(sigma.dtype)
        # the force at the next control instant: the lag's exact response to the held command
        force = actuator_force(self.model, state.force, u, h) if lagging else ()
        new = state._replace(int_e=int_e, w=w, y_r=y_r, dy_r=dy_r, sigma=sigma,
                             sigma_sq=state.sigma_sq + on * sigma * sigma, n_stats=state.n_stats + on,
                             force=force)
        return u, new

    def validate(self):
        """Check the concrete parameters, shapes and options; returns ``self``."""
        for name in ("k1", "k0", "T", "Q", "R", "eps", "M0", "widths", "ref_hz", "ref_zeta"):
            check_positive("psmc", name, getattr(self, name))
        for name in ("eta", "rate", "groundhook"):
            check_positive("psmc", name, getattr(self, name), allow_zero=True)
        check_positive("psmc", "u_max", self.u_max, allow_none=True)
        if self.reference not in ("lowpass", "zero"):
            raise ValueError(f"psmc.reference = {self.reference!r}; allowed: 'lowpass' or 'zero'")
        if self.robust not in ("sat", "sign"):
            raise ValueError(f"psmc.robust = {self.robust!r}; allowed: 'sat' or 'sign'")
        after = self.stats_after
        if isinstance(after, (bool, np.bool_)) or not isinstance(after, (int, float, np.integer, np.floating)) \
                or not math.isfinite(after) or after < 0:
            raise ValueError(f"psmc.stats_after = {after!r} must be a finite number of seconds >= 0 (the start of "
                             f"the sigma statistics)")
        check_model("psmc", self.model)
        shapes = dict(k1=(3,), k0=(3,), Q=(3,), R=(4,), eta=(3,), eps=(3,))
        for name, shape in shapes.items():
            got = jnp.shape(getattr(self, name))[-len(shape):]
            if got != shape:
                raise ValueError(f"psmc.{name} has trailing shape {got}; it needs {shape}")
        if jnp.shape(self.centres)[-3:-1] != (3, 2) or jnp.shape(self.centres) != jnp.shape(self.widths):
            raise ValueError(f"psmc.centres and psmc.widths need shape (3, 2, n_mf); got "
                             f"{jnp.shape(self.centres)} and {jnp.shape(self.widths)}")
        self.model.validate()
        return self

    @staticmethod
    def rms_sigma(state: PSMCState):
        """RMS of the sliding variable over the run (after ``stats_after``).

        Args:
          state: the final controller state.

        Returns:
          The RMS per output (heave, pitch, roll), shape (..., 3).
        """
        return jnp.sqrt(state.sigma_sq / jnp.maximum(state.n_stats[..., None], 1.0))


def psmc(params: VehicleParams | None = None, **overrides) -> PSMC:
    """The article's controller with documented defaults.

    Args:
      params: the car the controller is designed for (default :meth:`VehicleParams.paper`); the
        controller's internal model is ``params.linear()`` (linear spring and damper, the car's
        anti-roll bars, nominal masses: it does not know k_n, c_2, c_3). Pass ``model=...`` to give
        it a mass or stiffness error instead. The model keeps the car's ``actuator_tau``, so on a car
        with lagging actuators the prediction includes the lag (module docstring);
        ``model_actuator_tau=None`` (or 0) gives the article's law, which assumes that every
        command is delivered at once, and any other value a lag the controller assumes [s]
        (``"car"``, the default: the car's).
        Predicting the lag helps most on slow actuators (docs/findings.md#actuator-bandwidth).
      **overrides: any field of :class:`PSMC`. Defaults (the article gives lambda_mu = 0.6, two
        fuzzy inputs and 5 memberships per input; the rest are the prototype's documented
        choices): ``k1 = k0 = 4``, ``T = 0.02 s``, ``Q = (m^2, Jy^2, Jx^2)`` (so the three
        outputs weigh as forces), ``R = 1e-3 T^2``, ``eta = (0.1, 0.1, 0.2)``,
        ``eps = (0.022, 0.012, 0.030)``, ``rate = 0.6``, ``M0 = 10``, memberships at
        ``span * [-1, -.5, 0, .5, 1]`` with width ``span/2`` (:data:`DEFAULT_SPANS`), reference a
        0.7 Hz, zeta 0.707 low-pass of the wheels' attitude, ``u_max = 3000 N``, no groundhook.
        The 0.7 Hz reference balances heave against pitch and travel; a zero reference (hold the
        body level) needs much more suspension travel.

    Returns:
      The controller (its gain is computed by :meth:`PSMC.prepare`).

    Raises:
      ValueError: an override that is not a field of :class:`PSMC`, or a negative or non-finite
        ``model_actuator_tau``.
      TypeError: ``params`` or ``model`` not a ``VehicleParams``.
    """
    params = VehicleParams.paper() if params is None else check_model("psmc", params, "params")
    model = overrides.pop("model", None)
    model = params.linear() if model is None else check_model("psmc", model)
    model = with_model_lag("psmc", model, overrides.pop("model_actuator_tau", "car"))
    f = jnp.result_type(float)
    arr = lambda v: jnp.asarray(v, dtype=f)  # noqa: E731
    T = overrides.pop("T", 0.02)
    centres, widths = fuzzy.default_centres(DEFAULT_SPANS)
    defaults = dict(
        k1=arr([4.0, 4.0, 4.0]), k0=arr([4.0, 4.0, 4.0]), T=arr(T),
        # batch axes lead, the three outputs / four wheels trail (as every vector leaf)
        Q=jnp.stack(jnp.broadcast_arrays(model.m ** 2, model.Jy ** 2, model.Jx ** 2), axis=-1).astype(f),
        R=arr(1e-3 * jnp.asarray(T)[..., None] ** 2 * jnp.ones(4)), eta=arr([0.1, 0.1, 0.2]),
        eps=arr([0.022, 0.012, 0.030]), rate=arr(0.6), M0=arr(10.0), centres=arr(centres),
        widths=arr(widths), ref_hz=arr(0.7), ref_zeta=arr(0.707), groundhook=arr(0.0),
        u_max=arr(3000.0))
    unknown = set(overrides) - set(defaults) - {"reference", "robust", "stats_after"}
    if unknown:
        raise ValueError(f"psmc() got unknown parameters {sorted(unknown)}; allowed: "
                         f"{sorted(set(defaults) | {'model', 'model_actuator_tau', 'reference', 'robust', 'stats_after'})}")
    for k, v in list(overrides.items()):
        if k in defaults and v is not None:
            overrides[k] = real_array("psmc", k, v, f)
    defaults.update(overrides)
    return PSMC(model=model, **defaults)
