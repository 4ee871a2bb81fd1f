"""Tests of jaxsusp.road: ISO 8608 spectrum, exact OU statistics, wheel geometry, events, API."""

import jax

# The lead's tests/conftest.py enables x64 for the whole suite; doing it here too keeps this module
# runnable on its own (it is a no-op when already enabled).
jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings, strategies as st  # noqa: E402
from scipy.signal import welch  # noqa: E402

import jaxsusp as js  # noqa: E402
from jaxsusp import road  # noqa: E402
from errors import raises_naming  # noqa: E402

GD_C = 256e-6
N0 = 0.1
F0 = 0.01
ALPHA = 2 * np.pi * F0
SIGMA = 2 * np.pi * N0 * np.sqrt(GD_C / 2)  # the derivation in road.ou_parameters
L = 3.1


def sampled_ou_psd(n, ds, alpha=ALPHA, sigma=SIGMA):
    """One-sided spatial PSD [m^3] of the OU process sampled every ds: the AR(1) spectrum.

    This is the continuous spectrum 2 sigma^2 / ((2 pi n)^2 + alpha^2) plus its aliases, which is
    what the spectrum of exact samples must be.
    """
    a = np.exp(-alpha * ds)
    var = sigma ** 2 / (2 * alpha)
    return 2 * ds * var * (1 - a * a) / np.abs(1 - a * np.exp(-2j * np.pi * n * ds)) ** 2


def whole_steps(duration, dt):
    """``duration`` [s] rounded to a whole number of steps of ``dt`` (iso8608 takes no other)."""
    return round(duration / dt) * dt


# --------------------------------------------------------------------------------------------
# Spectrum and statistics
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [10.0, 30.0])
@pytest.mark.parametrize("dt", [1e-3, 4e-3])
def test_spatial_psd_matches_iso8608(speed, dt):
    distance, skip, segment = 2000.0, 50.0, 200.0  # metres
    keys = jax.random.split(jax.random.key(1), 4)
    gen = jax.jit(jax.vmap(lambda k: road.iso8608(k, "C", speed, whole_steps(distance / speed, dt), dt)))
    q = np.asarray(gen(keys))
    ds = speed * dt
    # Front wheels only (the rear ones are interpolated copies); drop the flat start's transient.
    x = q[:, int(round(skip / ds)):, :2].transpose(0, 2, 1).reshape(8, -1)
    f, p_time = welch(x, fs=1 / dt, nperseg=int(round(segment / ds)), axis=-1)
    n, p_space = f / speed, speed * p_time.mean(axis=0)  # n = f / v, PSD_n = v PSD_f
    band = (n >= 0.05) & (n <= 2.0)
    iso = GD_C * (n[band] / N0) ** -2
    ratio_iso = np.mean(p_space[band] / iso)
    assert abs(ratio_iso - 1) < 0.10, ratio_iso
    # Sharper: against the exact spectrum of the sampled process (aliases included: at 30 m/s and
    # dt = 4 ms the ISO ratio is 1.07 from aliasing alone), in three sub-bands. Statistical
    # standard error of a sub-band mean: about 2.5% in the lowest band (30 bins), under 1% above.
    exact = p_space[band] / sampled_ou_psd(n[band], ds)
    for lo, hi, tol in ((0.05, 0.2, 0.08), (0.2, 0.5, 0.05), (0.5, 2.0, 0.03)):
        sub = (n[band] >= lo) & (n[band] <= hi)
        assert abs(np.mean(exact[sub]) - 1) < tol, (lo, hi, np.mean(exact[sub]))


@pytest.mark.parametrize("dt", [4e-3, 0.4])
def test_stationary_variance_and_correlation_exact_for_any_dt(dt):
    # At dt = 0.4 s and 25 m/s the grid step is 10 m, alpha*ds = 0.63: an Euler discretisation
    # would give a variance 46% too high and lag-1 correlation 0.37 instead of 0.53.
    speed, distance, skip = 25.0, 5000.0, 100.0
    keys = jax.random.split(jax.random.key(7), 8)
    q = jax.vmap(lambda k: road.iso8608(k, "C", speed, whole_steps(distance / speed, dt), dt, "independent"))(keys)
    ds = speed * dt
    x = np.asarray(q)[:, int(round(skip / ds)):, :].transpose(0, 2, 1).reshape(32, -1)
    var = SIGMA ** 2 / (2 * ALPHA)
    # 160 km of road, correlation length 1/alpha = 16 m: relative std of the variance ~1.6%.
    assert np.mean(x ** 2) == pytest.approx(var, rel=0.06)
    lag = int(round(10.0 / ds))
    rho = np.mean(x[:, lag:] * x[:, :-lag]) / np.mean(x ** 2)
    assert rho == pytest.approx(np.exp(-ALPHA * 10.0), abs=0.03)


