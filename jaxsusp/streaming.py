"""Metrics accumulated inside the rollout: memory independent of the duration.

:func:`streaming_summary` returns the ``(init, update, finalize)`` triple that
:func:`jaxsusp.simulate.rollout` carries through its scan. It computes the same quantities as
:func:`jaxsusp.metrics.summary` does from a recorded trajectory (running sums of squares, running
peaks, the ISO 2631-1 weightings as IIR filters in the carry), plus band energies by a streaming
filter bank and a divergence flag, so a Monte Carlo sweep or a tuning loss never materialises a
time history. All arrays are batch-last.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from . import metrics
from .integrate import is_traced, real_number, warmup_problem, warmup_steps
from .model import car_matrices, suspension_deflection

__all__ = ["streaming_summary", "DIVERGENCE_DEFLECTION", "band_name", "bands_problem"]

DIVERGENCE_DEFLECTION = metrics.DIVERGENCE_DEFLECTION   #: [m], shared with metrics.summary


def band_name(signal: str, band) -> str:
    """The metric key of a band's RMS, e.g. ``heave_acc_band_10_20_rms``.

    Args:
      signal: ``"heave"``, ``"pitch"`` or ``"roll"``.
      band: ``(f_lo, f_hi)`` [Hz]; a decimal point is written ``p``.

    Returns:
      The key.
    """
    lo, hi = band
    fmt = lambda f: f"{f:g}".replace(".", "p")  # noqa: E731
    return f"{signal}_acc_band_{fmt(lo)}_{fmt(hi)}_rms"


def bands_problem(bands, dt: float) -> str | None:
    """Why ``bands`` is not a valid sequence of frequency bands, else None.

    The one check of :func:`jaxsusp.simulate_metrics` and the sweep files: bands ``(f_lo, f_hi)``
    [Hz] with ``0 <= f_lo < f_hi < 1 / (2 dt)`` (below the Nyquist frequency), each given once.

    Args:
      bands: the bands to check, a sequence of pairs [Hz] (static).
      dt: the step [s].

    Returns:
      None, or a message naming the offending band by its index and ending with what is allowed.
    """
    nyquist = 0.5 / dt
    allowed = (f"allowed: a sequence of (f_lo, f_hi) pairs [Hz] with 0 <= f_lo < f_hi < fs/2 = "
               f"{nyquist:g} Hz, e.g. ((0.0, 5.0), (10.0, 20.0))")
    if is_traced(bands):
        return "bands are traced (JAX tracers); they must be static Python numbers; " + allowed
    if isinstance(bands, (str, bytes, dict)) or not hasattr(bands, "__iter__"):
        return f"bands = {bands!r} is not a sequence of bands; {allowed}"
    seen = {}
    for i, b in enumerate(bands):
        pair = list(b) if hasattr(b, "__iter__") and not isinstance(b, (str, bytes, dict)) else None
        if pair is None or len(pair) != 2:
            return f"band {i} = {b!r} is not a pair (f_lo, f_hi); {allowed}"
        lo, hi = (real_number(f) for f in pair)
        if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
            return f"band {i} = {b!r} must hold two finite numbers [Hz]; {allowed}"
        if not 0 <= lo < hi:
            return f"band {i} = {b!r} must have 0 <= f_lo < f_hi [Hz]; {allowed}"
        if hi >= nyquist:
            return f"band {i} = {b!r} reaches the Nyquist frequency {nyquist:g} Hz; {allowed}"
        if (lo, hi) in seen:    # both would write the same metric keys
            return f"{list(pair)!r} is given twice (bands {seen[(lo, hi)]} and {i}); allowed: each band once"
        seen[(lo, hi)] = i
    return None


def streaming_summary(params, n_steps: int, dt: float, *, warmup: float = 0.0,
                      weighted: bool = True, bands=((0.0, 5.0), (10.0, 20.0)),
                      travel_limit: float | None = None, force_limit: float | None = None):
    """Accumulator for :func:`~jaxsusp.simulate.rollout` giving :func:`metrics.summary`'s metrics.

    Args:
      params: the plant's batch-last :class:`~jaxsusp.VehicleParams`.
      n_steps: number of integration steps (the rollout visits ``n_steps + 1`` samples).
      dt: step [s].
      warmup: seconds dropped from every statistic [s], static (filters still run through it).
      weighted: include the ISO 2631-1 weighted RMS and VDV.
      bands: frequency bands [Hz]; for each, the RMS of heave, pitch and roll acceleration after a
        8th-order Butterworth band filter (:func:`metrics.band_sos`): a streaming estimate of the
        band energy (the filter skirts make it read slightly below the exact band RMS of the
        record's spectrum; see ``band_sos``).
      travel_limit: suspension travel [m] for ``travel_excess_rms`` (None: not computed).
      force_limit: actuator force [N] for ``force_excess_rms`` (None: not computed).

    Returns:
      ``(init, update, finalize)``; ``finalize(acc)`` returns a dict of (B,) arrays with the keys of
      :func:`metrics.summary`, the band RMS values (:func:`band_name`), ``diverged`` (1.0 where any
      state became non-finite or a deflection exceeded :data:`DIVERGENCE_DEFLECTION`) and
      ``diverged_step`` (first such step, -1 if none). With ``travel_limit`` [m] also
      ``travel_excess_rms``, the RMS over time of ``max(|d_i| - limit, 0)`` (worst corner), and with
      ``force_limit`` [N] ``force_excess_rms`` likewise for the actuator forces: smooth (C1)
      measures of a limit's violation, for tuning penalties (a peak has a gradient at one sample only).

    Raises:
      ValueError: a warm-up that is traced, negative, not finite, or not shorter than the run, or
        a band outside ``(0, 1 / (2 dt))``.
    """
    fs = 1.0 / dt
    problem = warmup_problem(warmup, dt, n_steps)
    if problem:
        raise ValueError(f"warmup = {problem}")
    k0 = warmup_steps(warmup, dt)
    n_meas = n_steps + 1 - k0
    n_rate = n_meas - (k0 == 0)          # force differences end at the measured samples k >= 1
    mats = car_matrices(params)
    wk, we = metrics.weighting_sos("Wk", fs), metrics.weighting_sos("We", fs)
    band_filters = [metrics.band_sos(lo, hi, fs) for lo, hi in bands]
    static = mats.static_load

    def signals(sample):
        d, v = suspension_deflection(params, sample.x, mats)
        zt = sample.x.wheel - sample.q
        return sample.dx.body_rate, d, v, zt, sample.u

    def init(sample0):
        acc, d, _, _, _ = signals(sample0)
        B = d.shape[-1]
        z = lambda *shape: jnp.zeros(shape + (B,), d.dtype)  # noqa: E731
        state = dict(sq=z(3), pk=z(3), d_sq=z(4), d_pk=z(4), zt_sq=z(4), zt_pk=z(4), u_sq=z(),
                     u_pk=z(), pwr=z(), lift=z(4), bad_step=jnp.full((B,), -1, jnp.int32),
                     du_sq=z(), u_prev=jnp.zeros_like(sample0.u))
        if weighted:
            state.update(wk=metrics.sos_init(wk, (B,), d.dtype), we=metrics.sos_init(we, (2, B), d.dtype),
                         w_sq=z(3), w4=z())
        state["bands"] = [(metrics.sos_init(f, (3, B), d.dtype), z(3)) for f in band_filters]
        if params.tyre_liftoff:
            state["load_sq"] = z(4)
        if travel_limit is not None:
            state["travel_ex"] = z(4)
        if force_limit is not None:
            state["force_ex"] = z()
        return state

    def update(st, sample):
        acc, d, v, zt, u = signals(sample)
        on = (sample.k >= k0).astype(d.dtype)          # measured sample?
        new = dict(st)
        new["sq"] = st["sq"] + on * acc * acc
        new["pk"] = jnp.maximum(st["pk"], on * jnp.abs(acc))
        new["d_sq"] = st["d_sq"] + on * d * d
        new["d_pk"] = jnp.maximum(st["d_pk"], on * jnp.abs(d))
        new["zt_sq"] = st["zt_sq"] + on * zt * zt
        new["zt_pk"] = jnp.maximum(st["zt_pk"], on * jnp.abs(zt))
        new["lift"] = st["lift"] + on * (params.kt * zt > static).astype(d.dtype)
        if params.tyre_liftoff:     # in flight the load lost is the static load, no more
            new["load_sq"] = st["load_sq"] + on * jnp.minimum(params.kt * zt, static) ** 2
        new["u_sq"] = st["u_sq"] + on * jnp.sum(u * u, 0)
        du = u - st["u_prev"]                           # force change over one step (zero-order hold)
        new["du_sq"] = st["du_sq"] + on * (sample.k >= 1).astype(d.dtype) * jnp.sum(du * du, 0)
        new["u_prev"] = u
        new["u_pk"] = jnp.maximum(st["u_pk"], on * jnp.max(jnp.abs(u), 0))
        new["pwr"] = st["pwr"] + on * jnp.sum(jnp.maximum(metrics.actuator_power(u, v), 0.0), 0)
        if weighted:
            yk, new["wk"] = metrics.sos_step(wk, st["wk"], acc[0])
            ye, new["we"] = metrics.sos_step(we, st["we"], acc[1:])
            yw = jnp.concatenate([yk[None], ye], 0)
            new["w_sq"] = st["w_sq"] + on * yw * yw
            new["w4"] = st["w4"] + on * yk ** 4
        bands_new = []
        for f, (fstate, sq) in zip(band_filters, st["bands"]):
            y, fstate = metrics.sos_step(f, fstate, acc)
            bands_new.append((fstate, sq + on * y * y))
        new["bands"] = bands_new
        if travel_limit is not None:
            new["travel_ex"] = st["travel_ex"] + on * jnp.maximum(jnp.abs(d) - travel_limit, 0.0) ** 2
        if force_limit is not None:
            new["force_ex"] = st["force_ex"] + on * jnp.sum(jnp.maximum(jnp.abs(u) - force_limit, 0.0) ** 2, 0)
        ok = metrics.within_bounds(sample.x, d, axis=0)
        new["bad_step"] = jnp.where((st["bad_step"] < 0) & ~ok, sample.k.astype(jnp.int32), st["bad_step"])
        return new

    def finalize(st):
        n = float(n_meas)
        out = {}
        for i, name in enumerate(("heave", "pitch", "roll")):
            out[f"{name}_acc_rms"] = jnp.sqrt(st["sq"][i] / n)
            out[f"{name}_acc_peak"] = st["pk"][i]
        if weighted:
            out["heave_acc_wk_rms"] = jnp.sqrt(st["w_sq"][0] / n)
            out["pitch_acc_we_rms"] = jnp.sqrt(st["w_sq"][1] / n)
            out["roll_acc_we_rms"] = jnp.sqrt(st["w_sq"][2] / n)
            out["heave_vdv_wk"] = (st["w4"] / fs) ** 0.25
        out["susp_defl_rms"] = jnp.max(jnp.sqrt(st["d_sq"] / n), 0)
        out["susp_defl_peak"] = jnp.max(st["d_pk"], 0)
        out["tyre_defl_rms"] = jnp.max(jnp.sqrt(st["zt_sq"] / n), 0)
        out["tyre_defl_peak"] = jnp.max(st["zt_pk"], 0)
        if params.tyre_liftoff:
            out["tyre_load_ratio"] = jnp.max(jnp.sqrt(st["load_sq"] / n) / static, 0)
        else:
            out["tyre_load_ratio"] = jnp.max(params.kt * jnp.sqrt(st["zt_sq"] / n) / static, 0)
        out["tyre_liftoff_fraction"] = jnp.max(st["lift"] / n, 0)
        out["force_rms"] = jnp.sqrt(st["u_sq"] / (4.0 * n))
        out["force_peak"] = st["u_pk"]
        out["force_rate_rms"] = jnp.sqrt(st["du_sq"] / (4.0 * n_rate)) * fs
        out["power_mean"] = st["pwr"] / n
        for band, (_, sq) in zip(bands, st["bands"]):
            for i, name in enumerate(("heave", "pitch", "roll")):
                out[band_name(name, band)] = jnp.sqrt(sq[i] / n)
        if travel_limit is not None:
            out["travel_excess_rms"] = jnp.max(jnp.sqrt(st["travel_ex"] / n + 1e-30), 0)
        if force_limit is not None:
            out["force_excess_rms"] = jnp.sqrt(st["force_ex"] / (4.0 * n) + 1e-30)
        out["diverged"] = (st["bad_step"] >= 0).astype(st["sq"].dtype)
        out["diverged_step"] = st["bad_step"]
        # a diverged element's statistics are meaningless: make that impossible to miss
        bad = st["bad_step"] >= 0
        for k in list(out):
            if k not in ("diverged", "diverged_step"):
                out[k] = jnp.where(bad, jnp.nan, out[k])
        return out

    return init, update, finalize
