"""The rollout engine: convergence, symmetry, energy, batching, gradients, dtypes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js

CAR = js.VehicleParams.paper()


def bump_left(T, dt, height=0.05, length=0.5, speed=10.0, start=1.0, wheelbase=3.1, both=False):
    """Raised-cosine bump under the left wheels (rear meets it wheelbase/speed later)."""
    t = np.arange(T) * dt
    q = np.zeros((T, 4))
    for col, delay in ((0, 0.0), (2, wheelbase / speed)):
        s = speed * (t - delay) - start
        inside = (s >= 0) & (s <= length)
        q[:, col] = np.where(inside, 0.5 * height * (1 - np.cos(2 * np.pi * s / length)), 0.0)
    if both:
        q[:, 1], q[:, 3] = q[:, 0], q[:, 2]
    return q


def rough(key, T, scale=0.005):
    """A smooth-ish random road (not ISO; just input for engine tests)."""
    w = jax.random.normal(key, (T, 4))
    return scale * jnp.cumsum(w, 0) / jnp.sqrt(T)


def test_zero_input_stays_at_rest():
    tr = js.simulate(CAR, js.controllers.passive(), jnp.zeros((101, 4)), 1e-3)
    assert float(jnp.max(jnp.abs(tr.x))) == 0.0
    assert tr.t.shape == (101,) and tr.x.shape == (101, 14) and tr.u.shape == (101, 4)
    assert tr.body_accel.shape == (101, 3) and tr.tyre_deflection.shape == (101, 4)


def test_symmetric_road_gives_zero_roll():
    q = bump_left(2001, 1e-3, both=True)
    tr = js.simulate(CAR, js.controllers.skyhook(2000.0, ideal=True), q, 1e-3)
    assert float(jnp.max(jnp.abs(tr.x[:, 2]))) < 1e-15
    assert float(jnp.max(jnp.abs(tr.body_accel[:, 2]))) < 1e-12
    assert float(jnp.max(jnp.abs(tr.body_accel[:, 0]))) > 0.1   # the car did move


def _final_state_error(p, dts, ref_dt, T_end, x0):
    coarse = 4e-3
    t_c = np.arange(int(round(T_end / coarse)) + 1) * coarse
    rng = np.random.default_rng(0)
    q_c = np.cumsum(rng.normal(size=(t_c.size, 4)), 0) * 2e-3  # piecewise-linear road on the
    # coarsest grid: every finer grid represents it exactly, so the ODE is the same for all dt

    def run(dt):
        t = np.arange(int(round(T_end / dt)) + 1) * dt
        q = np.stack([np.interp(t, t_c, q_c[:, i]) for i in range(4)], -1)
        return np.asarray(js.simulate(p, js.controllers.passive(), q, dt, x0=x0).x[-1])

    ref = run(ref_dt)
    return np.array([np.max(np.abs(run(dt) - ref)) for dt in dts])


def test_rk4_order_four_on_smooth_model():
    smooth = CAR.replace(c2=jnp.asarray(0.0), c3=jnp.asarray(0.0))
    dts = np.array([2e-3, 1e-3, 5e-4, 2.5e-4])
    x0 = jnp.zeros(14).at[0].set(0.02).at[3].set(0.01).at[8].set(0.1)
    err = _final_state_error(smooth, dts, 1.25e-4 / 2, 1.0, x0)
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    assert abs(order - 4.0) < 0.3, (order, err)


def test_full_model_converges():
    dts = np.array([1e-3, 5e-4, 2.5e-4, 1.25e-4])
    x0 = jnp.zeros(14).at[0].set(0.02).at[3].set(0.01).at[8].set(0.1)
    err = _final_state_error(CAR, dts, 1.25e-4 / 4, 1.0, x0)
    assert np.all(np.diff(err) < 0), err
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    assert order > 1.0, (order, err)


def test_energy_conserved_without_damping():
    undamped = CAR.replace(c1=jnp.asarray(0.0), c2=jnp.asarray(0.0), c3=jnp.asarray(0.0))
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[12].set(0.3)
    tr = js.simulate(undamped, js.controllers.passive(), jnp.zeros((3001, 4)), 5e-4, x0=x0)
    E = js.model.energy(undamped, js.CarState.from_vector(tr.x.T), 0.0)
    drift = float(jnp.max(jnp.abs(E - E[0])) / E[0])
    assert drift < 1e-6, drift


def test_energy_conserved_without_damping_while_wheels_fly():
    """One-sided tyre: wheels launched at 2-3 m/s leave the road (46 % of the time) and land again;
    the energy with the contact's potential (preload work in flight) stays constant up to the
    contact smoothing (measured 7.5e-5, the same at dt = 0.5, 0.25 and 0.1 ms)."""
    undamped = CAR.replace(c1=jnp.asarray(0.0), c2=jnp.asarray(0.0), c3=jnp.asarray(0.0), tyre_liftoff=True)
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[10].set(3.0).at[12].set(2.0)
    tr = js.simulate(undamped, js.controllers.passive(), jnp.zeros((3001, 4)), 5e-4, x0=x0)
    assert float(js.metrics.summary(tr, undamped)["tyre_liftoff_fraction"]) > 0.3
    E = js.model.energy(undamped, js.CarState.from_vector(tr.x.T), 0.0)
    drift = float(jnp.max(jnp.abs(E - E[0])) / E[0])
    assert drift < 2e-4, drift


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


def test_energy_never_increases_with_damping():
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[12].set(0.3)
    tr = js.simulate(CAR, js.controllers.passive(), jnp.zeros((3001, 4)), 1e-3, x0=x0)
    E = np.asarray(js.model.energy(CAR, js.CarState.from_vector(tr.x.T), 0.0))
    assert E[-1] < 0.05 * E[0]
    assert np.all(np.diff(E) <= 1e-9 * E[0]), np.max(np.diff(E))


def test_leading_batch_axes_equal_loop_and_vmap():
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    qs = jnp.stack([rough(k, 501) for k in keys])
    ctrl = js.controllers.skyhook(2500.0)
    batched = js.simulate(CAR, ctrl, qs, 1e-3)
    vm = jax.vmap(lambda q: js.simulate(CAR, ctrl, q, 1e-3))(qs)
    for i in range(3):
        one = js.simulate(CAR, ctrl, qs[i], 1e-3)
        np.testing.assert_allclose(batched.x[i], one.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(batched.body_accel[i], one.body_accel, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(vm.body_accel[i], one.body_accel, rtol=1e-12, atol=1e-12)


def test_batched_parameter_leaves_equal_loop():
    q = rough(jax.random.PRNGKey(1), 401)
    masses = jnp.array([1300.0, 1600.0, 1900.0])
    c_sky = jnp.array([[1000.0], [4000.0]])        # (2, 1) broadcasts against the masses (3,)
    tr = js.simulate(CAR.replace(m=masses), js.controllers.skyhook(c_sky), q, 1e-3)
    assert tr.x.shape == (2, 3, 401, 14)
    for i in range(2):
        for j in range(3):
            one = js.simulate(CAR.replace(m=masses[j]), js.controllers.skyhook(c_sky[i, 0]), q, 1e-3)
            np.testing.assert_allclose(tr.body_accel[i, j], one.body_accel, rtol=1e-11, atol=1e-12)
    # a batched geometry leaf takes the per-car matrix path
    wheelbase = jnp.array([1.2, 1.4])
    tr = js.simulate(CAR.replace(a=wheelbase), js.controllers.passive(), q, 1e-3)
    one = js.simulate(CAR.replace(a=wheelbase[1]), js.controllers.passive(), q, 1e-3)
    np.testing.assert_allclose(tr.suspension_deflection[1], one.suspension_deflection, rtol=1e-11, atol=1e-14)


def test_vmap_over_vehicle_leaf_with_in_axes_pytree():
    q = rough(jax.random.PRNGKey(2), 301)
    ks = jnp.array([12000.0, 16000.0])
    axes = jax.tree_util.tree_map(lambda _: None, CAR).replace(ks=0)
    out = jax.vmap(lambda p: js.simulate(p, js.controllers.passive(), q, 1e-3).body_accel,
                   in_axes=(axes,))(CAR.replace(ks=ks))
    for i in range(2):
        ref = js.simulate(CAR.replace(ks=ks[i]), js.controllers.passive(), q, 1e-3).body_accel
        np.testing.assert_allclose(out[i], ref, rtol=1e-11, atol=1e-12)


def test_jit_matches_eager_and_same_input_same_result():
    q = rough(jax.random.PRNGKey(3), 301)
    f = jax.jit(lambda q: js.simulate(CAR, js.controllers.skyhook(3000.0, ideal=True), q, 1e-3).x)
    a, b = f(q), js.simulate(CAR, js.controllers.skyhook(3000.0, ideal=True), q, 1e-3).x
    np.testing.assert_array_equal(np.asarray(a), np.asarray(f(q)))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def test_float32_and_float64_both_run():
    q = bump_left(1001, 1e-3)
    t64 = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3)
    t32 = js.simulate(CAR, js.controllers.skyhook(3000.0), q.astype(np.float32), 1e-3)
    assert t64.x.dtype == jnp.float64 and t32.x.dtype == jnp.float32
    assert t32.body_accel.dtype == jnp.float32
    peak = float(jnp.max(jnp.abs(t64.body_accel[:, 0])))
    assert float(jnp.max(jnp.abs(t32.body_accel[:, 0] - t64.body_accel[:, 0]))) < 1e-4 * peak


def test_control_period_zero_order_hold():
    q = bump_left(1001, 1e-3)
    tr = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3, control_dt=5e-3)
    u = np.asarray(tr.u[:-1, 0]).reshape(200, 5)
    assert np.all(u == u[:, :1])                    # held over each period
    assert np.any(np.abs(np.diff(u[:, 0])) > 0)     # and updated between periods
    fast = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3)
    np.testing.assert_allclose(tr.body_accel, fast.body_accel, atol=0.05 * float(jnp.max(jnp.abs(fast.body_accel))))


def test_checkpointing_changes_nothing():
    q = bump_left(1201, 1e-3)
    loss = lambda c, ck: jnp.mean(js.simulate(CAR, js.controllers.skyhook(c), q, 1e-3,  # noqa: E731
                                              checkpoint_every=ck).body_accel ** 2)
    plain, chunked = jax.value_and_grad(loss)(2000.0, None), jax.value_and_grad(loss)(2000.0, 70)
    np.testing.assert_allclose(plain[0], chunked[0], rtol=1e-13)
    np.testing.assert_allclose(plain[1], chunked[1], rtol=1e-10)


def _comfort(p, c, q):
    tr = js.simulate(p, js.controllers.skyhook(c), q, 1e-3)
    return jnp.mean(tr.body_accel[:, 0] ** 2) + jnp.mean(tr.body_accel[:, 1] ** 2)


def test_gradient_matches_finite_differences():
    q = bump_left(1501, 1e-3)
    f_c = lambda c: _comfort(CAR, c, q)  # noqa: E731
    g = jax.grad(f_c)(2500.0)
    h = 2500.0 * 5e-6
    fd = (f_c(2500.0 + h) - f_c(2500.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4)

    f_k = lambda ks: _comfort(CAR.replace(ks=ks), 2500.0, q)  # noqa: E731
    g = jax.grad(f_k)(14000.0)
    h = 14000.0 * 5e-6
    fd = (f_k(14000.0 + h) - f_k(14000.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_gradient_finite_from_rest_and_vmap_grad_equals_loop():
    q = bump_left(801, 1e-3, start=3.0)           # the car rests 0.3 s before the bump
    g = jax.grad(lambda p: _comfort(p, 2000.0, q))(CAR)
    assert all(np.isfinite(v) for v in jax.tree_util.tree_leaves(g))
    cs = jnp.array([1000.0, 2000.0, 3000.0])
    vg = jax.vmap(jax.grad(lambda c: _comfort(CAR, c, q)))(cs)
    loop = jnp.stack([jax.grad(lambda c: _comfort(CAR, c, q))(c) for c in cs])
    np.testing.assert_allclose(vg, loop, rtol=1e-10)


def test_actuator_limit_saturates():
    q = bump_left(1001, 1e-3, height=0.08)
    tr = js.simulate(CAR, js.controllers.skyhook(20000.0, u_max=300.0), q, 1e-3)
    assert float(jnp.max(jnp.abs(tr.u))) == pytest.approx(300.0)


def test_library_jit_compiles_float64_without_ynn_fusions_and_float32_with_xla_defaults():
    """``jaxsusp._compile.jit``: float64 arguments get the CPU options (no YNNPACK fusions, which
    are slow in float64), float32 ones XLA's defaults; both give the same numbers to rounding."""
    import re

    from jaxsusp import _compile

    def f(w, mu):
        return jnp.sum(w * mu, axis=1) @ jnp.ones((w.shape[-1], 4), w.dtype)

    def kinds(jitted, *args):       # the custom fusion kinds in the compiled program
        return set(re.findall(r'"kind":"(__\w+)"', jitted.lower(*args).compile().as_text()))

    g = _compile.jit(f)
    w = jnp.linspace(0.0, 1.0, 3 * 25 * 8).reshape(3, 25, 8)
    if _compile._float64_options() is None:
        pytest.skip("this backend or jaxlib does not take the float64 CPU options")
    if "__ynn_fusion" not in kinds(jax.jit(f), w, w):
        pytest.skip("this jaxlib makes no YNN fusions by default: nothing to switch off")
    assert "__ynn_fusion" not in kinds(g, w, w)
    w32 = w.astype(jnp.float32)
    assert kinds(g, w32, w32) == kinds(jax.jit(f), w32, w32)    # float32: exactly what plain jax.jit compiles
    np.testing.assert_allclose(g(w, w), f(w, w), rtol=1e-14)
    np.testing.assert_allclose(g(w32, w32), f(w32, w32), rtol=1e-6)


