"""The entry points (jaxsusp.simulate): float32 and float64, jit against eager, simulate against
simulate_metrics, and the engine's names re-exported for the code that imports them from here."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, bump_left, rough


@pytest.mark.slow
def test_equivalent_linear_car_rides_like_the_nonlinear_one():
    """Passive car, class C at 20 m/s: the statistically linearised car (at the nonlinear car's own
    RMS suspension velocity) has the nonlinear car's RMS heave and tyre load within 3 %; the plain
    linear part (c1 only, what linearize() describes) is under-damped: it passes less of the road's
    velocity to the body and reads >8 % smoother than the car it stands for."""
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 6.0, 1e-3))(keys)
    ctrl = js.controllers.passive()
    tr = js.simulate(CAR, ctrl, q, 1e-3)
    v_rms = float(np.sqrt(np.mean(np.asarray(tr.suspension_velocity)[:, 1000:] ** 2)))
    ref = js.simulate_metrics(CAR, ctrl, q, 1e-3, warmup=1.0)
    eq = js.simulate_metrics(CAR.equivalent_linear(v_rms), ctrl, q, 1e-3, warmup=1.0)
    lin = js.simulate_metrics(CAR.linear(), ctrl, q, 1e-3, warmup=1.0)
    for k in ("heave_acc_rms", "tyre_load_ratio"):
        np.testing.assert_allclose(np.mean(eq[k]), np.mean(ref[k]), rtol=0.03, err_msg=k)
    assert np.mean(lin["heave_acc_rms"]) < 0.92 * np.mean(ref["heave_acc_rms"])


@pytest.mark.slow
def test_jit_matches_eager_and_same_input_same_result():
    q = rough(jax.random.PRNGKey(3), 301)
    f = jax.jit(lambda q: js.simulate(CAR, js.controllers.skyhook(3000.0, ideal=True), q, 1e-3).x)
    a, b = f(q), js.simulate(CAR, js.controllers.skyhook(3000.0, ideal=True), q, 1e-3).x
    np.testing.assert_array_equal(np.asarray(a), np.asarray(f(q)))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


@pytest.mark.slow
def test_float32_and_float64_both_run():
    q = bump_left(1001, 1e-3)
    t64 = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3)
    t32 = js.simulate(CAR, js.controllers.skyhook(3000.0), q.astype(np.float32), 1e-3)
    assert t64.x.dtype == jnp.float64 and t32.x.dtype == jnp.float32
    assert t32.body_accel.dtype == jnp.float32
    peak = float(jnp.max(jnp.abs(t64.body_accel[:, 0])))
    assert float(jnp.max(jnp.abs(t32.body_accel[:, 0] - t64.body_accel[:, 0]))) < 1e-4 * peak


def test_the_engine_names_are_importable_from_simulate():
    sim = importlib.import_module("jaxsusp.simulate")     # the module (js.simulate is the function)
    from jaxsusp.engine import batching, checks, scan, trajectory
    assert js.Trajectory is sim.Trajectory is trajectory.Trajectory
    assert js.simulate is sim.simulate and js.simulate_metrics is sim.simulate_metrics
    assert (sim.rollout, sim.Sample, sim.ArrayRoad, sim.chunk_length) == (scan.rollout, scan.Sample, scan.ArrayRoad,
                                                                           scan.chunk_length)
    assert sim.batch_sharded is batching.batch_sharded and sim.simulate_nbytes is checks.simulate_nbytes
