"""The scan rollout (jaxsusp.engine.scan): rest, symmetry, RK4's order, energy, the control period's hold,
checkpointing, gradients against finite differences, the actuator limit."""

import functools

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


# the order tests share one batch of two cars (smooth: no sqrt/abs damper terms; the full model)
# at three steps: the order is estimated by Richardson from x(h) - x(h/2) and x(h/2) - x(h/4)
# (no fourth, finer reference run), and each step is one compiled program for both tests
ORDER_DTS = (1e-3, 5e-4, 2.5e-4)


@pytest.fixture(scope="module")
def final_states():
    """Final states (3 steps, 2 cars, 14). The road is piecewise linear on the coarsest grid: every
    finer grid represents it exactly, so the ODE is the same for all dt."""
    cars = CAR.replace(c2=jnp.array([0.0, float(CAR.c2)]), c3=jnp.array([0.0, float(CAR.c3)]))
    x0 = jnp.zeros(14).at[0].set(0.02).at[3].set(0.01).at[8].set(0.1)
    T_end, coarse = 1.0, 4e-3
    t_c = np.arange(int(round(T_end / coarse)) + 1) * coarse
    q_c = np.cumsum(np.random.default_rng(0).normal(size=(t_c.size, 4)), 0) * 2e-3

    def run(dt):
        t = np.arange(int(round(T_end / dt)) + 1) * dt
        q = np.stack([np.interp(t, t_c, q_c[:, i]) for i in range(4)], -1)
        return np.asarray(js.simulate(cars, js.controllers.passive(), q, dt, x0=x0).x[:, -1])

    return np.stack([run(dt) for dt in ORDER_DTS])            # (3, 2, 14)


def _richardson(x):
    """The successive differences |x(h) - x(h/2)|, |x(h/2) - x(h/4)| (max over the state) and the
    observed order log2 of their ratio."""
    d = np.max(np.abs(np.diff(x, axis=0)), axis=-1)
    return d, float(np.log2(d[0] / d[1]))


@pytest.mark.slow
def test_rk4_order_four_on_smooth_model(final_states):
    d, order = _richardson(final_states[:, 0])
    assert abs(order - 4.0) < 0.3, (order, d)


@pytest.mark.slow
def test_full_model_converges(final_states):
    d, order = _richardson(final_states[:, 1])
    assert d[1] < d[0], d
    assert order > 1.0, (order, d)


ENERGY_X0 = jnp.zeros(14).at[0].set(0.03).at[1].set(0.01).at[2].set(-0.01).at[4].set(0.01).at[12].set(0.3)
UNDAMPED = CAR.replace(c1=jnp.asarray(0.0), c2=jnp.asarray(0.0), c3=jnp.asarray(0.0))


@pytest.fixture(scope="module")
def energies():
    """The energy along 3 s from ENERGY_X0 on a flat road of the undamped car and of the paper's car,
    one batch of the two (one program), dt = 0.5 ms."""
    cars = CAR.replace(**{k: jnp.array([0.0, float(getattr(CAR, k))]) for k in ("c1", "c2", "c3")})
    tr = js.simulate(cars, js.controllers.passive(), jnp.zeros((6001, 4)), 5e-4, x0=ENERGY_X0)
    return [np.asarray(js.model.energy(car, js.CarState.from_vector(tr.x[i].T), 0.0))
            for i, car in enumerate((UNDAMPED, CAR))]


@pytest.mark.slow
def test_energy_conserved_without_damping(energies):
    E = energies[0]
    drift = float(np.max(np.abs(E - E[0])) / E[0])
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


def test_energy_never_increases_with_damping(energies):
    E = energies[1]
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


# the gradient tests share one road (the car rests 0.3 s before a bump under the left wheels) and
# two compiled programs: the comfort loss and its gradient with respect to the whole car and c_sky,
# and the loss and d/d c_sky vmapped over three c_sky (the checkpointed run is its one other program)
GRAD_Q = jnp.asarray(bump_left(1501, 1e-3, start=3.0))


def _comfort(p, c, q, checkpoint_every=None):
    tr = js.simulate(p, js.controllers.skyhook(c), q, 1e-3, checkpoint_every=checkpoint_every)
    return jnp.mean(tr.body_accel[:, 0] ** 2) + jnp.mean(tr.body_accel[:, 1] ** 2)


_comfort_and_grad = jax.jit(jax.value_and_grad(_comfort, argnums=(0, 1)))


@functools.partial(jax.jit, static_argnames="checkpoint_every")
def _comfort_and_grad_c(cs, checkpoint_every=None):
    """The loss and d/d c_sky for a batch of c_sky values (vmap)."""
    return jax.vmap(jax.value_and_grad(lambda c: _comfort(CAR, c, GRAD_Q, checkpoint_every)))(cs)


CS = jnp.array([1000.0, 2000.0, 3000.0])


@pytest.mark.slow
def test_checkpointing_changes_nothing():
    plain = _comfort_and_grad_c(CS)
    chunked = _comfort_and_grad_c(CS, checkpoint_every=70)
    np.testing.assert_allclose(plain[0], chunked[0], rtol=1e-13)
    np.testing.assert_allclose(plain[1], chunked[1], rtol=1e-10)


@pytest.mark.slow
def test_gradient_matches_finite_differences():
    """d/d c_sky and d/d ks against central differences of the loss (the same program's values)."""
    c, ks = 2500.0, 14000.0
    at = lambda c, ks: _comfort_and_grad(CAR.replace(ks=jnp.asarray(ks)), jnp.asarray(c), GRAD_Q)  # noqa: E731
    _, (g_car, g_c) = at(c, ks)
    h = c * 5e-6
    fd = (at(c + h, ks)[0] - at(c - h, ks)[0]) / (2 * h)
    np.testing.assert_allclose(g_c, fd, rtol=1e-4)
    h = ks * 5e-6
    fd = (at(c, ks + h)[0] - at(c, ks - h)[0]) / (2 * h)
    np.testing.assert_allclose(g_car.ks, fd, rtol=1e-4)


@pytest.mark.slow
def test_gradient_finite_from_rest_and_vmap_grad_equals_loop():
    _, (g, _) = _comfort_and_grad(CAR, jnp.asarray(2000.0), GRAD_Q)
    assert all(np.isfinite(v) for v in jax.tree_util.tree_leaves(g))
    vg = _comfort_and_grad_c(CS)[1]
    loop = jnp.stack([_comfort_and_grad(CAR, jnp.asarray(float(c)), GRAD_Q)[1][1] for c in CS])
    np.testing.assert_allclose(vg, loop, rtol=1e-10)


@pytest.mark.slow
def test_actuator_limit_saturates():
    q = bump_left(1001, 1e-3, height=0.08)
    tr = js.simulate(CAR, js.controllers.skyhook(20000.0, u_max=300.0), q, 1e-3)
    assert float(jnp.max(jnp.abs(tr.u))) == pytest.approx(300.0)
