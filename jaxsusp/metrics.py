"""Signal metrics for ride comfort and road holding: pure JAX, jit- and vmap-able, no I/O.

Convention (as in ``scipy.signal``): every function acts along ``axis`` (default -1, the time
axis) and keeps the other axes. ``fs`` is the sample rate [Hz]; where a filter design depends on
it, it is a static Python float (part of the compiled program).

Contents
    rms, peak, mean_abs, crest_factor            plain statistics
    weighting_response, weighting_sos            ISO 2631-1 weightings Wk, We, Wd (analog / digital)
    sos_init, sos_step                           streaming biquad cascade (usable inside a scan)
    weight, rms_weighted, vdv                    weighted signal, weighted RMS, vibration dose
    welch, band_power, band_rms                  PSD (scipy.signal.welch defaults), band energy
    dynamic_tyre_load_ratio, tyre_liftoff_fraction,
    actuator_power                               suspension helpers
"""

from __future__ import annotations

import functools
import math
import re

import jax
import jax.numpy as jnp
import jax.scipy.signal
import numpy as np

from .integrate import is_traced, real_number, warmup_problem, warmup_steps
from .params import VehicleParams

__all__ = ["rms", "peak", "mean_abs", "crest_factor", "WEIGHTINGS", "weighting_response",
           "weighting_sos", "butterworth_sos", "band_sos", "sos_init", "sos_step", "weight", "rms_weighted", "vdv", "welch",
           "band_power", "band_rms", "dynamic_tyre_load_ratio", "tyre_liftoff_fraction", "actuator_power", "summary", "DIVERGENCE_DEFLECTION", "within_bounds",
           "SUMMARY_UNITS", "BAND_METRIC", "metric_unit"]


