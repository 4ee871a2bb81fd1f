"""Tests of jaxsusp.metrics: ISO 2631-1 weightings, Welch PSD, band power and plain statistics."""

import warnings

import jax

jax.config.update("jax_enable_x64", True)  # float64 references; float32 is tested explicitly

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxsusp import metrics as M
from errors import raises_naming

FREQS = np.array([0.5, 1.0, 4.0, 8.0, 16.0])


# ---------------------------------------------------------------- independent ISO 2631-1 formulas
def iso_weighting(name, f, step=True):
    """ISO 2631-1 Annex A transfer functions, written again from the standard (numpy complex)."""
    f1, f2, q12 = 0.4, 100.0, 1 / np.sqrt(2)
    f3, f4, q4 = {"Wk": (12.5, 12.5, 0.63), "We": (1.0, 1.0, 0.63), "Wd": (2.0, 2.0, 0.63)}[name]
    s = 1j * 2 * np.pi * np.asarray(f, dtype=float)
    w1, w2, w3, w4 = (2 * np.pi * v for v in (f1, f2, f3, f4))
    hh = s**2 / (s**2 + w1 * s / q12 + w1**2)
    hl = w2**2 / (s**2 + w2 * s / q12 + w2**2)
    ht = (1 + s / w3) / (1 + s / (q4 * w4) + s**2 / w4**2)
    h = hh * hl * ht
    if name == "Wk" and step:
        w5, q5, w6, q6 = 2 * np.pi * 2.37, 0.91, 2 * np.pi * 3.35, 0.91
        h = h * (s**2 + w5 * s / q5 + w5**2) / (s**2 + w6 * s / q6 + w6**2)
    return h


@pytest.mark.parametrize("name", ["Wk", "We", "Wd"])
def test_weighting_response_matches_defining_formulas(name):
    got = np.asarray(M.weighting_response(name, FREQS))
    np.testing.assert_allclose(got, iso_weighting(name, FREQS), rtol=1e-10)
    assert np.asarray(M.weighting_response(name.lower(), FREQS)).shape == FREQS.shape


def test_upward_step_gain_convention():
    # Hs -> 1 at high and (f5/f6)^2 at low frequency: dividing Wk by its other three sections
    # must show both asymptotes (a common bug puts an extra gain (f6/f5)^2 on Hs).
    f = np.array([1e-3, 1e4])
    hs = np.asarray(M.weighting_response("Wk", f)) / iso_weighting("Wk", f, step=False)
    np.testing.assert_allclose(np.abs(hs), [(2.37 / 3.35) ** 2, 1.0], rtol=1e-4)


@pytest.mark.parametrize("name", ["Wk", "We", "Wd"])
def test_digital_sos_matches_analog(name):
    fs = 1000.0
    sos = M.weighting_sos(name, fs)
    assert isinstance(sos, np.ndarray) and sos.shape == (4 if name == "Wk" else 3, 6)
    np.testing.assert_array_equal(sos[:, 3], 1.0)
    _, hd = scipy.signal.sosfreqz(sos, worN=FREQS, fs=fs)
    ha = iso_weighting(name, FREQS)
    # measured: max |.|-error 2.2e-4 (Wk), 8.0e-4 (We, Wd), from bilinear frequency warping
    np.testing.assert_allclose(np.abs(hd), np.abs(ha), rtol=1e-2)
    np.testing.assert_allclose(np.abs(hd), np.abs(ha), rtol=2e-3)
    # prewarping: the band-limit sections are exact at their own corner frequency
    for row, fc in ((sos[0], 0.4), (sos[1], 100.0)):
        _, h1 = scipy.signal.sosfreqz(row[None], worN=[fc], fs=fs)
        np.testing.assert_allclose(np.abs(h1), 1 / np.sqrt(2), rtol=1e-9)