_SHARDED_PSMC = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jaxsusp as js
assert len(jax.devices()) == 2
car = js.VehicleParams.paper()
keys = jax.random.split(jax.random.PRNGKey(0), 4)
q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 0.5, 1e-3))(keys)
m = js.simulate_metrics(car, js.controllers.psmc(car), q, 1e-3)
print(json.dumps([float(v) for v in m["heave_acc_rms"]]))
"""


def test_psmc_on_as_many_roads_as_its_design_matrix_has_columns_shards_correctly():
    """Regression: with 4 roads on 2 devices the batch sharding once split PSMC's (3, 4) attitude
    matrix (computed once by prepare(), no batch axis) as if its 4 columns were the 4 cars."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", _SHARDED_PSMC], env=env, check=True, timeout=300,
                         capture_output=True, text=True).stdout
    two_devices = json.loads(out.strip().splitlines()[-1])
    car = js.VehicleParams.paper()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 0.5, 1e-3))(keys)
    one_device = js.simulate_metrics(car, js.controllers.psmc(car), q, 1e-3)["heave_acc_rms"]
    np.testing.assert_allclose(two_devices, np.asarray(one_device), rtol=1e-12)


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


# --------------------------------------------------------------------------------------------
# Input validation: a clear error naming the parameter, before anything compiles
# --------------------------------------------------------------------------------------------

