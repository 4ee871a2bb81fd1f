"""Vehicle parameters of the 7-DOF full car (article Table 1) and their validation."""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import _repr
from ._tree import float_dtype, param, pytree_dataclass, static

__all__ = ["VehicleParams", "register_step_check", "POSITIVE_FIELDS", "NONNEGATIVE_FIELDS", "ANTI_ROLL_FIELDS", "SYMBOLS"]

#: the fields of :class:`VehicleParams` that must be > 0, and those that must be >= 0 (the others are
#: checked otherwise: ``tyre_liftoff`` a bool); :meth:`VehicleParams.validate` and the sweep files' and
#: tuning recipes' ``[vehicle]`` tables (:func:`jaxsusp.config.vehicle_spec`) check these
POSITIVE_FIELDS = ("m", "mu", "ks", "kt", "l", "Jx", "Jy", "a", "b", "g", "damper_eps")
NONNEGATIVE_FIELDS = ("kn", "c1", "c2", "c3", "arb_front", "arb_rear", "actuator_tau")
#: the anti-roll bars' fields, added after the article's car (default 0, no bar): the files and digests
#: written before them (a tuned run's start configuration, a checkpoint's or Pareto point's identity) are
#: those of the car without bars (:mod:`jaxsusp.tuning.tuned`, :func:`jaxsusp.tuning.checkpoint.digest`)
ANTI_ROLL_FIELDS = ("arb_front", "arb_rear")
#: the symbol of each field, as the article's Table 1 writes it (``m_u``: a subscript), for the car's table
SYMBOLS = dict(m="m", mu="m_u", ks="k_s", kn="k_n", kt="k_t", c1="c_1", c2="c_2", c3="c_3", l="l", Jx="J_x",
               Jy="J_y", a="a", b="b", g="g", arb_front="k_af", arb_rear="k_ar", actuator_tau="τ", damper_eps="ε")