def test_digital_sos_low_sample_rate_is_finite():
    # fs/2 = 50 Hz < f2 = 100 Hz: the band limit is prewarped at fs/4, the filter stays stable
    for name in ("Wk", "We"):
        sos = M.weighting_sos(name, 100.0)
        assert np.all(np.isfinite(sos))
        for row in sos:
            assert np.all(np.abs(np.roots(row[3:])) < 1)
        _, hd = scipy.signal.sosfreqz(sos, worN=[1.0, 4.0], fs=100.0)
        np.testing.assert_allclose(np.abs(hd), np.abs(iso_weighting(name, [1.0, 4.0])), rtol=1e-2)


# ISO 2631-1:1997 Table 3 (weighting factors x 1000 at the nominal one-third-octave frequencies).
# These equal |W| of the formulas at the nominal frequency to within rounding (checked before
# asserting: Wk 418/482/531/967/1036/768 vs computed 0.4182/0.4825/0.5314/0.9672/1.0364/0.7687,
# Wd 853/1011/890/512/253/125 vs 0.8528/1.0110/0.8902/0.5119/0.2531/0.1254); only entries known
# for sure are listed. We is the Wd shape one octave down, hence its 4-16 Hz entries.
ISO_TABLE = {
    "Wk": {0.5: 0.418, 1.0: 0.482, 2.0: 0.531, 4.0: 0.967, 8.0: 1.036, 16.0: 0.768},
    "Wd": {0.5: 0.853, 1.0: 1.011, 2.0: 0.890, 4.0: 0.512, 8.0: 0.253, 16.0: 0.125},
    "We": {4.0: 0.253, 8.0: 0.125, 16.0: 0.0625},
}


@pytest.mark.parametrize("name", sorted(ISO_TABLE))
def test_weighting_against_iso_table(name):
    f = np.array(list(ISO_TABLE[name]))
    table = np.array(list(ISO_TABLE[name].values()))
    got = np.abs(np.asarray(M.weighting_response(name, f)))
    np.testing.assert_allclose(got, table, atol=1e-3, rtol=2e-3)  # 3-digit table, +-1 unit


def test_weight_sine_rms_ratio():
    fs, t_settle, t_meas = 1000.0, 5.0, 20.0  # 20 s = whole periods of every test frequency
    t = np.arange(int((t_settle + t_meas) * fs)) / fs
    x = np.sin(2 * np.pi * FREQS[:, None] * t)  # batch (5, time)
    keep = t >= t_settle
    for name in ("Wk", "We"):
        y = np.asarray(M.weight(x, fs, name))
        ratio = np.sqrt(np.mean(y[:, keep] ** 2, axis=-1) / 0.5)
        np.testing.assert_allclose(ratio, np.abs(iso_weighting(name, FREQS)), rtol=1e-2)
        np.testing.assert_allclose(ratio, np.abs(iso_weighting(name, FREQS)), rtol=2e-3)
        # and rms_weighted is rms of weight
        np.testing.assert_allclose(
            np.asarray(M.rms_weighted(x[:, keep], fs, name)),
            np.asarray(M.rms(M.weight(x[:, keep], fs, name))))


def test_weight_equals_scipy_sosfilt_and_axis():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 2000, 2))
    sos = M.weighting_sos("Wk", 500.0)
    ref = scipy.signal.sosfilt(sos, x, axis=1)
    np.testing.assert_allclose(np.asarray(M.weight(x, 500.0, "Wk", axis=1)), ref, rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(M.weight(np.moveaxis(x, 1, -1), 500.0, "Wk")),
                               np.moveaxis(ref, 1, -1), rtol=1e-9, atol=1e-12)


def test_streaming_sos_step_inside_user_scan():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(1500, 4)))  # time first, a batch of 4 corners
    sos = M.weighting_sos("We", 1000.0)

    def body(carry, x_t):
        state, acc = carry
        y_t, state = M.sos_step(sos, state, x_t)
        return (state, acc + y_t**2), y_t

    state0 = M.sos_init(sos, (4,), x.dtype)
    assert state0.shape == (3, 2, 4)
    (_, acc), y = jax.jit(lambda x: jax.lax.scan(body, (state0, jnp.zeros(4)), x))(x)
    ref = M.weight(x, 1000.0, "We", axis=0)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(acc), np.sum(np.asarray(ref) ** 2, axis=0), rtol=1e-12)


