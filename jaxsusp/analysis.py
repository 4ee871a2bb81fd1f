"""Linear stability of a closed loop: the poles of one control period, linearised about rest.

The loop is the engine's own (:func:`jaxsusp.engine.scan.rollout`): the controller's update, the
integration steps of the period with the force held (or the lagging actuator's exact response),
on a flat road. Its state is the car's 14 states, the controller's state and a lagging actuator's
delivered forces; :func:`jax.jacfwd` of one period about rest gives the discrete transition matrix
``Phi``, whose eigenvalues ``lambda`` are the closed loop's poles per control period. Each is also
given as the continuous equivalent ``s = log(lambda) / T_c`` (``T_c`` the control period), its
frequency ``|s| / 2 pi`` [Hz] and damping ratio ``zeta = -Re(s) / |s|``: ``|lambda| > 1``
(``zeta < 0``) grows.

Linearising about rest is what it says: the nonlinear damper's ``c3 sqrt(|v|)`` has an unbounded
slope at v = 0 (the regularised ``damper_eps`` slope), so analyse ``params.linear()`` (what the
controllers are designed on) or ``params.equivalent_linear(v_rms)`` (the damping at ride amplitude).
Controller states that do not move at rest (counters, sums of squares, PSMC's fuzzy weights, whose
adaptation is of second order there) appear as poles at ``lambda = 1`` (``s = 0``, damping 0; an
eigenvalue within 1e-9 of 1 is taken as exactly 1).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .controllers.base import Controller, Observation
from .model import CarState
from .params import VehicleParams
from .engine.batching import batch_setup
from .engine.checks import check_models, validate_inputs
from .engine.preview import preview_of
from .engine.scan import ArrayRoad, rollout

__all__ = ["ClosedLoopPoles", "closed_loop_poles"]


class ClosedLoopPoles(NamedTuple):
    """Poles of a closed loop, least damped first (numpy arrays of one length)."""

    eigenvalues: np.ndarray   #: lambda, complex, per control period
    s: np.ndarray             #: log(lambda) / T_c, complex [1/s]
    frequency: np.ndarray     #: |s| / (2 pi) [Hz]
    damping: np.ndarray       #: -Re(s) / |s| (0 for the marginal lambda = 1, 1 for lambda = 0)
    control_dt: float         #: the control period T_c [s]

    def unstable(self, tol: float = 1e-9) -> np.ndarray:
        """Mask of the poles outside the unit circle (``|lambda| > 1 + tol``)."""
        return np.abs(self.eigenvalues) > 1.0 + tol

    def table(self, n: int = 8, min_frequency: float = 0.0) -> str:
        """The ``n`` least damped poles at or above ``min_frequency`` [Hz], one conjugate pair a
        line, as text."""
        lines = ["frequency [Hz]  damping  |lambda|"]
        seen = 0
        for lam, f, z in zip(self.eigenvalues, self.frequency, self.damping):
            if f < min_frequency or lam.imag < 0:
                continue
            lines.append(f"{f:14.3f}  {z:+7.4f}  {abs(lam):.6f}")
            seen += 1
            if seen == n:
                break
        return "\n".join(lines)


def closed_loop_poles(params: VehicleParams, controller: Controller, dt: float, *,
                      control_dt: float | None = None) -> ClosedLoopPoles:
    """The poles of the loop ``controller`` + ``params`` about rest on a flat road (module docstring).

    Args:
      params: one car (no batch axes), e.g. ``VehicleParams.paper().linear()``.
      controller: one controller (no batch axes).
      dt: integration step [s]; ``control_dt`` the control period (default ``dt``), a multiple of it.

    Validated like :func:`jaxsusp.simulate`. In float64 when x64 is enabled (recommended: poles
    near the unit circle need the precision).
    """
    check_models(params, controller)
    n_sub, _ = validate_inputs(params, controller, dt, control_dt, "closed_loop_poles")
    dtype = jnp.result_type(float)
    batch, p_bl, c_bl, _, _ = batch_setup(params, controller, jnp.zeros((2, 4), dtype), None)
    if tuple(batch) != ():
        raise ValueError(f"closed_loop_poles analyses one car: params and controller have batch axes "
                         f"{tuple(batch)}; allowed: none (jax.vmap the analysis, or loop, for several)")
    c_bl = c_bl.prepare()
    T_c = dt * n_sub
    rest = CarState.zeros((1,), dtype)
    flat = jnp.zeros((n_sub + 1, 4, 1), dtype)
    lag = p_bl.actuator_tau is not None
    preview = preview_of(c_bl)
    if preview:             # the road is flat: so is what the preview shows (at any speed)
        flat = ArrayRoad(flat, speed=jnp.ones((1,), dtype))
    coming = None if preview is None else jnp.zeros((preview.samples, 4, 1), dtype)
    state0 = c_bl.init(Observation(jnp.zeros((), dtype), rest, jnp.zeros((4, 1), dtype), T_c, coming))
    z0, unravel = ravel_pytree((rest, state0, jnp.zeros((4, 1), dtype) if lag else ()))

    def period(z):
        x, cstate, force = unravel(z)
        x, _, cstate, _, ys = rollout(p_bl, c_bl, flat, dt, x, n_sub=n_sub, controller_state0=cstate,
                                      force0=force if lag else None,
                                      observe=(lambda sample: sample.u) if lag else None)
        return ravel_pytree((x, cstate, ys[-1] if lag else ()))[0]   # ys[-1]: the force at the period's end

    phi = np.asarray(jax.jit(jax.jacfwd(period))(z0), dtype=np.float64)
    lam = np.linalg.eigvals(phi).astype(complex)
    # states that do not move at rest have lambda = 1 up to rounding: marginal, s = 0, damping 0
    lam = np.where(np.abs(lam - 1.0) < 1e-9, 1.0 + 0j, lam)
    with np.errstate(divide="ignore", invalid="ignore"):   # lambda = 0 (a state forgotten in one period): s = -inf
        s = np.where(lam == 0, -np.inf, np.log(np.where(lam == 0, 1.0, lam)) / T_c)
        mag = np.abs(s)
        damping = np.where(lam == 1.0, 0.0, np.where(np.isfinite(mag), -s.real / np.where(mag > 0, mag, 1.0), 1.0))
    order = np.lexsort((-lam.imag, damping))
    return ClosedLoopPoles(eigenvalues=lam[order], s=s[order], frequency=mag[order] / (2 * np.pi),
                           damping=damping[order], control_dt=float(T_c))
