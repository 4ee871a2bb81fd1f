"""The entry points' checks (jaxsusp.engine.checks): a clear error naming the parameter, before anything
compiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, PASSIVE, Q11, bump_left
from errors import raises_naming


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


@pytest.fixture(scope="module")
def flat_trajectory():
    """The passive car on a flat road of 1 s (one program for the summary checks)."""
    return js.simulate(CAR, PASSIVE, jnp.zeros((1001, 4)), 1e-3)


def test_every_entry_point_refuses_the_same_warmup_with_the_same_words(tmp_path, flat_trajectory):
    """simulate_metrics, metrics.summary, the sweep file, the tuning problem and the reproduce
    config all say the same thing about a warm-up that leaves nothing to measure."""
    from jaxsusp import tune
    from jaxsusp.integrate import time_grid_problem
    from jaxsusp.reproduce import ReproduceConfig
    name, words = time_grid_problem(1.0, 1e-3, 1.0)     # the one check, whatever its wording
    q = jnp.zeros((1001, 4))
    with raises_naming(ValueError, name, words):
        js.simulate_metrics(CAR, js.controllers.passive(), q, 1e-3, warmup=1.0)
    with raises_naming(ValueError, name, words):
        js.metrics.summary(flat_trajectory, CAR, warmup=1.0)
    with raises_naming(ValueError, name, words):
        ReproduceConfig(duration=1.0, warmup=1.0).validate()
    with raises_naming(ValueError, name, words):
        tune.make_problem("skyhook", duration=1.0, warmup=1.0, batch=4, n_val=4)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16, jnp.complex128])
def test_road_and_state_dtypes_other_than_float32_and_float64_are_refused(dtype):
    with raises_naming(ValueError, "q", jnp.dtype(dtype).name, "float32", "float64"):
        js.simulate(CAR, PASSIVE, Q11.astype(dtype), 1e-3)
    with raises_naming(ValueError, "q", jnp.dtype(dtype).name, "float32", "float64"):
        js.simulate_metrics(CAR, PASSIVE, Q11.astype(dtype), 1e-3)
    with raises_naming(ValueError, "x0", jnp.dtype(dtype).name, "float32", "float64"):
        js.simulate(CAR, PASSIVE, Q11, 1e-3, x0=jnp.zeros(14, dtype))


def test_non_finite_road_or_initial_state_is_refused_but_traced_ones_pass():
    bad_q = Q11.at[5, 2].set(jnp.nan)
    for run in (js.simulate, js.simulate_metrics):
        with raises_naming(ValueError, "q", "nan", "(5, 2)"):
            run(CAR, PASSIVE, bad_q, 1e-3)
        with raises_naming(ValueError, "q", "inf"):
            run(CAR, PASSIVE, np.asarray(Q11.at[3, 0].set(np.inf)), 1e-3)
        with raises_naming(ValueError, "x0", "nan"):
            run(CAR, PASSIVE, Q11, 1e-3, x0=jnp.full(14, jnp.nan))
    # traced values are not inspected: the NaN flows through (no error, a NaN result)
    x = jax.jit(lambda q: js.simulate(CAR, PASSIVE, q, 1e-3).x)(bad_q)
    assert not np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize("kwargs, names", [
    (dict(bands=((20.0, 10.0),)), ("band 0", "(20.0, 10.0)", "500 Hz")),      # fs/2 bounds f_hi
    (dict(bands=((10.0, 600.0),)), ("band 0", "(10.0, 600.0)", "500 Hz")),
    (dict(bands=((0.0, 5.0), (-5.0, 5.0))), ("band 1", "(-5.0, 5.0)")),
    (dict(bands=(0.0, 5.0)), ("band 0", "0.0")),
    (dict(bands=((0.0, "5"),)), ("band 0", "(0.0, '5')")),
    (dict(travel_limit=-1.0), ("travel_limit", "-1.0")),
    (dict(travel_limit=float("nan")), ("travel_limit", "nan")),
    (dict(force_limit=-1e5), ("force_limit", "-100000.0")),
    (dict(warmup=float("nan")), ("warmup", "nan")),
    (dict(control_dt=float("nan")), ("control_dt", "nan", "dt = 0.001")),   # a whole multiple of dt
    (dict(control_dt=float("inf")), ("control_dt", "inf")),
    (dict(control_dt="0.002"), ("control_dt", "'0.002'")),
    (dict(checkpoint_every=True), ("checkpoint_every", "True")),
])
def test_bad_options_are_refused_with_the_allowed_range(kwargs, names):
    with raises_naming(ValueError, *names):
        js.simulate_metrics(CAR, PASSIVE, Q11, 1e-3, **kwargs)
    if set(kwargs) <= {"control_dt", "checkpoint_every"}:
        with raises_naming(ValueError, *names):
            js.simulate(CAR, PASSIVE, Q11, 1e-3, **kwargs)


def test_warmup_nan_in_summary_is_refused_like_in_simulate_metrics(flat_trajectory):
    with raises_naming(ValueError, "warmup", "nan"):
        js.metrics.summary(flat_trajectory, CAR, warmup=float("nan"))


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
    with raises_naming(TypeError, "controller", "None", "passive()"):
        js.simulate(CAR, None, Q11, 1e-3)
    with raises_naming(TypeError, "params", "VehicleParams"):
        js.simulate_metrics(dict(m=1600.0), PASSIVE, Q11, 1e-3)
    stream = js.road.iso8608_stream(jax.random.split(jax.random.PRNGKey(0), 2), "C", 20.0, 0.01, 1e-3)
    with raises_naming(TypeError, "js.road.iso8608", "simulate_metrics"):
        js.simulate(CAR, PASSIVE, stream, 1e-3)
    with raises_naming(ValueError, "x0", "(..., 14)"):
        js.simulate(CAR, PASSIVE, Q11, 1e-3, x0=[[0.0] * 14, [0.0] * 13])
    with raises_naming(TypeError, "weighted", "'no'", "bool"):
        js.simulate_metrics(CAR, PASSIVE, Q11, 1e-3, weighted="no")


def test_traced_static_arguments_say_how_to_make_them_static():
    with raises_naming(ValueError, "dt", "static_argnames=('dt',)"):
        jax.jit(js.simulate)(CAR, PASSIVE, Q11, 1e-3)
    f = jax.jit(js.simulate, static_argnames=("dt",))
    with raises_naming(ValueError, "control_dt"):
        f(CAR, PASSIVE, Q11, dt=1e-3, control_dt=2e-3)
    with raises_naming(ValueError, "checkpoint_every"):
        f(CAR, PASSIVE, Q11, dt=1e-3, checkpoint_every=5)
    g = jax.jit(js.simulate_metrics, static_argnames=("dt",))
    with raises_naming(ValueError, "warmup", "static_argnames=('warmup',)"):
        g(CAR, PASSIVE, Q11, dt=1e-3, warmup=0.001)


def test_batch_mismatch_names_each_input_and_its_batch_shape():
    with raises_naming(ValueError, "params (2,)", "params.m", "controller (3,)", "controller.c_sky"):
        js.simulate(CAR.replace(m=jnp.array([1600.0, 1700.0])), js.controllers.skyhook(jnp.array([1.0, 2.0, 3.0])),
                    Q11, 1e-3)
    with raises_naming(ValueError, "q (2,)", "x0 (3,)"):
        js.simulate_metrics(CAR, PASSIVE, jnp.stack([Q11, Q11]), 1e-3, x0=jnp.zeros((3, 14)))
    with raises_naming(ValueError, "params.m (2,)", "params.ks (3,)"):
        js.simulate(CAR.replace(m=jnp.array([1600.0, 1700.0]), ks=jnp.full(3, 1.4e4)), PASSIVE, Q11, 1e-3)
    # a road stream's cars against a leaf with more batch axes: the leaf is named
    stream = js.road.iso8608_stream(jax.random.split(jax.random.PRNGKey(0), 2), "C", 20.0, 0.01, 1e-3)
    with raises_naming(ValueError, "params.m (3, 2)"):
        js.simulate_metrics(CAR.replace(m=jnp.full((3, 2), 1600.0)), PASSIVE, stream, 1e-3)
