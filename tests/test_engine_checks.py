"""The entry points' checks (jaxsusp.engine.checks): a clear error naming the parameter, before anything
compiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, PASSIVE, Q11, bump_left


@pytest.mark.parametrize("args, expected", [
    ((1.0, 1e-3, 0.5, 5e-3), None),
    ((1.0, 1e-3), None),
    ((0.0004, 1e-3), ("duration", "0.0004 s is shorter than one step of dt = 0.001 s")),
    ((1.0005, 1e-3), ("duration", "1.0005 s is not a whole number of steps of dt = 0.001 s (e.g. 1 s)")),
    ((1.0, 1e-3, 0.0, 2.5e-3), ("control_dt", "0.0025 s must be a whole multiple (>= 1) of dt = 0.001 s")),
    ((1.0, 1e-3, 0.0, 3e-3), ("control_dt", "0.003 s does not divide duration = 1 s (1000 steps of dt) "
                                            "into whole control periods of 3 steps")),
    ((1.0, 1e-3, -0.1), ("warmup", "-0.1 s must be >= 0")),
    ((1.0, 1e-3, 0.9999), ("warmup", "0.9999 s leaves no sample after the warm-up: it is 1000 steps of "
                                     "dt = 0.001 s, and the run has 1000 (1 s)")),
    ((1.0, 1e-3, 0.9994), None),
])
def test_time_grid_problem_is_the_one_check_of_every_entry_point(args, expected):
    from jaxsusp.integrate import time_grid_problem
    assert time_grid_problem(*args) == expected


def test_every_entry_point_refuses_the_same_warmup_with_the_same_words(tmp_path):
    """simulate_metrics, metrics.summary, the sweep file, the tuning problem and the reproduce
    config all say the same thing about a warm-up that leaves nothing to measure."""
    from jaxsusp import tune
    from jaxsusp.reproduce import ReproduceConfig
    words = "1 s leaves no sample after the warm-up: it is 1000 steps of dt = 0.001 s, and the run has 1000"
    q = jnp.zeros((1001, 4))
    with pytest.raises(ValueError, match="warmup = " + words):
        js.simulate_metrics(CAR, js.controllers.passive(), q, 1e-3, warmup=1.0)
    tr = js.simulate(CAR, js.controllers.passive(), q, 1e-3)
    with pytest.raises(ValueError, match="warmup = " + words):
        js.metrics.summary(tr, CAR, warmup=1.0)
    with pytest.raises(ValueError, match="warmup = " + words):
        ReproduceConfig(duration=1.0, warmup=1.0).validate()
    with pytest.raises(ValueError, match="warmup = " + words):
        tune.make_problem("skyhook", duration=1.0, warmup=1.0, batch=4, n_val=4)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16, jnp.complex128])
def test_road_and_state_dtypes_other_than_float32_and_float64_are_refused(dtype):
    with pytest.raises(ValueError, match=rf"q has dtype {jnp.dtype(dtype).name}: .*allowed: float32 or float64"):
        js.simulate(CAR, PASSIVE, Q11.astype(dtype), 1e-3)
    with pytest.raises(ValueError, match=rf"q has dtype {jnp.dtype(dtype).name}: .*allowed: float32 or float64"):
        js.simulate_metrics(CAR, PASSIVE, Q11.astype(dtype), 1e-3)
    with pytest.raises(ValueError, match=rf"x0 has dtype {jnp.dtype(dtype).name}: .*allowed: float32 or float64"):
        js.simulate(CAR, PASSIVE, Q11, 1e-3, x0=jnp.zeros(14, dtype))


def test_non_finite_road_or_initial_state_is_refused_but_traced_ones_pass():
    bad_q = Q11.at[5, 2].set(jnp.nan)
    for run in (js.simulate, js.simulate_metrics):
        with pytest.raises(ValueError, match=r"q holds 1 non-finite value\(s\) \(the first, nan, at index "
                                             r"\(5, 2\)\); allowed: finite road heights"):
            run(CAR, PASSIVE, bad_q, 1e-3)
        with pytest.raises(ValueError, match=r"q holds 1 non-finite value\(s\) \(the first, inf"):
            run(CAR, PASSIVE, np.asarray(Q11.at[3, 0].set(np.inf)), 1e-3)
        with pytest.raises(ValueError, match=r"x0 holds 14 non-finite value\(s\).*allowed: finite initial states"):
            run(CAR, PASSIVE, Q11, 1e-3, x0=jnp.full(14, jnp.nan))
    # traced values are not inspected: the NaN flows through (no error, a NaN result)
    x = jax.jit(lambda q: js.simulate(CAR, PASSIVE, q, 1e-3).x)(bad_q)
    assert not np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize("kwargs, pattern", [
    (dict(bands=((20.0, 10.0),)), r"band 0 = \(20.0, 10.0\) must have 0 <= f_lo < f_hi \[Hz\]; allowed: a "
                                  r"sequence of \(f_lo, f_hi\) pairs \[Hz\] with 0 <= f_lo < f_hi < fs/2 = 500 Hz"),
    (dict(bands=((10.0, 600.0),)), r"band 0 = \(10.0, 600.0\) reaches the Nyquist frequency 500 Hz"),
    (dict(bands=((0.0, 5.0), (-5.0, 5.0))), r"band 1 = \(-5.0, 5.0\) must have 0 <= f_lo"),
    (dict(bands=(0.0, 5.0)), r"band 0 = 0.0 is not a pair \(f_lo, f_hi\)"),
    (dict(bands=((0.0, "5"),)), r"band 0 = \(0.0, '5'\) must hold two finite numbers"),
    (dict(travel_limit=-1.0), r"travel_limit = -1.0 must be a positive finite number \[m\] or None"),
    (dict(travel_limit=float("nan")), r"travel_limit = nan must be a positive finite number"),
    (dict(force_limit=-1e5), r"force_limit = -100000.0 must be a positive finite number \[N\] or None"),
    (dict(warmup=float("nan")), r"warmup = nan must be a finite number of seconds >= 0"),
    (dict(control_dt=float("nan")), r"control_dt = nan must be a positive finite number of seconds, a whole "
                                    r"multiple of dt = 0.001 s"),
    (dict(control_dt=float("inf")), r"control_dt = inf must be a positive finite number of seconds"),
    (dict(control_dt="0.002"), r"control_dt = '0.002' must be a positive finite number of seconds"),
    (dict(checkpoint_every=True), r"checkpoint_every = True must be a positive integer or None"),
])
def test_bad_options_are_refused_with_the_allowed_range(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        js.simulate_metrics(CAR, PASSIVE, Q11, 1e-3, **kwargs)
    if set(kwargs) <= {"control_dt", "checkpoint_every"}:
        with pytest.raises(ValueError, match=pattern):
            js.simulate(CAR, PASSIVE, Q11, 1e-3, **kwargs)


def test_warmup_nan_in_summary_is_refused_like_in_simulate_metrics():
    tr = js.simulate(CAR, PASSIVE, Q11, 1e-3)
    with pytest.raises(ValueError, match=r"warmup = nan must be a finite number of seconds >= 0"):
        js.metrics.summary(tr, CAR, warmup=float("nan"))


@pytest.mark.slow
def test_initial_state_as_list_tuple_or_carstate_and_numpy_integer_counts():
    q = jnp.asarray(bump_left(101, 1e-3))
    x0 = np.zeros(14)
    x0[0] = 0.01
    ref = js.simulate(CAR, PASSIVE, q, 1e-3, x0=jnp.asarray(x0)).x
    for given in (list(x0), tuple(x0), js.CarState.from_vector(jnp.asarray(x0))):
        np.testing.assert_array_equal(js.simulate(CAR, PASSIVE, q, 1e-3, x0=given).x, ref)
    two = js.simulate(CAR, PASSIVE, q, 1e-3, x0=[list(x0), [0.0] * 14]).x
    np.testing.assert_allclose(two[0], ref, rtol=1e-12, atol=1e-15)   # batched: rounding differs
    # a CarState is batch-last: blocks (n, B) are B initial states
    batch = js.CarState.from_vector(jnp.stack([jnp.asarray(x0), jnp.zeros(14)], axis=-1))
    np.testing.assert_array_equal(js.simulate(CAR, PASSIVE, q, 1e-3, x0=batch).x, two)
    assert js.simulate(CAR, PASSIVE, q, 1e-3, x0=js.CarState.zeros()).x.shape == (101, 14)
    np.testing.assert_allclose(js.simulate(CAR, PASSIVE, q, 1e-3, x0=x0, checkpoint_every=np.int64(10)).x, ref,
                               rtol=1e-12, atol=1e-15)


def test_wrong_kinds_of_inputs_say_what_is_expected():
    with pytest.raises(TypeError, match=r"controller = None"):
        js.simulate(CAR, None, Q11, 1e-3)
    with pytest.raises(TypeError, match=r"params = \{'m': 1600.0\} must be a jaxsusp\.VehicleParams"):
        js.simulate_metrics(dict(m=1600.0), PASSIVE, Q11, 1e-3)
    stream = js.road.iso8608_stream(jax.random.split(jax.random.PRNGKey(0), 2), "C", 20.0, 0.01, 1e-3)
    with pytest.raises(TypeError, match=r"simulate needs sampled roads.*js\.road\.iso8608.*simulate_metrics"):
        js.simulate(CAR, PASSIVE, stream, 1e-3)
    with pytest.raises(ValueError, match=r"x0 = \[\[0.0.* must be an array \(\.\.\., 14\)"):
        js.simulate(CAR, PASSIVE, Q11, 1e-3, x0=[[0.0] * 14, [0.0] * 13])
    with pytest.raises(TypeError, match=r"weighted = 'no' must be a bool"):
        js.simulate_metrics(CAR, PASSIVE, Q11, 1e-3, weighted="no")


def test_traced_static_arguments_say_how_to_make_them_static():
    with pytest.raises(ValueError, match=r"dt is traced .* must be a static Python number.*"
                                         r"jax\.jit\(js\.simulate, static_argnames=\('dt',\)\)"):
        jax.jit(js.simulate)(CAR, PASSIVE, Q11, 1e-3)
    f = jax.jit(js.simulate, static_argnames=("dt",))
    with pytest.raises(ValueError, match=r"control_dt is traced"):
        f(CAR, PASSIVE, Q11, dt=1e-3, control_dt=2e-3)
    with pytest.raises(ValueError, match=r"checkpoint_every is traced"):
        f(CAR, PASSIVE, Q11, dt=1e-3, checkpoint_every=5)
    g = jax.jit(js.simulate_metrics, static_argnames=("dt",))
    with pytest.raises(ValueError, match=r"warmup is traced .*static_argnames=\('warmup',\)"):
        g(CAR, PASSIVE, Q11, dt=1e-3, warmup=0.001)


def test_batch_mismatch_names_each_input_and_its_batch_shape():
    with pytest.raises(ValueError, match=r"do not broadcast: params \(2,\) \(from params\.m\); controller "
                                         r"\(3,\) \(from controller\.c_sky\); q \(\)"):
        js.simulate(CAR.replace(m=jnp.array([1600.0, 1700.0])), js.controllers.skyhook(jnp.array([1.0, 2.0, 3.0])),
                    Q11, 1e-3)
    with pytest.raises(ValueError, match=r"params \(\); controller \(\); q \(2,\); x0 \(3,\)"):
        js.simulate_metrics(CAR, PASSIVE, jnp.stack([Q11, Q11]), 1e-3, x0=jnp.zeros((3, 14)))
    with pytest.raises(ValueError, match=r"params\.m \(2,\), params\.ks \(3,\)"):
        js.simulate(CAR.replace(m=jnp.array([1600.0, 1700.0]), ks=jnp.full(3, 1.4e4)), PASSIVE, Q11, 1e-3)