def test_track_starts_flat_and_variance_builds_up():
    keys = jax.random.split(jax.random.key(3), 64)
    q = np.asarray(jax.vmap(lambda k: road.iso8608(k, "C", 20.0, 2.0, 1e-2, "independent"))(keys))
    assert np.all(q[:, 0, :] == 0)
    # Variance at distance s from the start: sigma^2 (1 - exp(-2 alpha s)) / (2 alpha).
    s = 20.0 * 0.3
    expect = SIGMA ** 2 * (1 - np.exp(-2 * ALPHA * s)) / (2 * ALPHA)
    assert np.mean(q[:, 30, :] ** 2) == pytest.approx(expect, rel=0.25)


def test_roughness_scales_with_sqrt_gd_and_classes_are_consistent():
    key = jax.random.key(5)
    base = road.iso8608(key, GD_C, 20.0, 1.0, 1e-3)
    np.testing.assert_allclose(road.iso8608(key, 4 * GD_C, 20.0, 1.0, 1e-3), 2 * base, rtol=1e-12,
                               atol=1e-15)
    np.testing.assert_array_equal(road.iso8608(key, "c", 20.0, 1.0, 1e-3), base)
    np.testing.assert_allclose(road.iso8608(key, "D", 20.0, 1.0, 1e-3), 2 * base, rtol=1e-12,
                               atol=1e-15)


# --------------------------------------------------------------------------------------------
# Wheel geometry
# --------------------------------------------------------------------------------------------


def _delayed_front(t, front, delay):
    """Front signal delayed by `delay` seconds, linear interpolation, 0 before the start."""
    return np.interp(t - delay, t, front, left=0.0)


def test_rear_equals_front_delayed_integer_samples():
    speed, dt = 10.0, 1e-3  # L / (v dt) = 310 samples exactly
    q = np.asarray(road.iso8608(jax.random.key(0), "C", speed, 1.0, dt))
    shift = 310
    np.testing.assert_array_equal(q[shift:, 2:], q[:-shift, :2])
    assert np.all(q[:shift, 2:] == 0)
    assert np.std(q[shift:, 2]) > 1e-3


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-13), (jnp.float32, 2e-6)])
def test_rear_equals_front_delayed_fractional_samples(dtype, tol):
    speed, dt = 13.7, 1e-3  # L / (v dt) = 226.28 samples
    q = np.asarray(road.iso8608(jax.random.key(2), "C", speed, 1.0, dt, dtype=dtype))
    assert q.dtype == np.dtype(dtype)
    t = np.arange(q.shape[0]) * dt
    for front, rear in ((0, 2), (1, 3)):
        expect = _delayed_front(t, q[:, front].astype(np.float64), L / speed)
        np.testing.assert_allclose(q[:, rear], expect, rtol=0, atol=tol * np.max(np.abs(q)))
    # Not merely a whole-sample shift: the nearest whole shifts are visibly different.
    assert np.max(np.abs(q[227:, 2] - q[1:-226, 0])) > 1e-5


@settings(max_examples=25, deadline=None)
@given(speed=st.floats(1.0, 60.0), wheelbase=st.floats(0.0, 5.0))
def test_rear_delay_property(speed, wheelbase):
    q = np.asarray(_jit_road(jax.random.key(4), speed, wheelbase))
    t = np.arange(q.shape[0]) * 2e-3
    expect = _delayed_front(t, q[:, 0], wheelbase / speed)
    np.testing.assert_allclose(q[:, 2], expect, rtol=0, atol=1e-13)


_jit_road = jax.jit(lambda k, v, wb: road.iso8608(k, "C", v, 1.0, 2e-3, wheelbase=wb))


def test_wheel_positions():
    s = np.asarray(road.wheel_positions(20.0, jnp.array([0.0, 0.5]), 3.0))
    np.testing.assert_allclose(s, [[0, 0, -3, -3], [10, 10, 7, 7]])