Q11 = jnp.zeros((11, 4))
PASSIVE = js.controllers.passive()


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
    with pytest.raises(TypeError, match=r"controller = None must be a jaxsusp controller .*passive\(\)"):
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


def test_trajectory_and_summary_help_give_shapes_order_units_and_the_tyre():
    import pydoc

    from jaxsusp import metrics

    text = " ".join(pydoc.render_doc(js.Trajectory, renderer=pydoc.plaintext).split()).replace(" | ", " ")
    for field, expect in (("body_accel", "(..., N, 3) body accelerations: heave [m/s^2], pitch [rad/s^2], roll"),
                          ("suspension_deflection", "(..., N, 4) z_i - zu_i [m] (FL, FR, RL, RR)"),
                          ("suspension_velocity", "(..., N, 4) dz_i - dzu_i [m/s] (FL, FR, RL, RR)"),
                          ("tyre_deflection", "(..., N, 4) zu_i - q_i [m] (FL, FR, RL, RR)"),
                          ("u", "(..., N, 4) actuator forces U_1..U_4 [N] acting on the car at ``t[k]`` (FL, FR, RL, RR)"),
                          ("command", "(..., N, 4) the controller's force commands [N]"),
                          ("q", "(..., N, 4) road heights under the wheels q_1..q_4 [m]"),
                          ("x", "(..., N, 14) state in the order of article eq 9: heave z [m]")):
        assert f"{field}: {expect}" in text, field
    assert "1 front-left, 2 front-right, 3 rear-left, 4 rear-right" in text
    doc = " ".join(metrics.summary.__doc__.split())
    assert "unphysical" not in doc and "tyre_liftoff=True)`` it is the share of the time a wheel is in the air" in doc