@pytree_dataclass
class VehicleParams:
    """Parameters of the nonlinear 7-DOF full car, SI units.

    Every field is an array leaf (a scalar per car), so any of them can be differentiated,
    vmapped, or given leading batch axes for the batched rollout. Corner numbering:
    1 front-left, 2 front-right, 3 rear-left, 4 rear-right.

    ``tyre_liftoff`` (static, default False as in the article) makes the tyre one-sided: its
    contact force cannot pull the wheel down, so a wheel thrown off the road flies until it lands
    (see :func:`jaxsusp.model.tyre_force`). The article's tyre is linear and two-sided; the
    ``tyre_liftoff_fraction`` metric says how often that matters.

    ``actuator_tau`` makes the four actuators first-order lags, ``tau dU/dt = U_c - U``: the force
    ``U`` on the car follows the controller's command ``U_c`` with time constant tau [s] (bandwidth
    ``1 / (2 pi tau)``; hydraulic and electromagnetic suspension actuators have roughly 5-30 ms).
    ``None`` (the default, as in the article) is the ideal actuator at no cost; ``0`` is the same
    ideal actuator as a number, so that a sweep or a batch can mix it with lags; a lag shorter than
    the time step is refused (the step cannot resolve it), so the derivative with respect to tau at
    tau = 0 is 0 (the ideal branch) and says nothing about small lags: tune or sweep tau from
    tau >= dt. Skyhook is not told of the lag; LQR and PSMC design for it when the car they are
    built for has one (``lqr(car)``, ``psmc(car)``; ``model_actuator_tau=0`` gives their designs for
    an ideal actuator, the article's law for PSMC). Every rollout starts with the actuators at zero
    force (``x0`` holds the car's 14 states only), so a run restarted from ``traj.x[-1]`` of a lagged
    run is not its continuation; the engine's ``simulate.rollout(..., controller_state0=, force0=)``
    continues one exactly.

    ``arb_front`` and ``arb_rear`` are anti-roll bars (not in the article, whose car has none: the
    default 0 is its car, to the bit): a torsion bar across an axle, of stiffness k [N m/rad], twisted
    by the roll of the body against the axle's. With the axle's roll angle ``(zu_left - zu_right) / l``
    (equal to the body's when the wheels follow their corners), the bar's torque is
    ``k (phi - phi_axle)``, the force ``k / l^2 (d_left - d_right)`` on the left corner and its opposite
    on the right (on the body; the reverse on the wheels), the potential ``k (phi - phi_axle)^2 / 2``
    (:func:`jaxsusp.model.anti_roll_force`). It adds ``k`` to the roll stiffness ``ks l^2 / 2`` of the
    axle's springs, and nothing in heave or pitch.

    ``damper_eps`` (static) regularises the square-root damper: ``c3 v / sqrt(|v| + eps)``
    equals the article's ``c3 sqrt(|v|) sgn(v)`` for |v| >> eps and has the finite slope
    ``c3 / sqrt(eps)`` at rest, like the bleed orifice of a real damper. Its size is set by
    differentiability, not taste: every rollout starts at rest, and the tangent (gradient) dynamics
    there is RK4-stable only if ``dt * c3 / (sqrt(eps) m_eff)`` stays below ~2.8 (``m_eff`` ~ 40 kg,
    the wheel against the body corner). With 1e-9 the gradient of a rollout that rests for 10 steps
    overflows to NaN. 3e-5 m/s keeps it stable up to dt = 1.56 ms and changes the damper force by
    at most 0.6 N (near |v| = eps) and by 0.15% of the c3 term at 1 cm/s; a smaller eps would
    lower that bound on dt (docs/model.md#the-damper-regulariser; ``tests/test_against_scipy.py``
    compares against an exact solution of the article's law).

    ``repr(car)`` is one line of the fields' values and units (a range over a batch, the fields at
    their defaults left out, the batch shape last); in Jupyter the car shows as Table 1 (field,
    symbol, value, unit, meaning).
    """

    m: jax.Array = param(doc="sprung (body) mass m [kg]")
    mu: jax.Array = param(doc="unsprung (wheel) mass per corner m_u [kg]")
    ks: jax.Array = param(doc="linear suspension stiffness k_s [N/m]")
    kn: jax.Array = param(doc="cubic suspension stiffness k_n [N/m^3]")
    kt: jax.Array = param(doc="tyre vertical stiffness k_t [N/m]")
    c1: jax.Array = param(doc="linear damping c_1 [N s/m]")
    c2: jax.Array = param(doc="asymmetric damping c_2 (c1+c2 rebound, c1-c2 compression) [N s/m]")
    c3: jax.Array = param(doc="square-root damping c_3 [N (s/m)^0.5]")
    l: jax.Array = param(doc="track width l (left-right distance between suspensions) [m]")
    Jx: jax.Array = param(doc="roll moment of inertia J_x [kg m^2]")
    Jy: jax.Array = param(doc="pitch moment of inertia J_y [kg m^2]")
    a: jax.Array = param(doc="distance from centre of mass to front axle a [m]")
    b: jax.Array = param(doc="distance from centre of mass to rear axle b [m]")
    g: jax.Array = param(doc="gravitational acceleration g [m/s^2] (static wheel loads only)")
    arb_front: jax.Array = param(0.0, doc="front anti-roll bar's torsional stiffness k_af [N m/rad] (0: none, "
                                          "as in the article)")
    arb_rear: jax.Array = param(0.0, doc="rear anti-roll bar's torsional stiffness k_ar [N m/rad] (0: none, "
                                         "as in the article)")
    actuator_tau: jax.Array | None = param(None, doc="actuator time constant tau [s] of the lag "
                                                     "tau dU/dt = U_c - U (>= 0; 0 or None: ideal)")
    damper_eps: float = static(3e-5, doc="velocity scale [m/s] below which the c3 sqrt(|v|) "
                                         "damper term is linear")
    tyre_liftoff: bool = static(False, doc="the tyre can leave the road (one-sided contact, "
                                           ":func:`jaxsusp.model.tyre_force`); False: the "
                                           "article's linear two-sided tyre")

    def __repr__(self) -> str:
        """One line: every field's value and unit (a range over a batch), the batch shape; no arrays."""
        return _repr.one_line(self)

    def _repr_html_(self) -> str:
        """The car as the article's Table 1 (field, symbol, value, unit, meaning), for Jupyter."""
        return _repr.html_table(self, symbols=SYMBOLS)

    @classmethod
    def paper(cls, dtype=None) -> "VehicleParams":
        """The article's Table 1 (the spring's k_n is given there as 1000, read as N/m^3), without
        anti-roll bars (``arb_front = arb_rear = 0``, as the article's car).

        Args:
          dtype: float dtype of the leaves (default: JAX's default float).

        Returns:
          The article's car, scalar leaves.

        Raises:
          ValueError: ``dtype`` not float32 or float64, or float64 with JAX's 64-bit mode off.
        """
        values = dict(m=1600.0, mu=45.0, ks=14000.0, kn=1000.0, kt=250000.0, c1=1600.0, c2=350.0,
                      c3=350.0, l=1.5, Jx=450.0, Jy=2100.0, a=1.4, b=1.7, g=9.81, arb_front=0.0, arb_rear=0.0)
        dtype = None if dtype is None else float_dtype(dtype)
        return cls(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})

    def at_rest_slope(self) -> "VehicleParams":
        """The car linearised at rest with the regularised damper's slope ``c1 + c2 + c3/sqrt(eps)``.

        Returns:
          The car with that slope as ``c1`` (the other fields unchanged).
        """
        return self.replace(c1=self.c1 + self.c2 + self.c3 / math.sqrt(self.damper_eps))

    def linear(self) -> "VehicleParams":
        """The same car with the nonlinear terms removed (k_n = c_2 = c_3 = 0); the anti-roll bars,
        linear, are kept.

        This is the car :func:`jaxsusp.linearize` describes. At ride amplitudes it is under-damped
        against the plant: ``c3 sqrt(|v|)`` outweighs ``c1 v`` below |v| = (c3/c1)^2 = 4.8 cm/s
        (Table 1). :meth:`equivalent_linear` keeps that damping.

        Returns:
          The car with ``kn = c2 = c3 = 0``.
        """
        zero = jnp.zeros_like(jnp.asarray(self.kn))
        return self.replace(kn=zero, c2=zero, c3=zero)

    def equivalent_linear(self, v_rms, d_rms=0.0) -> "VehicleParams":
        """The linear car that matches this one in the mean-square sense for Gaussian motion
        (statistical linearisation), for controller design models and modal damping.

        With the suspension velocity v ~ N(0, v_rms^2) [m/s] and deflection d ~ N(0, d_rms^2) [m],
        each nonlinear force term f is replaced by the slope ``E[x f(x)] / E[x^2]``:
        ``c_eq = c1 + c3 (2^(3/4) Gamma(5/4) / sqrt(pi)) / sqrt(v_rms)`` (= c1 + 0.860 c3 / sqrt(v_rms)),
        ``k_eq = ks + 3 kn d_rms^2``; ``c2 |v|`` has no linear part (``E[v |v|] = 0``). As a
        controller design model it is no better than :meth:`linear`
        (docs/findings.md#design-models).

        Args:
          v_rms: RMS suspension velocity [m/s], > 0 (may be traced: differentiable).
          d_rms: RMS suspension deflection [m], >= 0 (may be traced).

        Returns:
          A car with ``kn = c2 = c3 = 0`` and the equivalent ``c1`` and ``ks`` (the anti-roll bars kept).

        Raises:
          ValueError: a concrete ``v_rms`` or ``d_rms`` out of range or not finite.
        """
        gain = 2.0 ** 0.75 * math.gamma(1.25) / math.sqrt(math.pi)
        for name, value, low, unit in (("v_rms", v_rms, "> 0", "m/s"), ("d_rms", d_rms, ">= 0", "m")):
            v = _concrete(value)
            if v is not None and not np.all(np.isfinite(v) & ((v > 0) if low == "> 0" else (v >= 0))):
                raise ValueError(f"{name} = {value!r} must be finite and {low} [{unit}]")
        v_rms, d_rms = jnp.asarray(v_rms), jnp.asarray(d_rms)
        lin = self.linear()
        return lin.replace(c1=self.c1 + gain * self.c3 / jnp.sqrt(v_rms), ks=self.ks + 3.0 * self.kn * d_rms ** 2)

    @property
    def wheelbase(self):
        """a + b [m]."""
        return self.a + self.b

    def static_wheel_load(self):
        """Static vertical tyre load of the four wheels.

        Returns:
          The loads (FL, FR, RL, RR) [N], shape (4, ...).
        """
        front = self.m * self.g * self.b / (2 * (self.a + self.b)) + self.mu * self.g
        rear = self.m * self.g * self.a / (2 * (self.a + self.b)) + self.mu * self.g
        return jnp.stack([front, front, rear, rear])

    def validate(self, dt: float | None = None) -> "VehicleParams":
        """Check every concrete field (traced ones are skipped) and, if given, the time step.

        Args:
          dt: the fixed RK4 step [s], checked against the car's fastest mode, its stability at rest
            and the actuator's lag (:func:`jaxsusp.integrate.check_step`); None: the fields only.

        Returns:
          ``self``.

        Raises:
          ValueError: naming the field, its value and the allowed range, or the step and its bound.
          TypeError: a field that is not a real number, or a ``tyre_liftoff`` that is not a bool.
          RuntimeError: ``dt`` given before :mod:`jaxsusp.integrate` registered its step check.
        """
        positive, nonnegative = POSITIVE_FIELDS, NONNEGATIVE_FIELDS
        for f in dataclasses.fields(self):
            raw = getattr(self, f.name)
            if f.name == "actuator_tau" and raw is None:
                continue
            if f.name == "tyre_liftoff":
                if not isinstance(raw, (bool, np.bool_)):
                    raise TypeError(f"VehicleParams.tyre_liftoff = {raw!r} (one-sided tyre contact) "
                                    f"must be a bool; allowed: True or False")
                continue
            if isinstance(raw, (list, tuple)):   # a pytree node, not a leaf: JAX would split it up
                raise TypeError(f"VehicleParams.{f.name} = {_brief(raw)} is a {type(raw).__name__}; allowed: "
                                f"a number or an array (for a batch of cars: jnp.asarray({_brief(list(raw))}))")
            value = _concrete(raw)
            if value is None:
                continue
            if value.dtype.kind not in "iuf":
                shown = repr(raw) if value.size <= 4 else f"array(shape={value.shape}, dtype={value.dtype})"
                raise TypeError(f"VehicleParams.{f.name} = {shown} ({f.metadata['doc']}) must be a "
                                f"real number (a Python/NumPy int or float, or an array of them); "
                                f"got {value.dtype if hasattr(raw, 'dtype') else type(raw).__name__}")
            if f.name == "damper_eps" and value.ndim:
                # static: one number compiled into the program, shared by every car of a batch
                raise ValueError(f"VehicleParams.damper_eps = {_show(value)} must be one number (a static "
                                 f"setting shared by every car of a batch); allowed: a float > 0")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"VehicleParams.{f.name} = {_show(value)} is not finite; "
                                 f"allowed: a finite number")
            if f.name in positive and np.any(value <= 0):
                raise ValueError(f"VehicleParams.{f.name} = {_show(value)} ({f.metadata['doc']}) "
                                 f"must be > 0")
            if f.name in nonnegative and np.any(value < 0):
                raise ValueError(f"VehicleParams.{f.name} = {_show(value)} ({f.metadata['doc']}) "
                                 f"must be >= 0")
        c1, c2 = _concrete(self.c1), _concrete(self.c2)
        if c1 is not None and c2 is not None and np.any(c2 > c1):
            raise ValueError(f"VehicleParams.c2 = {_show(c2)} must be <= c1 = {_show(c1)}: "
                             f"the compression damping c1 - c2 would be negative (the damper "
                             f"would put energy in)")
        if dt is not None:
            if _step_check is None:
                raise RuntimeError("VehicleParams.validate(dt) needs the integrator's step check, which "
                                   "jaxsusp.integrate registers: import jaxsusp.integrate first")
            _step_check(self, dt)
        return self


# The step check needs the model's linearisation, and the model sits above params: the integrator
# layer registers it (jaxsusp.integrate does on import), so that params imports nothing above it.
_step_check: Callable[["VehicleParams", float], None] | None = None


def register_step_check(check: Callable[["VehicleParams", float], None]) -> None:
    """Install the check that :meth:`VehicleParams.validate` runs on its ``dt``.

    Args:
      check: ``check(params, dt)``, raising ``ValueError`` where the step ``dt`` [s] does not suit the
        car ``params`` (:func:`jaxsusp.integrate.check_step`).
    """
    global _step_check
    _step_check = check


def _concrete(x):
    """Numpy value of a concrete leaf, or None for a tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def _brief(v, n: int = 60) -> str:
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def _show(v) -> str:
    v = np.asarray(v)
    if v.size == 1:
        return f"{float(v.reshape(())):g}"
    bad = v.reshape(-1)
    return f"array(shape={v.shape}, min={bad.min():g}, max={bad.max():g})"