def _float(x):
    """``x`` as a JAX array of a floating dtype (integers are promoted to the default float)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(jnp.result_type(float))


def _signal(x, axis):
    """``x`` as a float array (:func:`_float`) with at least one sample along ``axis``: a statistic
    of no samples is an error, not a NaN or a silent 0."""
    x = _float(x)
    axes = (axis,) if isinstance(axis, int) else tuple(axis)
    for a in axes:
        if not -x.ndim <= a < x.ndim:
            raise ValueError(f"axis = {a} is out of range for a signal of shape {x.shape}")
        if x.shape[a] == 0:
            raise ValueError(f"x (the signal) has no samples along axis {a} (shape {x.shape}); "
                             f"allowed: at least one sample")
    return x


def _sample_rate(fs) -> float:
    """``fs`` [Hz] as a float, checked: a positive finite number (static)."""
    if is_traced(fs):
        raise ValueError("fs must be a static Python number [Hz], not a traced value")
    value = real_number(fs)
    if value is None or not (math.isfinite(value) and value > 0):
        raise ValueError(f"fs = {fs!r} must be a positive finite sample rate [Hz]")
    return value


# --------------------------------------------------------------------------- plain statistics
def rms(x, axis=-1):
    """Root mean square ``sqrt(mean(x**2))`` along ``axis`` (units of x).

    Args:
      x: the signal, any shape, time along ``axis``.
      axis: the time axis (or axes).

    Returns:
      The RMS, ``x``'s shape without ``axis`` (units of x).

    Raises:
      ValueError: ``axis`` out of range, or no samples along it.
    """
    x = _signal(x, axis)
    return jnp.sqrt(jnp.mean(x * x, axis=axis))


def peak(x, axis=-1):
    """Peak magnitude ``max |x|`` along ``axis`` (units of x).

    Args:
      x: the signal, any shape, time along ``axis``.
      axis: the time axis (or axes).

    Returns:
      The peak, ``x``'s shape without ``axis`` (units of x).

    Raises:
      ValueError: ``axis`` out of range, or no samples along it.
    """
    return jnp.max(jnp.abs(_signal(x, axis)), axis=axis)


def mean_abs(x, axis=-1):
    """Mean magnitude ``mean |x|`` along ``axis`` (units of x).

    Args:
      x: the signal, any shape, time along ``axis``.
      axis: the time axis (or axes).

    Returns:
      The mean magnitude, ``x``'s shape without ``axis`` (units of x).

    Raises:
      ValueError: ``axis`` out of range, or no samples along it.
    """
    return jnp.mean(jnp.abs(_signal(x, axis)), axis=axis)


def crest_factor(x, axis=-1):
    """Crest factor ``peak(x) / rms(x)`` (dimensionless; sqrt(2) for a sine, 1 for a square).

    Args:
      x: the signal, any shape, time along ``axis``.
      axis: the time axis (or axes).

    Returns:
      The crest factor, ``x``'s shape without ``axis``.

    Raises:
      ValueError: ``axis`` out of range, or no samples along it.
    """
    return peak(x, axis) / rms(x, axis)


# --------------------------------------------------------------------------- ISO 2631-1 weightings
#: Parameters of the ISO 2631-1 (1997) weightings, frequencies in Hz. Wk: vertical whole-body
#: vibration (seat/floor z); We: rotational vibration (pitch, roll); Wd: horizontal (x, y).
#: ``f5 = None`` means the weighting has no upward-step section Hs.
WEIGHTINGS = {
    "Wk": dict(f1=0.4, f2=100.0, f3=12.5, f4=12.5, Q4=0.63, f5=2.37, Q5=0.91, f6=3.35, Q6=0.91),
    "We": dict(f1=0.4, f2=100.0, f3=1.0, f4=1.0, Q4=0.63, f5=None, Q5=None, f6=None, Q6=None),
    "Wd": dict(f1=0.4, f2=100.0, f3=2.0, f4=2.0, Q4=0.63, f5=None, Q5=None, f6=None, Q6=None),
}
_Q_BAND = 1.0 / math.sqrt(2.0)  # Q1 = Q2: the band limits are 2nd-order Butterworth filters


def _canonical(name):
    for key in WEIGHTINGS:
        if key.lower() == str(name).lower():
            return key
    raise ValueError(f"unknown weighting {name!r}; expected one of {sorted(WEIGHTINGS)}")


def _analog_sections(name):
    """Analog second-order sections ``(B, A, f_char)`` of a weighting, float64.

    ``B = (B0, B1, B2)`` and ``A = (A0, A1, A2)`` are the coefficients of
    ``H(s) = (B0 s^2 + B1 s + B2) / (A0 s^2 + A1 s + A2)``, s in rad/s; ``f_char`` [Hz] is the
    section's characteristic frequency, where the bilinear transform is prewarped.
    """
    p = WEIGHTINGS[_canonical(name)]
    w = {k: 2.0 * math.pi * v for k, v in p.items() if k.startswith("f") and v is not None}
    sections = [
        # Hh = s^2 / (s^2 + w1 s/Q1 + w1^2): high-pass band limit
        ((1.0, 0.0, 0.0), (1.0, w["f1"] / _Q_BAND, w["f1"] ** 2), p["f1"]),
        # Hl = w2^2 / (s^2 + w2 s/Q2 + w2^2): low-pass band limit
        ((0.0, 0.0, w["f2"] ** 2), (1.0, w["f2"] / _Q_BAND, w["f2"] ** 2), p["f2"]),
        # Ht = (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2): acceleration-velocity transition
        ((0.0, 1.0 / w["f3"], 1.0), (1.0 / w["f4"] ** 2, 1.0 / (p["Q4"] * w["f4"]), 1.0), p["f4"]),
    ]
    if p["f5"] is not None:
        # Hs = (s^2 + w5 s/Q5 + w5^2) / (s^2 + w6 s/Q6 + w6^2): upward step. No extra gain: it
        # tends to 1 at high frequency and to (f5/f6)^2 at low frequency (ISO 2631-1 Table 3:
        # Wk is ~0.48 around 1 Hz and ~1 at 5-8 Hz). Prewarped at the geometric mean of f5, f6.
        sections.append(((1.0, w["f5"] / p["Q5"], w["f5"] ** 2),
                         (1.0, w["f6"] / p["Q6"], w["f6"] ** 2), math.sqrt(p["f5"] * p["f6"])))
    return sections


def weighting_response(name, f):
    """Complex analog response ``W(j 2 pi f) = Hh Hl Ht [Hs]`` of an ISO 2631-1 weighting.

    The sections are those of ISO 2631-1 Annex A, with w = 2 pi f and s = j w:
    Hh = s^2/(s^2 + w1 s/Q1 + w1^2), Hl = w2^2/(s^2 + w2 s/Q2 + w2^2), Q1 = Q2 = 1/sqrt(2),
    Ht = (1 + s/w3)/(1 + s/(Q4 w4) + s^2/w4^2), Hs = (s^2 + w5 s/Q5 + w5^2)/(s^2 + w6 s/Q6 + w6^2).

    Args:
      name: "Wk" (vertical), "We" (rotational) or "Wd" (horizontal); case-insensitive, static.
      f: frequencies [Hz], any shape.

    Returns:
      A complex array of the shape of ``f`` (dimensionless; |W| is the weighting factor).

    Raises:
      ValueError: an unknown weighting.
    """
    s = 2j * jnp.pi * _float(f)
    h = jnp.ones_like(s)
    for (b0, b1, b2), (a0, a1, a2), _ in _analog_sections(name):
        h = h * ((b0 * s + b1) * s + b2) / ((a0 * s + a1) * s + a2)
    return h


def weighting_sos(name, fs):
    """Digital second-order sections of an ISO 2631-1 weighting at sample rate ``fs`` [Hz].

    Each analog section is mapped by the bilinear transform ``s = K (z - 1)/(z + 1)`` with
    ``K = w_c / tan(w_c / (2 fs))``, so the digital response equals the analog one exactly at the
    section's characteristic frequency f_c (w_c = 2 pi f_c; f1, f2, f4 and sqrt(f5 f6)). Where
    f_c > fs/4 (the 100 Hz band limit when fs < 400 Hz) the section is prewarped at fs/4 instead,
    since tan() blows up at Nyquist; such a band limit lies outside the band that fs resolves.

    Args:
      name: "Wk", "We" or "Wd"; case-insensitive.
      fs: sample rate [Hz], a positive finite number (static).

    Returns:
      A numpy float64 array (n_sections, 6), scipy's sos layout ``b0 b1 b2 a0 a1 a2``, a0 = 1.
      The same layout is accepted by :func:`sos_step` and ``scipy.signal.sosfilt``.

    Raises:
      ValueError: an unknown weighting, or ``fs`` not a positive finite number.
    """
    return _bilinear(_analog_sections(name), fs)


def _bilinear(sections, fs):
    """Bilinear transform of analog sections ``(B, A, f_c)``, prewarped at each f_c (<= fs/4)."""
    fs = _sample_rate(fs)
    rows = []
    for (B0, B1, B2), (A0, A1, A2), fc in sections:
        wc = 2.0 * math.pi * min(fc, fs / 4.0)
        K = wc / math.tan(wc / (2.0 * fs))
        # (z+1)^2 H(s) with s = K (z-1)/(z+1), written in powers of z^-1
        b = [B0 * K * K + B1 * K + B2, 2.0 * (B2 - B0 * K * K), B0 * K * K - B1 * K + B2]
        a = [A0 * K * K + A1 * K + A2, 2.0 * (A2 - A0 * K * K), A0 * K * K - A1 * K + A2]
        rows.append([*(bi / a[0] for bi in b), 1.0, a[1] / a[0], a[2] / a[0]])
    return np.asarray(rows, dtype=np.float64)


def butterworth_sos(btype, f, fs, order=4):
    """Digital Butterworth filter as second-order sections (bilinear, prewarped at ``f``).

    ``btype`` "lowpass" or "highpass", cut-off ``f`` [Hz], even ``order``. The analog prototype
    has sections ``w^2/(s^2 + w s/Q_k + w^2)`` (or ``s^2/...``) with ``Q_k = 1/(2 cos theta_k)``,
    ``theta_k = pi (2k - 1)/(2 order)``. A band [f_lo, f_hi] is a highpass at f_lo cascaded with a
    lowpass at f_hi (:func:`band_sos`): the streaming band-energy estimator of the sweeps.

    Args:
      btype: ``"lowpass"`` or ``"highpass"``.
      f: cut-off [Hz], in ``(0, fs / 2)``.
      fs: sample rate [Hz], a positive finite number.
      order: filter order, even, >= 2.

    Returns:
      A numpy float64 array (order / 2, 6) in scipy's sos layout.

    Raises:
      ValueError: an odd or too small order, a cut-off out of range, or an unknown ``btype``.
    """
    if order % 2 or order < 2:
        raise ValueError(f"order = {order} must be an even number >= 2")
    fs = _sample_rate(fs)
    value = real_number(f)
    if value is None or not 0 < value < fs / 2:
        raise ValueError(f"f = {f!r} Hz is out of range; allowed: 0 < f < fs/2 = {fs / 2:g} Hz")
    w = 2.0 * math.pi * value
    sections = []
    for k in range(1, order // 2 + 1):
        q = 1.0 / (2.0 * math.cos(math.pi * (2 * k - 1) / (2 * order)))
        num = (0.0, 0.0, w * w) if btype == "lowpass" else (1.0, 0.0, 0.0)
        if btype not in ("lowpass", "highpass"):
            raise ValueError(f"btype = {btype!r} must be 'lowpass' or 'highpass'")
        sections.append((num, (1.0, w / q, w * w), f))
    return _bilinear(sections, fs)


def _check_band(f_lo, f_hi) -> None:
    """``ValueError`` for a concrete band that is empty or reversed (it would silently measure 0)."""
    if is_traced(f_lo) or is_traced(f_hi):
        return                          # traced edges: their values are not known here
    lo, hi = np.asarray(f_lo, dtype=float), np.asarray(f_hi, dtype=float)
    if np.any(~(lo < hi)):
        raise ValueError(f"f_lo = {f_lo!r} must be < f_hi = {f_hi!r} [Hz]; allowed: 0 <= f_lo < f_hi")


def band_sos(f_lo, f_hi, fs, order=8):
    """Band filter [f_lo, f_hi] Hz: Butterworth highpass at f_lo (none if f_lo <= 0) then
    lowpass at f_hi, each of ``order``; sections in scipy's sos layout.

    Order 8 because the article's bands are narrow: 10-20 Hz is one octave, and with order 4 the
    two skirts overlap so much that the gain drops below 1 inside the band (0.90 at the 12 Hz
    wheel hop, 0.94 mid-band), so the band RMS reads low.

    Args:
      f_lo: lower band edge [Hz] (``<= 0``: no highpass).
      f_hi: upper band edge [Hz], > ``f_lo`` and < ``fs / 2``.
      fs: sample rate [Hz].
      order: order of each of the two filters, even.

    Returns:
      A numpy float64 array (n_sections, 6) in scipy's sos layout.

    Raises:
      ValueError: an empty or reversed band, or an edge out of range.
    """
    _check_band(f_lo, f_hi)
    parts = [] if f_lo <= 0 else [butterworth_sos("highpass", f_lo, fs, order)]
    parts.append(butterworth_sos("lowpass", f_hi, fs, order))
    return np.concatenate(parts, axis=0)


# --------------------------------------------------------------------------- biquad cascade
def sos_init(sos, batch_shape=(), dtype=None):
    """Zero state of the cascade ``sos`` for signals of shape ``batch_shape`` per time step.

    Args:
      sos: the sections, shape (n_sections, 6).
      batch_shape: shape of one time step's input.
      dtype: float dtype of the state (default: JAX's default float).

    Returns:
      An array of shape ``(n_sections, 2) + batch_shape``: the two delay registers of each
      Direct Form II transposed section.
    """
    n = np.shape(sos)[0]
    return jnp.zeros((n, 2) + tuple(batch_shape), dtype=dtype if dtype is not None else float)


def sos_step(sos, state, x_t):
    """One time step of the biquad cascade ``sos`` (Direct Form II transposed).

    Per section, with a0 = 1:  y = b0 x + s0;  s0' = b1 x - a1 y + s1;  s1' = b2 x - a2 y.
    The output of a section is the input of the next.

    Args:
      sos: (n_sections, 6) array, layout ``b0 b1 b2 a0 a1 a2`` (numpy: folded into the program).
      state: array ``(n_sections, 2) + batch`` from :func:`sos_init` or a previous step.
      x_t: input sample(s), shape ``batch`` (any shape broadcastable to the state's batch).

    Returns:
      ``(y_t, new_state)``: the output (units of ``x_t``) and the state. The coefficients are
      cast to the state's dtype.
    """
    c = jnp.asarray(sos, dtype=state.dtype)
    y = jnp.asarray(x_t, dtype=state.dtype)
    regs = []
    for k in range(c.shape[0]):
        b0, b1, b2, _, a1, a2 = (c[k, j] for j in range(6))
        s0, s1 = state[k, 0], state[k, 1]
        x = y
        y = b0 * x + s0
        regs.append(jnp.stack([b1 * x - a1 * y + s1, b2 * x - a2 * y]))
    return y, jnp.stack(regs)


def _sosfilt(sos, x, axis):
    """Filter ``x`` along ``axis`` with the cascade ``sos`` from zero state (lax.scan in time)."""
    xt = jnp.moveaxis(_float(x), axis, 0)

    def step(state, x_t):
        y_t, state = sos_step(sos, state, x_t)
        return state, y_t

    _, y = jax.lax.scan(step, sos_init(sos, xt.shape[1:], xt.dtype), xt)
    return jnp.moveaxis(y, 0, axis)


def weight(x, fs, name, axis=-1):
    """Frequency-weighted signal ``a_w`` (ISO 2631-1 weighting ``name`` applied to ``x``).

    In float32 the 0.4 Hz high-pass coefficients are rounded (its poles sit near z = 1), the more
    so the higher ``fs``; use float64 where it matters (docs/metrics.md#iso-2631-1-frequency-weightings).

    Args:
      x: signal sampled at ``fs`` (usually acceleration [m/s^2] or [rad/s^2]), time along ``axis``.
      fs: sample rate [Hz], static. The digital filter is :func:`weighting_sos` (bilinear).
        Its |W| is within 0.1% of the analog definition at 0.5-16 Hz for fs = 1000 Hz; the
        bilinear frequency warping grows as fs falls: at 16 Hz 0.6% (Wk) / 2% (We) for
        fs = 200 Hz, 3% / 9% for fs = 100 Hz.
      name: "Wk", "We" or "Wd", static.
      axis: the time axis, static.

    Returns:
      The weighted signal, same shape and dtype as ``x`` (units of x). The filter starts from
      zero state, so the first ~1.5 s (the 0.4 Hz high-pass settling) are a transient.

    Raises:
      ValueError: an unknown weighting, a bad ``fs``, or no samples along ``axis``.
    """
    # fs as a float before the jit: a concrete JAX scalar is not hashable as a static argument
    return _weight(x, _sample_rate(fs), name, axis)


@functools.partial(jax.jit, static_argnames=("fs", "name", "axis"))
def _weight(x, fs, name, axis):
    return _sosfilt(weighting_sos(name, fs), _signal(x, axis), axis)


def rms_weighted(x, fs, name, axis=-1):
    """Frequency-weighted RMS ``a_w = sqrt(mean(weight(x)^2))`` (ISO 2631-1 eq. 1; units of x).

    Args:
      x: signal sampled at ``fs``, time along ``axis``.
      fs: sample rate [Hz], static.
      name: "Wk", "We" or "Wd", static.
      axis: the time axis, static.

    Returns:
      The weighted RMS, ``x``'s shape without ``axis`` (units of x).

    Raises:
      ValueError: an unknown weighting, a bad ``fs``, or no samples along ``axis``.
    """
    return rms(weight(x, fs, name, axis), axis)


def vdv(x, fs, name=None, axis=-1):
    """Vibration dose value ``VDV = (integral a_w(t)^4 dt)^(1/4)`` [m/s^1.75 for x in m/s^2].

    ``a_w`` is ``x`` weighted by ``name`` (ISO 2631-1 eq. 6) or ``x`` itself when ``name`` is
    None; the integral is the rectangle sum ``sum(a_w^4) / fs``.

    Args:
      x: signal sampled at ``fs``, time along ``axis``.
      fs: sample rate [Hz], static.
      name: "Wk", "We" or "Wd", static (None: unweighted).
      axis: the time axis, static.

    Returns:
      The VDV, ``x``'s shape without ``axis`` [units of x times s^0.25].

    Raises:
      ValueError: an unknown weighting, a bad ``fs``, or no samples along ``axis``.
    """
    fs = _sample_rate(fs)
    a = _signal(x, axis) if name is None else weight(_signal(x, axis), fs, name, axis)
    return (jnp.sum(a ** 4, axis=axis) / fs) ** 0.25


# --------------------------------------------------------------------------- spectra
def welch(x, fs=1.0, nperseg=256, axis=-1):
    """One-sided power spectral density by Welch's method (:func:`jax.scipy.signal.welch`, whose defaults
    are ``scipy.signal.welch``'s).

    Segments of ``nperseg`` samples overlapping by ``nperseg // 2``; each segment has its mean
    removed (detrend 'constant') and is multiplied by the periodic Hann window w; its periodogram
    ``P_k = c |X_k|^2 / (fs sum(w^2))`` (X = rfft, c = 2 except c = 1 at DC and, for even
    nperseg, at Nyquist) is averaged over segments (mean). A sine of amplitude A then integrates
    to A^2 / 2 over f. ``nperseg`` is cut to the signal length if longer (as scipy does).

    Args:
      x: signal, time along ``axis``, at least 2 samples.
      fs: sample rate [Hz] (static).
      nperseg: samples per segment, an integer >= 2 (static).
      axis: the time axis (static).

    Returns:
      ``(f, Pxx)``: f [Hz], shape (nperseg//2 + 1,); Pxx [units(x)^2 / Hz], the shape of x with
      the time axis replaced by the frequency axis (at the same position).

    Raises:
      ValueError: a bad ``fs`` or ``nperseg``, or fewer than 2 samples.
    """
    return _welch(x, _sample_rate(fs), nperseg, axis)    # fs a float: hashable as a static argument


@functools.partial(jax.jit, static_argnames=("fs", "nperseg", "axis"))
def _welch(x, fs, nperseg, axis):
    if not (isinstance(nperseg, (int, np.integer)) and not isinstance(nperseg, bool) and nperseg >= 2):
        raise ValueError(f"nperseg = {nperseg!r} must be an integer >= 2 (samples per segment)")
    x = jnp.moveaxis(_signal(x, axis), axis, -1)
    n = x.shape[-1]
    if n < 2:
        raise ValueError(f"the signal has {n} sample along axis {axis}; allowed: at least 2 for a spectrum")
    # jax.scipy.signal.welch has scipy's defaults (hann, half overlap, constant detrend, density, mean);
    # nperseg is cut here, as scipy cuts it, without its warning
    f, pxx = jax.scipy.signal.welch(x, fs, nperseg=min(int(nperseg), n), axis=-1)
    return f.astype(x.dtype), jnp.moveaxis(pxx, -1, axis)


def band_power(f, pxx, f_lo, f_hi, axis=-1):
    """Power in a band, ``integral_{f_lo}^{f_hi} Pxx(f) df`` [units(x)^2], trapezoid rule.

    The trapezoid runs over the bins with f_lo <= f <= f_hi only, with no interpolation at the
    band edges: it covers [first bin inside, last bin inside], up to one bin spacing less than
    the band, so choose the resolution fs/nperseg well below the band width. ``f_lo`` and
    ``f_hi`` may be traced (and broadcast against the result).

    Args:
      f: bin frequencies [Hz], 1-D, increasing.
      pxx: PSD [units^2/Hz] with frequency on ``axis``.
      f_lo: lower band edge [Hz] (may be traced).
      f_hi: upper band edge [Hz], > ``f_lo`` (may be traced).
      axis: the frequency axis of ``pxx``.

    Returns:
      The band power [units^2], pxx's shape without ``axis``.

    Raises:
      ValueError: a concrete band that is empty or reversed.
    """
    _check_band(f_lo, f_hi)
    p = jnp.moveaxis(jnp.asarray(pxx), axis, -1)
    f = jnp.asarray(f)
    f_lo, f_hi = jnp.asarray(f_lo)[..., None], jnp.asarray(f_hi)[..., None]
    inside = (f >= f_lo) & (f <= f_hi)
    pair = inside[..., :-1] & inside[..., 1:]  # trapezoids with both ends inside the band
    return jnp.sum(jnp.where(pair, 0.5 * (p[..., :-1] + p[..., 1:]) * jnp.diff(f), 0.0), axis=-1)


def band_rms(f, pxx, f_lo, f_hi, axis=-1):
    """RMS of the signal content in [f_lo, f_hi]: ``sqrt(band_power)`` (units of the signal).

    Args:
      f: bin frequencies [Hz], 1-D, increasing.
      pxx: PSD [units^2/Hz] with frequency on ``axis``.
      f_lo: lower band edge [Hz] (may be traced).
      f_hi: upper band edge [Hz], > ``f_lo`` (may be traced).
      axis: the frequency axis of ``pxx``.

    Returns:
      The band RMS [units], pxx's shape without ``axis``.

    Raises:
      ValueError: a concrete band that is empty or reversed.
    """
    return jnp.sqrt(band_power(f, pxx, f_lo, f_hi, axis))


# --------------------------------------------------------------------------- suspension helpers
def dynamic_tyre_load_ratio(tyre_deflection, kt, static_load, axis=-1, liftoff: bool = False):
    """RMS dynamic tyre load relative to the static wheel load (dimensionless).

    ``RMS(kt (zu - q)) / F_static``, with ``tyre_deflection = zu - q`` [m] (wheel height minus
    road height, deviations from static equilibrium), ``kt`` the tyre stiffness [N/m] and
    ``static_load`` the static wheel load [N]; kt and static_load are constant in time and
    broadcast against the result (x's shape without ``axis``). A value below 1/3 is the usual
    road-holding criterion: with Gaussian load the tyre then leaves the road (dynamic load
    beyond the static one) about 0.13% of the time (3-sigma one-sided tail).

    ``liftoff=True`` is the one-sided tyre (``VehicleParams.tyre_liftoff``): the load lost in
    flight is the static load, no more, so the dynamic load is ``min(kt (zu - q), F_static)``.

    Args:
      tyre_deflection: ``zu - q`` [m], time along ``axis``.
      kt: tyre stiffness [N/m], broadcast against the result.
      static_load: static wheel load [N], broadcast against the result.
      axis: the time axis.
      liftoff: the one-sided tyre.

    Returns:
      The ratio (dimensionless), the deflection's shape without ``axis``.
    """
    if not liftoff:
        return jnp.abs(jnp.asarray(kt)) * rms(tyre_deflection, axis) / jnp.asarray(static_load)
    zt = jnp.moveaxis(jnp.asarray(tyre_deflection), axis, -1)
    static = jnp.asarray(static_load)[..., None]
    return rms(jnp.minimum(jnp.asarray(kt)[..., None] * zt, static), -1) / static[..., 0]


def tyre_liftoff_fraction(tyre_deflection, kt, static_load, axis=-1):
    """Share of the samples in which the tyre would leave the road (dimensionless, 0 to 1).

    This counts the samples in which the dynamic load ``kt (zu - q)`` exceeds the static wheel
    load, ``mean(kt (zu - q) > F_static)``. With the article's linear two-sided tyre (article eq 9,
    the default) the tyre pulls the wheel down there, where a real tyre lifts off, so results
    that rest on the two-sided tyre are visible: a non-zero value means the car's wheels would
    have left the road. With the one-sided tyre (``VehicleParams(tyre_liftoff=True)``) the wheel
    does leave the road there: it is the share of the time the wheel is in the air. ``kt`` and
    ``static_load`` broadcast against the result (the deflection's shape without ``axis``).

    Args:
      tyre_deflection: ``zu - q`` [m], time along ``axis``.
      kt: tyre stiffness [N/m], broadcast against the result.
      static_load: static wheel load [N], broadcast against the result.
      axis: the time axis.

    Returns:
      The fraction (0 to 1), the deflection's shape without ``axis``.
    """
    zt = jnp.moveaxis(jnp.asarray(tyre_deflection), axis, -1)
    load = jnp.asarray(kt)[..., None] * zt
    return jnp.mean((load > jnp.asarray(static_load)[..., None]).astype(zt.dtype), axis=-1)


def actuator_power(u, deflection_rate):
    """Instantaneous mechanical power of the actuator ``P = U v`` [W].

    ``u`` is the actuator force U [N], positive pushing body and wheel apart (the model's sign);
    ``deflection_rate`` is ``v = d(z_i - zu_i)/dt`` [m/s], positive when the suspension extends.
    The actuator pushes the body up with U and the wheel down with U, so the power it delivers
    to the masses is ``U dz_i - U dzu_i = U v``: P > 0 when it does work on the car (motoring),
    P < 0 when it absorbs energy (acts as a damper; regenerative if the hardware allows).
    Mean of ``max(P, 0)`` is the usual drive-power figure.

    Args:
      u: actuator force U [N], any shape.
      deflection_rate: ``v`` [m/s], broadcast against ``u``.

    Returns:
      The power ``U v`` [W], the broadcast shape.
    """
    return jnp.asarray(u) * jnp.asarray(deflection_rate)


# --------------------------------------------------------------------------- trajectory summary
#: The metric names :func:`summary` returns, in table order, with their units.
SUMMARY_UNITS = {
    "heave_acc_rms": "m/s^2", "heave_acc_peak": "m/s^2",
    "pitch_acc_rms": "rad/s^2", "pitch_acc_peak": "rad/s^2",
    "roll_acc_rms": "rad/s^2", "roll_acc_peak": "rad/s^2",
    "heave_acc_wk_rms": "m/s^2", "pitch_acc_we_rms": "rad/s^2", "roll_acc_we_rms": "rad/s^2",
    "heave_vdv_wk": "m/s^1.75",
    "susp_defl_rms": "m", "susp_defl_peak": "m",
    "tyre_defl_rms": "m", "tyre_defl_peak": "m", "tyre_load_ratio": "-", "tyre_liftoff_fraction": "-",
    "force_rms": "N", "force_peak": "N", "force_rate_rms": "N/s", "power_mean": "W",
}
#: The names of the band-RMS metrics (:func:`jaxsusp.streaming.band_name`): signal, f_lo, f_hi ("." written "p").
BAND_METRIC = re.compile(r"^(heave|pitch|roll)_acc_band_([0-9p]+)_([0-9p]+)_rms$")


def metric_unit(metric: str) -> str | None:
    """The unit of a metric name (a band RMS takes its acceleration's).

    Args:
      metric: a metric name, e.g. ``"heave_acc_rms"`` or ``"pitch_acc_band_0p5_4_rms"``.

    Returns:
      The unit, e.g. ``"m/s^2"`` (``"-"``: dimensionless), or None if the name is no metric.
    """
    if metric in SUMMARY_UNITS:
        return SUMMARY_UNITS[metric]
    m = BAND_METRIC.match(metric)
    return SUMMARY_UNITS[f"{m.group(1)}_acc_rms"] if m else None


#: A suspension deflection beyond this [m] means the rollout left the model's range (the car
#: "diverged"); the element is flagged and must not be averaged in.
DIVERGENCE_DEFLECTION = 1.0


def within_bounds(states, deflection, axis: int = -1):
    """True where a car has not diverged: every state finite and every suspension deflection
    ``|d_i| < DIVERGENCE_DEFLECTION`` [m]; the one criterion of :func:`summary` (per sample of a
    trajectory) and of :func:`jaxsusp.streaming.streaming_summary` (per rollout step).

    ``states`` is a state array or a sequence of state blocks (a :class:`~jaxsusp.model.CarState`),
    ``deflection`` the four deflections; each is reduced over its axis ``axis`` (the state /
    corner axis: -1 for a trajectory's (..., N, 14) and (..., N, 4), 0 for batch-last blocks).

    Args:
      states: a state array or a sequence of state blocks.
      deflection: the four suspension deflections [m].
      axis: the state / corner axis each is reduced over.

    Returns:
      A boolean array, the inputs' shape without ``axis``.
    """
    blocks = states if isinstance(states, (tuple, list)) else (states,)
    ok = jnp.all(jnp.isfinite(blocks[0]), axis=axis)
    for block in blocks[1:]:
        ok = ok & jnp.all(jnp.isfinite(block), axis=axis)
    return ok & jnp.all(jnp.abs(deflection) < DIVERGENCE_DEFLECTION, axis=axis)


def summary(traj, params, *, warmup: float = 0.0, weighted: bool = True) -> dict:
    """The field's standard metrics of a :class:`~jaxsusp.Trajectory`, as a dict of arrays.

    Every value has the trajectory's batch shape. Per-corner quantities are reduced to the worst
    corner (the largest RMS or peak over the four). The first ``warmup`` seconds (static) are
    dropped, so the start from rest and the ISO 2631 filters' settling do not count.

    * ``*_acc_rms`` / ``*_acc_peak``: body heave [m/s^2], pitch and roll [rad/s^2] acceleration;
    * ``heave_acc_wk_rms``, ``pitch_acc_we_rms``, ``roll_acc_we_rms``: ISO 2631-1 weighted RMS
      (Wk vertical, We rotational), filtered over the whole run and measured after the warm-up;
      ``heave_vdv_wk``: Wk-weighted vibration dose value over the measured part;
    * ``susp_defl_*``: suspension deflection z_i - zu_i [m] (compare the peak with the travel
      limit); ``tyre_defl_*``: tyre deflection zu_i - q_i [m];
    * ``tyre_load_ratio``: RMS dynamic tyre load over the static wheel load (road holding: < 1/3);
      ``tyre_liftoff_fraction``: share of the time a tyre is off the road (worst corner). With
      the article's two-sided tyre (the default) the tyre keeps pulling the wheel down where a real
      one would lift off, so anything above 0 marks a result that rests on that; with
      ``VehicleParams(tyre_liftoff=True)`` it is the share of the time a wheel is in the air;
    * ``force_rms`` / ``force_peak``: actuator force [N], RMS over all four, peak over all four;
      ``force_rate_rms``: RMS over all four of the force's rate of change [N/s], from the
      step-to-step differences of the (zero-order held) force: what the actuator's bandwidth and
      slew rate must deliver (a force that flips sign every few steps shows here, not in its RMS);
      ``power_mean``: mean of the summed positive actuator power [W] (drive power);
    * ``diverged`` (1.0 where any state became non-finite or a suspension deflection exceeded
      :data:`DIVERGENCE_DEFLECTION` at any sample, warm-up included; every other value of such an
      element is NaN, so it cannot be averaged in) and ``diverged_step`` (the first such sample,
      -1 if none): the same flags as the streaming metrics (:func:`jaxsusp.simulate_metrics`).

    Args:
      traj: a :class:`~jaxsusp.Trajectory` (any batch shape).
      params: the car's :class:`~jaxsusp.VehicleParams` (for the tyre's stiffness and static load).
      warmup: seconds dropped at the start [s], static.
      weighted: compute the ISO 2631-1 weighted metrics (False: leave them out).

    Returns:
      A dict of arrays, keys :data:`SUMMARY_UNITS` (the weighted ones only with ``weighted``) plus
      ``diverged`` and ``diverged_step``, each of the trajectory's batch shape.

    Raises:
      TypeError: ``traj`` not a trajectory, ``params`` not a ``VehicleParams``, or ``weighted``
        not a bool.
      ValueError: a warm-up that is traced, negative, not finite, or not shorter than the run.
    """
    if not (hasattr(traj, "t") and hasattr(traj, "dt")):       # swapped arguments: a VehicleParams has neither
        raise TypeError(f"traj = {type(traj).__name__} must be a jaxsusp.Trajectory (what js.simulate returns); "
                        f"the call is summary(traj, params)")
    if not isinstance(params, VehicleParams):
        raise TypeError(f"params = {type(params).__name__} must be the jaxsusp.VehicleParams the trajectory was "
                        f"simulated with; the call is summary(traj, params)")
    if not isinstance(weighted, (bool, np.bool_)):
        raise TypeError(f"weighted = {weighted!r} must be a bool; allowed: True or False")
    fs = 1.0 / traj.dt
    n = traj.t.shape[-1]
    problem = warmup_problem(warmup, traj.dt, n - 1)
    if problem:
        raise ValueError(f"warmup = {problem}")
    k0 = warmup_steps(warmup, traj.dt)
    acc = jnp.moveaxis(traj.body_accel, -1, 0)          # (3, ..., N)
    meas = acc[..., k0:]
    corner_t = lambda a: jnp.moveaxis(a, -1, 0)[..., k0:]  # noqa: E731  (4, ..., N - k0)
    d, zt, u, v = (corner_t(traj.suspension_deflection), corner_t(traj.tyre_deflection),
                   corner_t(traj.u), corner_t(traj.suspension_velocity))
    out = {}
    for i, name in enumerate(("heave", "pitch", "roll")):
        out[f"{name}_acc_rms"] = rms(meas[i])
        out[f"{name}_acc_peak"] = peak(meas[i])
    if weighted:
        wk = weight(acc[0], fs, "Wk")[..., k0:]
        out["heave_acc_wk_rms"] = rms(wk)
        out["pitch_acc_we_rms"] = rms(weight(acc[1], fs, "We")[..., k0:])
        out["roll_acc_we_rms"] = rms(weight(acc[2], fs, "We")[..., k0:])
        out["heave_vdv_wk"] = (jnp.sum(wk ** 4, axis=-1) / fs) ** 0.25
    out["susp_defl_rms"] = jnp.max(rms(d), axis=0)
    out["susp_defl_peak"] = jnp.max(peak(d), axis=0)
    out["tyre_defl_rms"] = jnp.max(rms(zt), axis=0)
    out["tyre_defl_peak"] = jnp.max(peak(zt), axis=0)
    static = params.static_wheel_load()                    # (4,) or (4, batch)
    static = static.reshape(static.shape + (1,) * (rms(zt).ndim - static.ndim))
    out["tyre_load_ratio"] = jnp.max(dynamic_tyre_load_ratio(zt, params.kt, static,
                                                             liftoff=params.tyre_liftoff), axis=0)
    out["tyre_liftoff_fraction"] = jnp.max(tyre_liftoff_fraction(zt, params.kt, static), axis=0)
    out["force_rms"] = jnp.sqrt(jnp.mean(u ** 2, axis=(0, -1)))
    out["force_peak"] = jnp.max(jnp.abs(u), axis=(0, -1))
    du = jnp.diff(jnp.moveaxis(traj.u, -1, 0), axis=-1)[..., max(k0, 1) - 1:]   # ends at samples >= max(k0, 1)
    out["force_rate_rms"] = jnp.sqrt(jnp.mean(du ** 2, axis=(0, -1))) * fs
    out["power_mean"] = jnp.mean(jnp.sum(jnp.maximum(actuator_power(u, v), 0.0), axis=0), axis=-1)
    # divergence over the whole run, as the streaming metrics judge it: a state not finite or a
    # deflection beyond DIVERGENCE_DEFLECTION at any sample; such an element's statistics are NaN
    ok = within_bounds(traj.x, traj.suspension_deflection, axis=-1)      # (..., N)
    bad = ~jnp.all(ok, axis=-1)
    out = {k: jnp.where(bad, jnp.nan, val) for k, val in out.items()}
    out["diverged"] = bad.astype(meas.dtype)
    out["diverged_step"] = jnp.where(bad, jnp.argmin(ok, axis=-1), -1).astype(jnp.int32)
    return out