def test_time_grid_includes_both_ends():
    t = np.asarray(road.time_grid(1.0, 1e-3))
    assert t.shape == (1001,) and t[0] == 0 and t[-1] == pytest.approx(1.0)
    q = road.iso8608(jax.random.key(0), "C", 20.0, 1.0, 1e-3)
    assert q.shape == (1001, 4)


# --------------------------------------------------------------------------------------------
# Keys, layouts, dtypes, transformations
# --------------------------------------------------------------------------------------------


def test_same_key_same_road_different_key_different_road():
    a = road.iso8608(jax.random.key(11), "C", 20.0, 1.0, 1e-3)
    b = road.iso8608(jax.random.key(11), "C", 20.0, 1.0, 1e-3)
    c = road.iso8608(jax.random.key(12), "C", 20.0, 1.0, 1e-3)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(np.asarray(a) - np.asarray(c))) > 1e-3
    # Legacy uint32 keys work too.
    old = road.iso8608(jax.random.PRNGKey(11), "C", 20.0, 1.0, 1e-3)
    np.testing.assert_array_equal(old, road.iso8608(jax.random.PRNGKey(11), "C", 20.0, 1.0, 1e-3))


def test_independent_tracks_are_uncorrelated():
    # 20 km per track, correlation length 16 m: the sample correlation of two independent tracks
    # has a standard deviation of about sqrt(1 / (alpha * 20 km)) ~ 0.03.
    q = np.asarray(road.iso8608(jax.random.key(9), "C", 30.0, whole_steps(20000 / 30.0, 0.02), 0.02, "independent"))
    c = np.corrcoef(q[100:].T)
    off = c[~np.eye(4, dtype=bool)]
    assert np.max(np.abs(off)) < 0.15, c
    assert np.all(q[0] == 0)
    # Delayed layout: left and right independent; at equal times, front and rear are L apart on
    # the same track, so their correlation is the OU autocorrelation exp(-alpha L) = 0.82.
    d = np.asarray(road.iso8608(jax.random.key(9), "C", 30.0, whole_steps(20000 / 30.0, 0.02), 0.02))
    cd = np.corrcoef(d[100:].T)
    assert abs(cd[0, 1]) < 0.15 and abs(cd[0, 3]) < 0.15
    assert cd[0, 2] == pytest.approx(np.exp(-ALPHA * L), abs=0.05)
    assert cd[1, 3] == pytest.approx(np.exp(-ALPHA * L), abs=0.05)


def test_jit_equals_eager():
    key = jax.random.key(0)
    jitted = jax.jit(road.iso8608, static_argnames=("road_class", "duration", "dt", "layout"))
    for layout in road.LAYOUTS:
        np.testing.assert_allclose(jitted(key, "C", 17.0, 1.0, 1e-3, layout),
                                   road.iso8608(key, "C", 17.0, 1.0, 1e-3, layout), rtol=1e-12,
                                   atol=1e-15)


def test_vmap_over_speeds_keys_and_roughness():
    keys = jax.random.split(jax.random.key(0), 3)
    speeds = jnp.array([5.0, 13.7, 31.0])
    gds = jnp.array([16e-6, 256e-6, 4096e-6])
    batched = jax.jit(jax.vmap(lambda k, v, g: road.iso8608(k, g, v, 1.0, 1e-3)))(keys, speeds, gds)
    assert batched.shape == (3, 1001, 4)
    for i in range(3):
        one = road.iso8608(keys[i], float(gds[i]), float(speeds[i]), 1.0, 1e-3)
        np.testing.assert_allclose(batched[i], one, rtol=1e-10, atol=1e-14)


@pytest.mark.slow
def test_float32_and_float64():
    key = jax.random.key(0)
    for dtype in (jnp.float32, jnp.float64):
        q = road.iso8608(key, "C", 20.0, 1.0, 1e-3, dtype=dtype)
        assert q.dtype == dtype and bool(jnp.all(jnp.isfinite(q)))
        assert 1e-3 < float(jnp.std(q[:, :2])) < 0.1
        for event in (road.bump(0.05, 0.5, 10.0, 2.0, 1e-3, dtype=dtype),
                      road.sine_sweep(0.01, 0.5, 20.0, 10.0, 2.0, 1e-3, dtype=dtype),
                      road.from_profile([0.0, 10.0], [0.0, 0.1], 10.0, 2.0, 1e-3, dtype=dtype)):
            assert event.dtype == dtype and event.shape == (2001, 4)
    # Default: JAX's default float (float64 here, x64 on).
    assert road.iso8608(key, "C", 20.0, 1.0, 1e-3).dtype == jnp.float64