def test_weight_float32_runs_and_is_close():
    fs = 1000.0
    t = np.arange(int(15 * fs)) / fs
    x = np.sin(2 * np.pi * np.array([0.5, 4.0])[:, None] * t)
    for name in ("Wk", "We"):
        y32 = M.weight(jnp.asarray(x, jnp.float32), fs, name)
        assert y32.dtype == jnp.float32
        r32 = np.asarray(M.rms(y32[:, 5000:]))
        r64 = np.asarray(M.rms(M.weight(x, fs, name)[:, 5000:]))
        # float32 rounds the 0.4 Hz high-pass coefficients (poles near z = 1): measured 5e-4
        np.testing.assert_allclose(r32, r64, rtol=2e-3)


# ---------------------------------------------------------------- Welch
@pytest.mark.parametrize("nperseg", [64, 256, 255, 1000])
def test_welch_equals_scipy(nperseg):
    rng = np.random.default_rng(nperseg)
    x = rng.normal(size=3000) + 0.3
    f, p = M.welch(x, 200.0, nperseg=nperseg)
    fr, pr = scipy.signal.welch(x, 200.0, nperseg=nperseg)
    np.testing.assert_allclose(np.asarray(f), fr, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(p), pr, rtol=1e-6)


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_welch_batched_axis(axis):
    rng = np.random.default_rng(3)
    shape = [2, 3, 4]
    shape[axis] = 1024
    x = rng.normal(size=shape)
    f, p = M.welch(x, 100.0, nperseg=128, axis=axis)
    fr, pr = scipy.signal.welch(x, 100.0, nperseg=128, axis=axis)
    assert p.shape == pr.shape
    np.testing.assert_allclose(np.asarray(p), pr, rtol=1e-6)


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(n=st.integers(16, 700), nperseg=st.integers(4, 300), seed=st.integers(0, 2**16))
def test_welch_equals_scipy_property(n, nperseg, seed):
    x = np.random.default_rng(seed).normal(size=n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns when nperseg > n (and cuts it, as we do)
        fr, pr = scipy.signal.welch(x, 10.0, nperseg=nperseg)
    f, p = M.welch(x, 10.0, nperseg=nperseg)
    np.testing.assert_allclose(np.asarray(f), fr, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(p), pr, rtol=1e-6, atol=1e-300)


def test_band_power_of_sine_is_mean_square():
    fs, A = 200.0, 0.7
    t = np.arange(int(120 * fs)) / fs
    x = A * np.sin(2 * np.pi * 7.3 * t) + 0.2 * np.sin(2 * np.pi * 15.0 * t)
    f, p = M.welch(x, fs, nperseg=1024)
    np.testing.assert_allclose(float(M.band_power(f, p, 5.0, 10.0)), A**2 / 2, rtol=2e-2)
    np.testing.assert_allclose(float(M.band_rms(f, p, 10.0, 20.0)), 0.2 / np.sqrt(2), rtol=2e-2)
    # whole band: Parseval, mean square of the signal
    np.testing.assert_allclose(float(M.band_power(f, p, 0.0, fs / 2)), np.mean(x**2), rtol=2e-2)
    # traced band edges, broadcast: jit over several bands at once
    bp = jax.jit(M.band_power)(f, p, jnp.array([0.0, 5.0, 10.0]), jnp.array([5.0, 10.0, 20.0]))
    np.testing.assert_allclose(np.asarray(bp), [0.0, A**2 / 2, 0.02], rtol=2e-2, atol=1e-4)


# ---------------------------------------------------------------- plain statistics
def test_rms_peak_vdv_of_known_signals():
    fs, A, T = 400.0, 1.7, 10.0
    t = np.arange(int(T * fs)) / fs
    x = A * np.cos(2 * np.pi * 2.0 * t)  # 20 whole periods; samples hit the peaks
    np.testing.assert_allclose(float(M.rms(x)), A / np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(float(M.peak(-x)), A, rtol=1e-12)
    np.testing.assert_allclose(float(M.mean_abs(x)), 2 * A / np.pi, rtol=1e-4)
    np.testing.assert_allclose(float(M.crest_factor(x)), np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(float(M.vdv(x, fs)), A * (3 * T / 8) ** 0.25, rtol=1e-12)
    sq = np.sign(np.sin(2 * np.pi * 2.0 * (t + 0.5 / fs)))
    np.testing.assert_allclose(float(M.crest_factor(sq)), 1.0, rtol=1e-12)
    # weighted VDV of a 4 Hz sine: |Wk(4)| times the unweighted one, after the transient
    x4 = A * np.sin(2 * np.pi * 4.0 * t)
    full = M.weight(x4, fs, "Wk")
    np.testing.assert_allclose(float(M.vdv(x4, fs, "Wk")), float(M.vdv(full, fs)), rtol=1e-12)
    steady = float(M.vdv(np.asarray(full)[2000:], fs))
    np.testing.assert_allclose(steady, abs(iso_weighting("Wk", 4.0)) * A * (3 * 5.0 / 8) ** 0.25,
                               rtol=5e-3)


def test_axis_handling_of_statistics():
    x = np.random.default_rng(4).normal(size=(3, 50, 2))
    for fn, ref in ((M.rms, lambda a: np.sqrt(np.mean(a**2, axis=1))),
                    (M.peak, lambda a: np.max(np.abs(a), axis=1)),
                    (M.mean_abs, lambda a: np.mean(np.abs(a), axis=1))):
        np.testing.assert_allclose(np.asarray(fn(x, axis=1)), ref(x), rtol=1e-12)


def test_suspension_helpers():
    t = np.arange(1000) / 100.0
    defl = 2e-3 * np.sin(2 * np.pi * 1.0 * t)[None, :] * np.array([[1.0], [2.0]])
    kt, load = 250000.0, np.array([3000.0, 3500.0])
    ratio = M.dynamic_tyre_load_ratio(defl, kt, load)
    np.testing.assert_allclose(np.asarray(ratio), kt * 2e-3 * np.array([1, 2]) / np.sqrt(2) / load,
                               rtol=1e-12)
    # lift-off: kt A = 2 F_static on corner 2, so the load exceeds the static one while sin > 1/2,
    # a third of each period; corner 1 peaks at 0.83 F_static and never lifts off
    lift = M.tyre_liftoff_fraction(defl, kt, np.array([3000.0, kt * 2e-3]))
    np.testing.assert_allclose(np.asarray(lift), [0.0, 1.0 / 3.0], atol=0.01)   # one sample per edge
    # sign: force pushing apart (U > 0) while the suspension extends (v > 0) delivers work
    assert float(M.actuator_power(100.0, 0.1)) == pytest.approx(10.0)
    assert float(M.actuator_power(100.0, -0.1)) == pytest.approx(-10.0)


# ---------------------------------------------------------------- transformations and dtypes
def test_jit_and_vmap_match_eager():
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(4, 3000)))
    fs = 500.0
    batched = M.rms_weighted(x, fs, "Wk")
    looped = np.array([float(M.rms_weighted(xi, fs, "Wk")) for xi in x])
    vm = jax.vmap(lambda xi: M.rms_weighted(xi, fs, "Wk"))(x)
    jt = jax.jit(M.rms_weighted, static_argnames=("fs", "name", "axis"))(x, fs, "Wk")
    np.testing.assert_allclose(np.asarray(batched), looped, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vm), looped, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(jt), looped, rtol=1e-12)

    v = jax.jit(jax.vmap(lambda xi: M.vdv(xi, fs, "We")))(x)
    np.testing.assert_allclose(np.asarray(v), [float(M.vdv(xi, fs, "We")) for xi in x],
                               rtol=1e-10)  # fused jit reductions reorder sums: ~1e-12

    f, p = M.welch(x, fs, nperseg=256)
    _, pv = jax.vmap(lambda xi: M.welch(xi, fs, nperseg=256))(x)
    np.testing.assert_allclose(np.asarray(pv), np.asarray(p), rtol=1e-12)
    stats = jax.jit(jax.vmap(lambda xi: jnp.stack([M.rms(xi), M.peak(xi), M.crest_factor(xi)])))
    np.testing.assert_allclose(np.asarray(stats(x))[:, 0], np.asarray(M.rms(x)), rtol=1e-12)