@pytest.mark.parametrize("tau", [None, 0.01])
def test_a_run_in_segments_equals_the_run_in_one_piece(tau):
    # PSMC with a clock (its sigma statistics from 0.3 s, the split at 0.4 s) on two roads, with and
    # without an actuator lag: the car, the controller's state, the delivered force and the time
    car = CAR if tau is None else CAR.replace(actuator_tau=jnp.asarray(tau))
    ctl = js.controllers.psmc(car, stats_after=0.3)
    q = jnp.stack([rough(jax.random.PRNGKey(i), 1001, scale=0.02) for i in range(2)])
    whole = js.simulate(car, ctl, q, 1e-3)
    first = js.simulate(car, ctl, q[:, :401], 1e-3)
    rest = js.simulate(car, ctl, q[:, 400:], 1e-3, continue_from=first)
    np.testing.assert_allclose(rest.t, whole.t[400:], rtol=1e-12)
    for name in ("x", "u", "command", "body_accel"):
        np.testing.assert_allclose(getattr(rest, name), getattr(whole, name)[:, 400:], rtol=1e-12, atol=1e-12,
                                   err_msg=name)
    for a, b in zip(jax.tree_util.tree_leaves(rest.controller_state), jax.tree_util.tree_leaves(whole.controller_state)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    assert float(jnp.max(jnp.abs(first.u))) > 100.0           # the controller was doing something


def test_continue_from_is_checked_before_compiling():
    q = jnp.zeros((2, 11, 4))
    first = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3)
    with pytest.raises(ValueError, match="give x0 or continue_from, not both"):
        js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3, x0=jnp.zeros(14), continue_from=first)
    with pytest.raises(ValueError, match=r"continue_from has dt = 0\.001 s and this run 0\.0005 s; allowed: the same dt"):
        js.simulate(CAR, js.controllers.skyhook(3000.0), q, 5e-4, continue_from=first)
    with pytest.raises(ValueError, match=r"continue_from has batch shape \(2,\) and this run \(3, 2\); allowed: the "):
        js.simulate(CAR, js.controllers.skyhook(3000.0), jnp.zeros((3, 2, 11, 4)), 1e-3, continue_from=first)
    with pytest.raises(ValueError, match="continue_from's controller state is that of another controller"):
        js.simulate(CAR, js.controllers.psmc(CAR), q, 1e-3, continue_from=first)
    with pytest.raises(TypeError, match="continue_from is a dict; allowed: a Trajectory"):
        js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3, continue_from={})
