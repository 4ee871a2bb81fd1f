"""The kernel's view of a car, a controller, the filters and a road stream: the rows of constants and
state it reads (layouts in ``_native/rollout.cc``), and what it can run (:func:`unsupported`)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import controllers, metrics
from ..controllers import Designed, Observation
from ..model import car_matrices
from ..road import split_delay
from .build import TARGETS, available

__all__ = ["ROWS", "N_FIXED", "KINDS", "MAX_MEMBERSHIPS", "CAR_FIELDS", "CONTROLLER_FIELDS", "unknown_field",
           "unsupported", "filter_bank"]

#: accumulator rows of the kernel (rollout.cc): sums of squares and peaks of the three body
#: accelerations, per-corner deflection, tyre deflection, lift count and travel excess, the
#: actuator forces' sums (U^2, peak, positive power, dU^2), the last force and its excess, then the
#: filter outputs (weighted RMS and VDV, band energies) from row ``N_FIXED`` on
ROWS = dict(sq=(0, 3), pk=(3, 6), d_sq=(6, 10), d_pk=(10, 14), zt_sq=(14, 18), zt_pk=(18, 22),
            lift=(22, 26), travel_ex=(26, 30), u_sq=30, u_pk=31, pwr=32, du_sq=33, u_prev=(34, 38),
            force_ex=38)
N_FIXED = 39
#: the controllers of the kernel (rollout.cc), by class name
KINDS = {"Passive": 0, "Skyhook": 1, "LQR": 2, "PSMC": 3}
MAX_MEMBERSHIPS = 9
#: every VehicleParams field the kernel accounts for (a car, or a controller's model, with any other
#: field runs on XLA: a field added to the JAX model and not to the kernel cannot give wrong results)
CAR_FIELDS = frozenset({"m", "mu", "ks", "kn", "kt", "c1", "c2", "c3", "l", "Jx", "Jy", "a", "b", "g",
                        "arb_front", "arb_rear", "actuator_tau", "damper_eps", "tyre_liftoff"})
#: every field of each controller class the kernel accounts for: read by the kernel, or consumed by
#: the class's ``prepare`` (which runs in JAX before the kernel) into a field the kernel reads
CONTROLLER_FIELDS = {
    controllers.Passive: frozenset(),
    controllers.Skyhook: frozenset({"c_sky", "u_max", "model", "ideal"}),
    controllers.LQR: frozenset({"model", "w_acc", "w_defl", "w_tyre", "w_force", "travel", "force_scale", "speed",
                                "f0", "u_max", "gain"}),
    controllers.PSMC: frozenset({"model", "k1", "k0", "T", "Q", "R", "eta", "eps", "rate", "M0", "centres",
                                 "widths", "ref_hz", "ref_zeta", "groundhook", "u_max", "reference", "robust",
                                 "stats_after", "gain", "attitude"}),
}


def unknown_field(params, controller) -> str | None:
    """The first field of the car or the controller that the kernel does not declare, else None.

    Args:
      params: the car.
      controller: the controller (a :class:`~jaxsusp.controllers.Designed` wrapper included).

    Returns:
      The field as ``Class.field`` (``VehicleParams.x``, ``controller.model.x`` for a controller's
      model, or the controller's class where the class itself is unknown), or None.
    """
    for f in dataclasses.fields(params):
        if f.name not in CAR_FIELDS:
            return f"VehicleParams.{f.name}"
    law = _law(controller)
    known = CONTROLLER_FIELDS.get(type(law))    # the classes themselves: a subclass may change the law
    if known is None:
        return type(law).__name__
    for f in dataclasses.fields(law):
        if f.name not in known:
            return f"{type(law).__name__}.{f.name}"
    model = getattr(law, "model", None)
    if model is not None:
        for f in dataclasses.fields(model):
            if f.name not in CAR_FIELDS:
                return f"{type(law).__name__}.model.{f.name}"
    return None


def unsupported(params, controller, dtype, road=None) -> str | None:
    """Why the native kernel cannot run a problem, from static facts only: the controller's road preview
    and class, the actuator and tyre models, the dtype, the backend and, for a road stream, its keys'
    generator.

    Args:
      params: the car (:class:`~jaxsusp.VehicleParams`).
      controller: the controller, a :class:`~jaxsusp.controllers.Designed` wrapper included.
      dtype: the rollout's dtype.
      road: the road (samples or an :class:`~jaxsusp.road.ISO8608Stream`), or None.

    Returns:
      The reason as a sentence, or None where the kernel can run it.
    """
    preview = getattr(controller, "preview", None)
    if preview is not None:
        return (f"it runs controllers without road preview only ({type(_law(controller)).__name__}.preview = "
                f"{preview})")
    unknown = unknown_field(params, controller)
    controller = _law(controller)
    kind = type(controller).__name__
    if unknown == kind:
        return (f"it runs the Passive, Skyhook, LQR and PSMC controllers themselves (got {kind}; a subclass "
                f"may change the law)")
    if unknown is not None:
        return f"it does not know the field {unknown} (the kernel declares the fields it reads)"
    if params.actuator_tau is not None:
        return "it runs the ideal actuator only (actuator_tau = None)"
    if params.tyre_liftoff:
        return "it runs the two-sided tyre only (tyre_liftoff = False)"
    model = getattr(controller, "model", None)
    # Skyhook's law does not use its model's actuator (LQR's gain and PSMC's prediction do)
    if kind != "Skyhook" and model is not None and model.actuator_tau is not None:
        return (f"it runs controllers designed for the ideal actuator only (the {kind} model's actuator_tau "
                f"is {model.actuator_tau!r}; model_actuator_tau=None designs for the ideal one)")
    # the caller's layout: batch axes lead, the memberships are the last axis
    if kind == "PSMC" and not 1 <= np.shape(controller.centres)[-1] <= MAX_MEMBERSHIPS:
        return f"it runs 1 to {MAX_MEMBERSHIPS} fuzzy memberships per input (got {np.shape(controller.centres)[-1]})"
    if np.dtype(dtype).name not in TARGETS:
        return f"it runs float32 and float64 only (got {np.dtype(dtype).name})"
    if road is not None and not isinstance(road, (jax.Array, np.ndarray)):
        impl = str(jax.config.jax_default_prng_impl)
        if np.shape(road.keys)[0] != 2 or impl != "threefry2x32" or not jax.config.jax_threefry_partitionable:
            return (f"it draws road streams with JAX's default generator only (threefry2x32, partitionable; "
                    f"got {impl}, keys of {np.shape(road.keys)[0]} words)")
    if jax.default_backend() != "cpu":
        return f"it runs on the CPU only (the default backend is {jax.default_backend()})"
    ok, why = available()
    return None if ok else why


def _law(controller):
    """The controller whose law runs: a :class:`~jaxsusp.controllers.Designed` wrapper (a design
    computed once, as the sweeps build them) runs its inner controller's law."""
    while type(controller) is Designed:
        controller = controller.inner
    return controller


def _rows(value, event_shape, B: int, dtype):
    """A leaf of event shape ``event_shape`` with or without a trailing batch axis -> (prod, B) rows."""
    v = jnp.asarray(value, dtype)
    if v.ndim == len(event_shape):
        v = v[..., None]
    return jnp.broadcast_to(v, tuple(event_shape) + (B,)).reshape(-1, B)


def _controller_rows(controller, params, x0, q0, dt_control: float, B: int, dtype):
    """The kernel's view of ``controller`` (prepared, batch-last): ``(kind, constants (NCP, B),
    state (NS, B), flags, memberships, the model's damper eps)``; layouts in rollout.cc."""
    controller = _law(controller)          # prepared: a Designed's inner controller carries its design
    kind = KINDS[type(controller).__name__]
    rows = functools.partial(_rows, B=B, dtype=dtype)
    one = jnp.zeros((1, B), dtype)
    if kind == KINDS["Passive"]:
        return kind, one, one, 0, 0, 0.0
    model = controller.model
    big = jnp.asarray(np.inf, dtype)
    u_max = lambda c: rows(big if c.u_max is None else c.u_max, ())  # noqa: E731
    if kind == KINDS["Skyhook"]:
        P = car_matrices(model).P
        ctl = jnp.concatenate([rows(P, (4, 3)), rows(controller.c_sky, ()), rows(model.c1, ()),
                               u_max(controller)])
        return kind, ctl, one, int(bool(controller.ideal)), 0, float(model.damper_eps)
    if kind == KINDS["LQR"]:
        ctl = jnp.concatenate([rows(controller.gain, (4, 18)), u_max(controller)])
        return kind, ctl, one, 0, 0, float(model.damper_eps)
    c = controller
    n = int(np.shape(c.centres)[2])
    mats = car_matrices(model)
    om = 2 * math.pi * jnp.asarray(c.ref_hz, dtype)          # as PSMC.update computes it
    ctl = jnp.concatenate([
        rows(c.gain, (4, 3)), rows(c.attitude, (3, 4)), rows(mats.P, (4, 3)), rows(mats.G, (3, 4)),
        rows(c.k1, (3,)), rows(c.k0, (3,)), rows(c.eta, (3,)), rows(1 / jnp.asarray(c.eps, dtype), (3,)),
        rows(1 / jnp.asarray(c.T, dtype), ()),
        rows(c.rate, ()), rows(c.M0, ()), rows(om, ()), rows(c.ref_zeta, ()), rows(c.groundhook, ()),
        u_max(c), rows(model.ks, ()), rows(model.kn, ()), rows(model.c1, ()), rows(model.c2, ()),
        rows(model.c3, ()), *(rows(k, ()) for k in _bar_rows(model)),
        rows(c.centres, (3, 2, n)), rows(1 / jnp.asarray(c.widths, dtype), (3, 2, n))])
    st = c.init(Observation(jnp.zeros((), dtype), x0, q0, dt_control))
    state = jnp.concatenate([rows(st.int_e, (3,)), rows(st.y_r, (3,)), rows(st.dy_r, (3,)),
                             rows(st.w, (3, n * n))])
    flags = 2 * (c.reference == "lowpass") + 4 * (c.robust == "sat")
    return kind, ctl, state, flags, n, float(model.damper_eps)


def _bar_rows(p):
    """The anti-roll bars' stiffness at the corners, ``(k_af / l^2, k_ar / l^2)`` [N/m], as
    :func:`jaxsusp.model.anti_roll_force` computes them."""
    inv_l2 = 1.0 / (p.l * p.l)
    return p.arb_front * inv_l2, p.arb_rear * inv_l2


def _car_rows(params, B: int, dtype):
    """The per-car constants (19, B) of the kernel: ks kn kt c1 c2 c3 l/2 a b 1/m 1/Jy 1/Jx 1/mu F_s1..4, then
    the anti-roll bars' k_af / l^2 and k_ar / l^2 (rollout.cc: CAR_ARB)."""
    row = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (B,))  # noqa: E731
    p = params
    rows = [p.ks, p.kn, p.kt, p.c1, p.c2, p.c3, p.l / 2, p.a, p.b, 1 / p.m, 1 / p.Jy, 1 / p.Jx, 1 / p.mu]
    static = jnp.asarray(p.static_wheel_load(), dtype)
    static = jnp.broadcast_to(static.reshape((4, -1)), (4, B))     # (4,) for an unbatched car
    bars = jnp.stack([row(k) for k in _bar_rows(p)])
    return jnp.concatenate([jnp.stack([row(v) for v in rows]), static, bars], 0)