def test_gradient_through_weighted_rms_is_finite():
    x = jnp.asarray(np.random.default_rng(6).normal(size=800))
    g = jax.grad(lambda s: M.rms_weighted(s * x, 200.0, "Wk"))(2.0)
    np.testing.assert_allclose(float(g), float(M.rms_weighted(x, 200.0, "Wk")), rtol=1e-10)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_float32_and_float64_run(dtype):
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(2, 2048)), dtype)
    f, p = M.welch(x, 100.0, nperseg=256)
    assert p.dtype == dtype and f.dtype == dtype
    assert M.weight(x, 100.0, "We").dtype == dtype
    out = [M.rms(x), M.peak(x), M.vdv(x, 100.0, "Wk"), M.band_power(f, p, 1.0, 5.0)]
    assert all(o.dtype == dtype and bool(jnp.all(jnp.isfinite(o))) for o in out)
    _, pr = scipy.signal.welch(np.asarray(x, np.float64), 100.0, nperseg=256)
    np.testing.assert_allclose(np.asarray(p, np.float64), pr,
                               rtol=1e-6 if dtype == jnp.float64 else 1e-3)


@pytest.mark.parametrize("call, names", [
    (lambda: M.rms_weighted(jnp.ones(10), -1000.0, "Wk"), ("fs", "-1000.0")),
    (lambda: M.weighting_sos("We", 0.0), ("fs", "0.0")),
    (lambda: M.vdv(jnp.ones(10), float("nan")), ("fs", "nan")),
    (lambda: M.butterworth_sos("lowpass", 600.0, 1000.0), ("f = 600.0", "500 Hz")),     # the bound fs/2
    (lambda: M.welch(jnp.zeros(100), 1000.0, nperseg=0), ("nperseg", "0")),
    (lambda: M.welch(jnp.zeros(0), 1000.0), ("axis -1", "(0,)")),
    (lambda: M.rms(jnp.zeros((3, 0))), ("axis -1", "(3, 0)")),
    (lambda: M.peak(jnp.zeros(0)), ("axis -1", "(0,)")),
    (lambda: M.crest_factor(jnp.zeros(0)), ("axis -1", "(0,)")),
    (lambda: M.vdv(jnp.zeros(0), 1000.0), ("axis -1", "(0,)")),        # was a silent 0.0
    (lambda: M.mean_abs(jnp.zeros(4), axis=1), ("axis", "1", "(4,)")),
])
def test_metric_functions_refuse_bad_sample_rates_and_empty_signals(call, names):
    with raises_naming(ValueError, *names):
        call()


def test_within_bounds_is_finite_state_and_deflection_below_the_limit():
    """The one divergence criterion of summary and the streaming metrics: every state finite and
    every |suspension deflection| < DIVERGENCE_DEFLECTION, reduced over the given axis."""
    x = np.zeros((5, 14))
    x[1, 9] = np.inf                     # a rate, not a position
    x[2, 0] = np.nan
    d = np.zeros((5, 4))
    d[3, 2] = -M.DIVERGENCE_DEFLECTION   # at the limit is out (strictly below is in)
    d[4, 1] = np.nextafter(M.DIVERGENCE_DEFLECTION, 0.0)
    expected = [True, False, False, False, True]
    assert np.asarray(M.within_bounds(x, d, axis=-1)).tolist() == expected
    # state blocks along axis 0 (the batch-last layout of the rollout) judge the same
    blocks = (x.T[0:3], x.T[3:7], x.T[7:10], x.T[10:14])
    assert np.asarray(M.within_bounds(blocks, d.T, axis=0)).tolist() == expected