# --------------------------------------------------------------------------------------------
# Classes and validation
# --------------------------------------------------------------------------------------------


def test_iso_classes_are_geometric_means():
    assert road.ISO8608_CLASSES["C"] == 256e-6
    assert [road.ISO8608_CLASSES[c] for c in "ABCDEFGH"] == [16e-6 * 4 ** i for i in range(8)]
    assert road.gd_n0("c") == road.gd_n0(256e-6) == 256e-6
    assert road.gd_n0(" h ") == 262144e-6


@pytest.mark.parametrize("bad", ["Z", "AB", "", -1.0, 0.0, float("nan"), float("inf"), None,
                                 [1e-6, 2e-6]])
def test_bad_road_class(bad):
    with pytest.raises(ValueError, match="road_class"):
        road.gd_n0(bad)
    with pytest.raises(ValueError, match="road_class"):
        road.iso8608(jax.random.key(0), bad, 20.0, 1.0, 1e-3)


@pytest.mark.parametrize("kwargs, name", [
    (dict(layout="diagonal"), "layout"),
    (dict(speed=0.0), "speed"),
    (dict(speed=-5.0), "speed"),
    (dict(speed=float("nan")), "speed"),
    (dict(speed=np.array([10.0, 20.0])), "speed"),
    (dict(duration=0.0), "duration"),
    (dict(duration=-1.0), "duration"),
    (dict(dt=0.0), "dt"),
    (dict(dt=float("inf")), "dt"),
    (dict(wheelbase=-1.0), "wheelbase"),
    (dict(f0=0.0), "f0"),
    (dict(n0=-0.1), "n0"),
])
def test_bad_arguments_name_the_parameter(kwargs, name):
    args = dict(key=jax.random.key(0), road_class="C", speed=20.0, duration=1.0, dt=1e-3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        road.iso8608(**args)


def test_traced_duration_is_rejected_clearly():
    with pytest.raises(ValueError, match="duration"):
        jax.jit(lambda d: road.iso8608(jax.random.key(0), "C", 20.0, d, 1e-3))(1.0)


def test_bad_event_arguments():
    with pytest.raises(ValueError, match="sides"):
        road.bump(0.05, 0.5, 10.0, 1.0, 1e-3, sides="middle")
    with pytest.raises(ValueError, match="height"):
        road.bump(-0.05, 0.5, 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="length"):
        road.pothole(0.05, 0.0, 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="depth"):
        road.pothole(-0.05, 0.5, 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="rise_length"):
        road.step(0.05, 10.0, 1.0, 1e-3, rise_length=0.0)
    with pytest.raises(ValueError, match="speed"):
        road.step(0.05, 0.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="f_end"):
        road.sine_sweep(0.01, 1.0, 600.0, 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="distance"):
        road.from_profile([0.0, 2.0, 1.0], [0.0, 0.0, 0.0], 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="height"):
        road.from_profile([0.0, 1.0, 2.0], [0.0, 0.0], 10.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="right"):
        road.from_profile([0.0, 1.0], [0.0, 0.0], 10.0, 1.0, 1e-3, right=[0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="layout"):
        road.from_profile([0.0, 1.0], [0.0, 0.0], 10.0, 1.0, 1e-3, layout="skew")


# --------------------------------------------------------------------------------------------
# Deterministic events and measured profiles
# --------------------------------------------------------------------------------------------


def test_bump_peak_place_rear_delay_and_sides():
    speed, dt, height, length, start = 10.0, 1e-3, 0.05, 0.5, 5.0
    q = np.asarray(road.bump(height, length, speed, 2.0, dt, start=start, sides="left"))
    assert q.shape == (2001, 4)
    front_peak = int(round((start + length / 2) / speed / dt))  # 525
    rear_peak = front_peak + int(round(L / speed / dt))  # + 310
    assert np.argmax(q[:, 0]) == front_peak and np.argmax(q[:, 2]) == rear_peak
    assert q[front_peak, 0] == pytest.approx(height, rel=1e-12)
    assert q[rear_peak, 2] == pytest.approx(height, rel=1e-12)
    assert np.all(q[:, [1, 3]] == 0)
    # Zero outside [start, start + length] and the raised-cosine shape inside.
    t = np.arange(q.shape[0]) * dt
    s = speed * t
    x = (s - start) / length
    shape = np.where((x >= 0) & (x <= 1), height / 2 * (1 - np.cos(2 * np.pi * x)), 0.0)
    np.testing.assert_allclose(q[:, 0], shape, atol=1e-15)
    both = np.asarray(road.bump(height, length, speed, 2.0, dt, start=start))
    np.testing.assert_array_equal(both[:, 1], both[:, 0])
    right = np.asarray(road.bump(height, length, speed, 2.0, dt, start=start, sides="right"))
    np.testing.assert_array_equal(right[:, [1, 3]], q[:, [0, 2]])
    assert np.all(right[:, [0, 2]] == 0)


def test_pothole_and_step():
    p = np.asarray(road.pothole(0.03, 0.4, 10.0, 2.0, 1e-3, start=2.0))
    assert p.min() == pytest.approx(-0.03, rel=1e-9) and p.max() == 0
    assert np.argmin(p[:, 0]) == int(round(2.2 / 10.0 / 1e-3))
    st_ = np.asarray(road.step(-0.04, 10.0, 2.0, 1e-3, start=3.0, rise_length=0.1, sides="right"))
    assert np.all(st_[:, [0, 2]] == 0)
    assert np.all(np.diff(st_[:, 1]) <= 0)
    assert np.all(st_[: int(round(0.3 / 1e-3)) + 1, 1] == 0)
    assert st_[-1, 1] == pytest.approx(-0.04) and st_[-1, 3] == pytest.approx(-0.04)
    # Rear meets it wheelbase/speed later: at t = 0.31 s + 0.31 s it is halfway down.
    mid_rear = int(round((3.05 + L) / 10.0 / 1e-3))
    assert st_[mid_rear, 3] == pytest.approx(-0.02, rel=1e-9)


def test_sine_sweep_front_chirp_and_rear_delay():
    amp, f1, f2, speed, dur, dt = 0.01, 0.5, 20.0, 15.0, 4.0, 1e-3
    q = np.asarray(road.sine_sweep(amp, f1, f2, speed, dur, dt))
    t = np.arange(q.shape[0]) * dt
    phase = 2 * np.pi * (f1 * t + (f2 - f1) * t ** 2 / (2 * dur))
    np.testing.assert_allclose(q[:, 0], amp * np.sin(phase), atol=1e-12)
    np.testing.assert_array_equal(q[:, 1], q[:, 0])
    tr = t - L / speed
    rear_phase = 2 * np.pi * (f1 * tr + (f2 - f1) * tr ** 2 / (2 * dur))
    np.testing.assert_allclose(q[:, 2], np.where(tr >= 0, amp * np.sin(rear_phase), 0), atol=1e-12)
    # Instantaneous frequency near the end: zero crossings about f2 apart.
    late = q[t > dur - 0.5, 0]
    crossings = np.sum(np.diff(np.sign(late)) != 0)
    assert crossings == pytest.approx(2 * 0.5 * (f2 - (f2 - f1) * 0.25 / dur), abs=2)


def test_from_profile_reproduces_sine():
    wavelength, amp, speed, dt = 2.0, 0.02, 12.0, 1e-3
    d = np.linspace(0.0, 60.0, 6001)  # 1 cm grid: interpolation error <= amp (pi dx / lambda)^2/2
    h = amp * np.sin(2 * np.pi * d / wavelength)
    q = np.asarray(road.from_profile(d, h, speed, 3.0, dt))
    s = np.asarray(road.wheel_positions(speed, road.time_grid(3.0, dt), L))
    expect = np.where(s >= 0, amp * np.sin(2 * np.pi * s / wavelength), 0.0)
    np.testing.assert_allclose(q, expect, atol=amp * (np.pi * 0.01 / wavelength) ** 2)
    # A different right track, held at its last value beyond the end.
    q2 = np.asarray(road.from_profile(d, h, speed, 6.0, dt, right=np.full_like(d, 0.01)))
    same = np.asarray(road.from_profile(d, h, speed, 6.0, dt))
    np.testing.assert_allclose(q2[:, [0, 2]], same[:, [0, 2]])
    assert np.all(q2[:, 1] == 0.01) and np.all(q2[-1, 3] == 0.01)
    assert np.all(q2[: int(round(L / speed / dt)), 3] == 0)  # rear still on the flat patch
    t = np.arange(q2.shape[0]) * dt
    beyond = speed * t > 60.0
    np.testing.assert_allclose(q2[beyond, 0], h[-1])


def test_from_profile_independent_layout():
    d = np.array([0.0, 10.0, 20.0])
    h = np.array([[0.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.0, 0.0]])
    q = np.asarray(road.from_profile(d, h, 10.0, 1.0, 0.5, layout="independent"))
    np.testing.assert_allclose(q[2], [0.1, 0.2, 0.3, 0.4])  # t = 1 s: every wheel at s = 10 m
    np.testing.assert_allclose(q[1], [0.05, 0.1, 0.15, 0.2])


@pytest.mark.slow
def test_stream_generates_the_same_road_chunk_by_chunk():
    """ISO8608Stream (inside a rollout, chunk by chunk) gives iso8608's road for the same key."""
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    speeds = jnp.array([10.0, 20.0, 27.3])
    for layout in ("delayed", "independent"):
        offline = jnp.stack([road.iso8608(keys[i], "C", speeds[i], 1.5, 1e-3, layout=layout) for i in range(3)])
        st = road.iso8608_stream(keys, "C", speeds, 1.5, 1e-3, layout=layout)
        chunk = jax.jit(st.chunk, static_argnums=2)     # compiled, as in a rollout (eager: 3x the time)
        state = st.init(jnp.float64)
        parts, start = [], 0
        while start < st.n_steps:
            n = min(333, st.n_steps - start)            # a chunk length unrelated to the noise blocks
            q, state = chunk(state, start, n)
            parts.append(q if start == 0 else q[1:])
            start += n
        streamed = jnp.moveaxis(jnp.concatenate(parts, 0), -1, 0)
        np.testing.assert_allclose(streamed, offline, rtol=0, atol=1e-14)


def test_stream_with_a_longer_history_is_the_same_road():
    """A history longer than the cars need (a sweep gives every chunk its group's slowest car's)
    gives the same samples, bitwise; a shorter one is refused."""
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    speeds = np.array([20.0, 27.3, 30.0])
    need = road.stream_history(speeds, 3.1, 1e-3)
    assert need == road.iso8608_stream(keys, "C", speeds, 0.3, 1e-3).history
    roads = []
    for history in (None, 2 * need + 5):
        st = road.iso8608_stream(keys, "C", speeds, 0.3, 1e-3, history=history)
        state, parts, chunk = st.init(jnp.float32), [], jax.jit(st.chunk, static_argnums=2)
        for start in range(0, st.n_steps, 100):
            q, state = chunk(state, start, 100)
            parts.append(np.asarray(q))
        roads.append(np.concatenate(parts))
    assert np.any(roads[0][:, 2:] != 0) and roads[0].tobytes() == roads[1].tobytes()
    for bad in (need - 1, 100.0, True):
        with raises_naming(ValueError, "history", repr(bad), str(need)):
            road.iso8608_stream(keys, "C", speeds, 0.3, 1e-3, history=bad)


@pytest.mark.parametrize("kwargs, names", [
    (dict(speed=float("inf")), ("speed", "inf")),
    (dict(speed=float("nan")), ("speed", "nan")),
    (dict(speed=0.0), ("speed", "0")),
    (dict(n0=0.0), ("n0", "0")),
    (dict(f0=0.0), ("f0", "0")),
    (dict(f0=-1.0), ("f0", "-1")),
    (dict(wheelbase=-1.0), ("wheelbase", "-1")),
    (dict(wheelbase=float("nan")), ("wheelbase", "nan")),
    (dict(road_class="Z"), ("road_class", "'Z'")),
    (dict(layout="skew"), ("layout", "'skew'")),
    (dict(duration=0.0), ("duration", "0.0")),
])
def test_stream_is_validated_like_iso8608(kwargs, names):
    """iso8608_stream makes iso8608's checks, with iso8608's words."""
    args = dict(road_class="C", speed=20.0, duration=0.4, dt=1e-3)
    args.update(kwargs)
    with raises_naming(ValueError, *names):
        road.iso8608(jax.random.PRNGKey(0), **args)
    with raises_naming(ValueError, *names):
        road.iso8608_stream(jax.random.split(jax.random.PRNGKey(0), 2), **args)


def test_stream_checks_every_car_and_the_number_of_keys():
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    with raises_naming(ValueError, "speed[1]", "-1"):
        road.iso8608_stream(keys, "C", np.array([10.0, -1.0]), 0.4, 1e-3)
    with raises_naming(ValueError, "speed", "(3,)", "(2,)"):
        road.iso8608_stream(keys, "C", np.array([10.0, 20.0, 30.0]), 0.4, 1e-3)
    with raises_naming(ValueError, "wheelbase", "(3,)"):
        road.iso8608_stream(keys, "C", 20.0, 0.4, 1e-3, wheelbase=np.ones(3))
    with raises_naming(ValueError, "road_class", "(3,)", "(2,)"):
        road.iso8608_stream(keys, ["A", "B", "C"], 20.0, 0.4, 1e-3)
    # one key is not two cars: the (2,) key data of PRNGKey(0) and a scalar typed key are refused
    with raises_naming(ValueError, "keys", "(2,)", "uint32"):
        road.iso8608_stream(jax.random.PRNGKey(0), "C", 20.0, 0.4, 1e-3)
    with raises_naming(ValueError, "keys", "()"):
        road.iso8608_stream(jax.random.key(0), "C", 20.0, 0.4, 1e-3)
    with raises_naming(ValueError, "keys", "(2, 2)", "int"):
        road.iso8608_stream(np.zeros((2, 2), int), "C", 20.0, 0.4, 1e-3)
    # what is allowed still works: typed keys, one class per car, per-car speeds
    st = road.iso8608_stream(jax.random.split(jax.random.key(0), 2), ["A", "c"], np.array([10.0, 20.0]),
                             0.4, 1e-3)
    np.testing.assert_allclose(st.gd, [16e-6, 256e-6])
    assert st.keys.shape == (2, 2)
    assert road.iso8608_stream(jax.random.split(jax.random.PRNGKey(0), 1), "C", 20.0, 0.4, 1e-3).gd.shape == (1,)


@pytest.mark.parametrize("dtype", ["float16", "bfloat16", "int32"])
def test_road_dtype_is_float32_or_float64(dtype):
    with raises_naming(ValueError, "dtype", dtype, "float32", "float64"):
        road.iso8608(jax.random.PRNGKey(0), "C", 20.0, 0.1, 1e-3, dtype=dtype)
    with raises_naming(ValueError, "dtype", dtype):
        road.bump(0.05, 0.5, 10.0, 0.1, 1e-3, dtype=dtype)


def _good_stream(layout="delayed"):
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    return road.iso8608_stream(keys, "C", np.array([10.0, 20.0, 30.0]), 0.4, 1e-3, layout=layout)


@pytest.mark.parametrize("changes, names", [
    (dict(speed=jnp.array([10.0, -1.0, 30.0])), ("ISO8608Stream.speed[1]", "-1")),
    (dict(speed=jnp.array([10.0, 20.0, jnp.nan])), ("ISO8608Stream.speed[2]", "nan")),
    (dict(speed=jnp.ones(2)), ("ISO8608Stream.speed", "(2,)", "(3,)")),
    (dict(wheelbase=jnp.array([3.1, -1.0, 3.1])), ("ISO8608Stream.wheelbase[1]", "-1")),
    (dict(gd=jnp.array([256e-6, 0.0, 256e-6])), ("ISO8608Stream.gd[1]", "0")),
    (dict(gd=jnp.full(2, 256e-6)), ("ISO8608Stream.gd", "(2,)", "ISO8608Stream.keys", "(2, 3)")),
    (dict(gd=jnp.full((3, 1), 256e-6)), ("ISO8608Stream.gd", "(3, 1)")),
    (dict(gd=jnp.ones(3, jnp.int32)), ("ISO8608Stream.gd", "int32")),
    (dict(keys=jnp.zeros((3, 2), jnp.uint32)), ("ISO8608Stream.gd", "(3,)", "ISO8608Stream.keys", "(3, 2)")),
    (dict(keys=jnp.zeros((3,), jnp.uint32)), ("ISO8608Stream.keys", "(3,)", "uint32")),
    (dict(keys=jnp.zeros((2, 3), jnp.int32)), ("ISO8608Stream.keys", "(2, 3)", "int32")),
    (dict(dt=0.0), ("ISO8608Stream.dt", "0.0")),
    (dict(dt=float("nan")), ("ISO8608Stream.dt", "nan")),
    (dict(n0=-1.0), ("ISO8608Stream.n0", "-1")),
    (dict(f0=0.0), ("ISO8608Stream.f0", "0")),
    (dict(n_steps=0), ("ISO8608Stream.n_steps", "0")),
    (dict(n_steps=2.5), ("ISO8608Stream.n_steps", "2.5")),
    (dict(n_steps=True), ("ISO8608Stream.n_steps", "True")),
    (dict(layout="skew"), ("ISO8608Stream.layout", "'skew'")),
    (dict(history=3), ("ISO8608Stream.history", "3", "312")),      # the bound: the rear wheels' delay
    (dict(history=1.5), ("ISO8608Stream.history", "1.5")),
])
def test_stream_validate_names_the_bad_field(changes, names):
    """A stream built (or changed) directly gets iso8608_stream's checks from validate()."""
    st = _good_stream().replace(**changes)
    with raises_naming(ValueError, *names):
        st.validate()


def test_stream_validate_accepts_what_iso8608_stream_builds():
    for layout in road.LAYOUTS:
        st = _good_stream(layout)
        assert st.validate() is st
    st = _good_stream("independent").replace(history=2)    # the independent layout keeps no history
    assert st.validate() is st
    # built directly: scalar speed and wheelbase broadcast over the cars
    keys = jax.random.key_data(jax.random.split(jax.random.key(1), 2)).T
    direct = road.ISO8608Stream(keys=keys, gd=jnp.full(2, 64e-6), speed=jnp.asarray(20.0),
                                wheelbase=jnp.asarray(3.0), dt=1e-3, n_steps=100, history=153)
    assert direct.validate() is direct
    assert direct.replace(history=152).validate().history == 152
    with raises_naming(ValueError, "history", "151", "152"):
        direct.replace(history=151).validate()
    # under jax.jit the traced values are skipped, shapes and static fields still checked
    assert jax.jit(lambda s: s.validate().gd)(_good_stream()).shape == (3,)
    with raises_naming(ValueError, "ISO8608Stream.gd", "(2,)"):
        jax.jit(lambda s: s.validate().gd)(_good_stream().replace(gd=jnp.ones(2)))


def test_float64_asked_for_without_x64_is_refused():
    """With JAX's 64-bit mode off, float64 would silently come out as float32: every dtype request
    (road generators, VehicleParams.paper, _tree.float_dtype) says so and how to turn it on."""
    from jaxsusp import VehicleParams
    from jaxsusp._tree import float_dtype

    names = ("dtype", "float64", "jax_enable_x64", "JAX_ENABLE_X64")      # and how to turn it on
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        for request in ("float64", np.float64, jnp.float64, np.dtype("float64")):
            with raises_naming(ValueError, *names):
                float_dtype(request)
        with raises_naming(ValueError, *names):
            road.iso8608(jax.random.PRNGKey(0), "C", 20.0, 0.1, 1e-3, dtype="float64")
        with raises_naming(ValueError, *names):
            road.bump(0.05, 0.5, 10.0, 0.1, 1e-3, dtype=jnp.float64)
        with raises_naming(ValueError, *names):
            road.time_grid(0.1, 1e-3, dtype="float64")
        with raises_naming(ValueError, *names):
            VehicleParams.paper(dtype="float64")
        # float32 and the default stay allowed
        assert float_dtype("float32") == jnp.float32 and float_dtype(None) == jnp.float32
        assert VehicleParams.paper(dtype="float32").m.dtype == jnp.float32
    finally:
        jax.config.update("jax_enable_x64", before)
    assert float_dtype("float64") == jnp.float64


def test_simulate_metrics_validates_a_stream_built_directly():
    bad = _good_stream().replace(history=3)
    with raises_naming(ValueError, "ISO8608Stream.history", "3"):
        js.simulate_metrics(js.VehicleParams.paper(), js.controllers.passive(), bad, bad.dt)


def test_simulate_metrics_refuses_batch_axes_that_do_not_match_the_stream():
    st = _good_stream()                                    # 3 cars
    car = js.VehicleParams.paper()
    with raises_naming(ValueError, "params", "(2, 3)", "(3,)"):
        js.simulate_metrics(car.replace(m=jnp.array([[1600.0], [1500.0]])), js.controllers.passive(), st, st.dt)