def filter_bank(dt: float, weighted: bool, bands):
    """The biquad chains of the kernel for the ISO 2631-1 weightings and the band filters.

    A chain filters one body acceleration (0 heave, 1 pitch, 2 roll) through its own sections and
    adds y^2 to one accumulator row.

    Args:
      dt: the step [s].
      weighted: the Wk/We weightings too.
      bands: ``(f_lo, f_hi)`` [Hz] pairs.

    Returns:
      ``(sos (NSEC, 5), chains (NCH, 4), quartic chain, rows, row count)``: the sections' b0 b1 b2 a1 a2,
      each chain's (signal, first section, end section, row), the chain whose y^4 is summed too (-1:
      none), and ``rows`` mapping the statistics of streaming_summary to accumulator rows.
    """
    fs = 1.0 / dt
    sections, chains, rows = [], [], {}
    next_row = N_FIXED

    def chain(sos, signal):
        nonlocal next_row
        sos = np.asarray(sos, np.float64)
        lo = len(sections)
        sections.extend(np.stack([sos[:, 0], sos[:, 1], sos[:, 2], sos[:, 4], sos[:, 5]], 1))
        chains.append((signal, lo, len(sections), next_row))
        next_row += 1
        return next_row - 1

    quartic = -1
    if weighted:
        wk, we = metrics.weighting_sos("Wk", fs), metrics.weighting_sos("We", fs)
        rows["w_sq"] = (chain(wk, 0), chain(we, 1), chain(we, 2))
        quartic = 0
        rows["w4"] = next_row
        next_row += 1
    rows["bands"] = [tuple(chain(metrics.band_sos(lo, hi, fs), s) for s in range(3)) for lo, hi in bands]
    sos = np.asarray(sections, np.float64).reshape(-1, 5)
    return sos, np.asarray(chains, np.int32).reshape(-1, 4), quartic, rows, next_row


def _road_constants(road, dtype):
    """A stream's kernel inputs: keys (2, B) uint32, (a, b, frac) (3, B) and the rear delays (B,) int32."""
    a, b, ds = road.ou_coefficients(dtype)
    B = road.keys.shape[-1]
    if road.layout == "delayed":
        whole, frac = split_delay(road.wheelbase.astype(dtype) / ds, dtype, road.history - 2)
    else:
        whole, frac = jnp.zeros((B,), jnp.int32), jnp.zeros((B,), dtype)
    return (jnp.asarray(road.keys, jnp.uint32), jnp.stack([a, b, frac]).astype(dtype),
            jnp.broadcast_to(whole.astype(jnp.int32), (B,)))


def _no_stream(dtype):
    """:func:`_road_constants`' placeholders where the road is given (not read)."""
    return jnp.zeros((2, 1), jnp.uint32), jnp.zeros((3, 1), dtype), jnp.zeros((1,), jnp.int32)


def _stream_attrs(stream):
    """The kernel's road attributes for ``stream`` = (tracks, history, steps), or None: a given road."""
    n_tracks, history, steps = stream or (0, 0, 0)
    return dict(road_tracks=np.int64(n_tracks), road_history=np.int64(history), road_steps=np.int64(steps))
