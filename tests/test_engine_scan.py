"""The scan rollout (jaxsusp.engine.scan): rest, symmetry, RK4's order, energy, the control period's hold,
checkpointing, gradients against finite differences, the actuator limit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, bump_left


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


@pytest.mark.slow
def test_rk4_order_four_on_smooth_model():
    smooth = CAR.replace(c2=jnp.asarray(0.0), c3=jnp.asarray(0.0))
    dts = np.array([2e-3, 1e-3, 5e-4, 2.5e-4])
    x0 = jnp.zeros(14).at[0].set(0.02).at[3].set(0.01).at[8].set(0.1)
    err = _final_state_error(smooth, dts, 1.25e-4 / 2, 1.0, x0)
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    assert abs(order - 4.0) < 0.3, (order, err)


@pytest.mark.slow
def test_full_model_converges():
    dts = np.array([1e-3, 5e-4, 2.5e-4, 1.25e-4])
    x0 = jnp.zeros(14).at[0].set(0.02).at[3].set(0.01).at[8].set(0.1)
    err = _final_state_error(CAR, dts, 1.25e-4 / 4, 1.0, x0)
    assert np.all(np.diff(err) < 0), err
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    assert order > 1.0, (order, err)


@pytest.mark.slow
def test_energy_conserved_without_damping():
    undamped = CAR.replace(c1=jnp.asarray(0.0), c2=jnp.asarray(0.0), c3=jnp.asarray(0.0))
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[12].set(0.3)
    tr = js.simulate(undamped, js.controllers.passive(), jnp.zeros((3001, 4)), 5e-4, x0=x0)
    E = js.model.energy(undamped, js.CarState.from_vector(tr.x.T), 0.0)
    drift = float(jnp.max(jnp.abs(E - E[0])) / E[0])
    assert drift < 1e-6, drift


@pytest.mark.slow
def test_energy_conserved_without_damping_while_wheels_fly():
    """One-sided tyre: wheels launched at 2-3 m/s leave the road (46 % of the time) and land again;
    the energy with the contact's potential (preload work in flight) stays constant up to the
    contact smoothing (a drift that does not shrink with dt)."""
    undamped = CAR.replace(c1=jnp.asarray(0.0), c2=jnp.asarray(0.0), c3=jnp.asarray(0.0), tyre_liftoff=True)
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[10].set(3.0).at[12].set(2.0)
    tr = js.simulate(undamped, js.controllers.passive(), jnp.zeros((3001, 4)), 5e-4, x0=x0)
    assert float(js.metrics.summary(tr, undamped)["tyre_liftoff_fraction"]) > 0.3
    E = js.model.energy(undamped, js.CarState.from_vector(tr.x.T), 0.0)
    drift = float(jnp.max(jnp.abs(E - E[0])) / E[0])
    assert drift < 2e-4, drift


def test_energy_never_increases_with_damping():
    x0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[12].set(0.3)
    tr = js.simulate(CAR, js.controllers.passive(), jnp.zeros((3001, 4)), 1e-3, x0=x0)
    E = np.asarray(js.model.energy(CAR, js.CarState.from_vector(tr.x.T), 0.0))
    assert E[-1] < 0.05 * E[0]
    assert np.all(np.diff(E) <= 1e-9 * E[0]), np.max(np.diff(E))


@pytest.mark.slow
def test_control_period_zero_order_hold():
    q = bump_left(1001, 1e-3)
    tr = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3, control_dt=5e-3)
    u = np.asarray(tr.u[:-1, 0]).reshape(200, 5)
    assert np.all(u == u[:, :1])                    # held over each period
    assert np.any(np.abs(np.diff(u[:, 0])) > 0)     # and updated between periods
    fast = js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3)
    np.testing.assert_allclose(tr.body_accel, fast.body_accel, atol=0.05 * float(jnp.max(jnp.abs(fast.body_accel))))


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_gradient_finite_from_rest_and_vmap_grad_equals_loop():
    q = bump_left(801, 1e-3, start=3.0)           # the car rests 0.3 s before the bump
    g = jax.grad(lambda p: _comfort(p, 2000.0, q))(CAR)
    assert all(np.isfinite(v) for v in jax.tree_util.tree_leaves(g))
    cs = jnp.array([1000.0, 2000.0, 3000.0])
    vg = jax.vmap(jax.grad(lambda c: _comfort(CAR, c, q)))(cs)
    loop = jnp.stack([jax.grad(lambda c: _comfort(CAR, c, q))(c) for c in cs])
    np.testing.assert_allclose(vg, loop, rtol=1e-10)


@pytest.mark.slow
def test_actuator_limit_saturates():
    q = bump_left(1001, 1e-3, height=0.08)
    tr = js.simulate(CAR, js.controllers.skyhook(20000.0, u_max=300.0), q, 1e-3)
    assert float(jnp.max(jnp.abs(tr.u))) == pytest.approx(300.0)
