"""The first-order actuator (VehicleParams.actuator_tau): exact response, an independent integrator,
convergence, gradients, validation, and its measured effect in closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxsusp as js
import reference_model as ref
from jaxsusp._tree import param, pytree_dataclass
from jaxsusp.controllers.base import Controller

CAR = js.VehicleParams.paper()
DT = 1e-3


@pytree_dataclass
class ConstantForce(Controller):
    """A command that does not depend on the car: U_c = force at every corner."""

    force: jax.Array = param(event_ndim=1)
    name = "constant"

    def update(self, state, obs):
        return jnp.broadcast_to(self.force, obs.q.shape), state   # (4, 1): batch-last


def test_ideal_actuator_as_none_and_as_zero_are_the_engine_without_lag():
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=2.0)(np.arange(801) * DT)
    ctl = js.controllers.skyhook(3000.0)
    none = js.simulate(CAR, ctl, q, DT)
    zero = js.simulate(CAR.replace(actuator_tau=0.0), ctl, q, DT)
    assert float(jnp.max(jnp.abs(none.u))) > 50.0                     # the controller acts
    for field in ("x", "u", "body_accel", "command"):
        np.testing.assert_array_equal(getattr(zero, field), getattr(none, field))
    np.testing.assert_array_equal(none.command, none.u)              # ideal: force = command


def test_step_response_is_the_exact_first_order_lag():
    tau, force = 0.02, jnp.array([300.0, -200.0, 100.0, 0.0])
    tr = js.simulate(CAR.replace(actuator_tau=tau), ConstantForce(force), np.zeros((201, 4)), DT)
    t = np.asarray(tr.t)[:, None]
    np.testing.assert_allclose(tr.u, np.asarray(force) * (1.0 - np.exp(-t / tau)), rtol=1e-12, atol=1e-10)
    np.testing.assert_array_equal(tr.command, np.broadcast_to(force, tr.u.shape))
    # and the car feels the delivered force, not the command: the heave acceleration at t = 0 is zero
    assert float(tr.body_accel[0, 0]) == 0.0 and float(jnp.abs(tr.body_accel[5, 0])) > 0.0


def _solve_lagged_zoh(law, tau, q_fn, t):
    """Reference: the car plus four actuator states dU/dt = (U_c - U)/tau as one 18-state ODE,
    U_c = law(x_k) held over each step, every interval integrated by solve_ivp (DOP853)."""
    y = np.zeros(18)
    xs, accs, forces = [], [], []
    for k in range(t.size):
        xs.append(y[:14].copy())
        forces.append(y[14:].copy())
        accs.append(ref.rhs(t[k], y[:14], ref.PAPER, lambda s, x, f=y[14:].copy(): f, q_fn)[7:10])
        if k == t.size - 1:
            break
        u_c = law(0.0, y[:14])

        def rhs(s, yy, u_c=u_c):
            return np.concatenate([ref.rhs(s, yy[:14], ref.PAPER, lambda s_, x_: yy[14:], q_fn), (u_c - yy[14:]) / tau])

        y = solve_ivp(rhs, (t[k], t[k + 1]), y, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
    return np.array(xs), np.array(accs), np.array(forces)


def test_lagged_skyhook_matches_solve_ivp_of_the_augmented_ode():
    tau = 0.015
    t = np.arange(1001) * DT
    q_fn = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=2.0)
    x_ref, acc_ref, f_ref = _solve_lagged_zoh(ref.skyhook_addon(3000.0, ref.PAPER), tau, q_fn, t)
    tr = js.simulate(CAR.replace(actuator_tau=tau), js.controllers.skyhook(3000.0), q_fn(t), DT)
    peak = np.max(np.abs(acc_ref), axis=0)
    err = np.max(np.abs(np.asarray(tr.body_accel) - acc_ref), axis=0)
    # the same tolerance as the ideal actuator's check (tests/test_against_scipy.py): the residual is
    # the regularised square-root damper (VehicleParams.damper_eps), which the reference does not have
    assert np.all(err < 1e-3 * peak), err / peak
    np.testing.assert_allclose(tr.u, f_ref, atol=1e-3 * np.max(np.abs(f_ref)))
    assert np.max(np.abs(f_ref)) > 100.0 and peak[2] > 0.1


def test_lag_keeps_rk4_fourth_order():
    """A smooth car (no sqrt/abs damper terms), a fixed control period of 2 ms, a piecewise-linear
    road on the coarsest grid (the same ODE on every grid): the force's exact response inside the
    step keeps the error O(dt^4)."""
    smooth = CAR.replace(c2=jnp.asarray(0.0), c3=jnp.asarray(0.0), actuator_tau=jnp.asarray(0.008))
    ctl = js.controllers.skyhook(4000.0, ideal=True)
    t_end, control_dt = 0.3, 2e-3
    t_c = np.arange(int(round(t_end / control_dt)) + 1) * control_dt
    q_c = np.cumsum(np.random.default_rng(1).normal(size=(t_c.size, 4)), 0) * 2e-3

    def final_state(dt):
        t = np.arange(int(round(t_end / dt)) + 1) * dt
        q = np.stack([np.interp(t, t_c, q_c[:, i]) for i in range(4)], -1)
        return np.asarray(js.simulate(smooth, ctl, q, dt, control_dt=control_dt).x[-1])

    ref_x = final_state(control_dt / 32)
    dts = np.array([1.0, 0.5, 0.25]) * control_dt / 2
    err = np.array([np.max(np.abs(final_state(dt) - ref_x)) for dt in dts])
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    assert abs(order - 4.0) < 0.4, (order, err)


def test_gradient_with_respect_to_tau_matches_finite_differences():
    q = js.road.iso8608(jax.random.PRNGKey(3), "C", speed=20.0, duration=1.0, dt=DT, dtype=jnp.float64)
    ctl = js.controllers.skyhook(3000.0)

    def loss(tau):
        return js.simulate_metrics(CAR.replace(actuator_tau=tau), ctl, q, DT, weighted=False, bands=())["heave_acc_rms"]

    tau, h = 0.012, 1e-7     # the loss curves strongly in tau: larger steps (1e-5) are 2e-4 off
    g = float(jax.grad(loss)(jnp.asarray(tau)))
    fd = float((loss(jnp.asarray(tau + h)) - loss(jnp.asarray(tau - h))) / (2 * h))
    assert g != 0.0 and abs(g - fd) < 1e-5 * abs(fd), (g, fd)


@pytest.mark.parametrize("tau, message", [(-0.01, "actuator_tau = -0.01 .* must be >= 0"),
                                          (float("nan"), "actuator_tau = nan is not finite"),
                                          (5e-4, "actuator_tau = 0.0005 s is shorter than the time step")])
def test_bad_actuator_tau_is_refused_before_compiling(tau, message):
    with pytest.raises(ValueError, match=message):
        js.simulate(CAR.replace(actuator_tau=tau), js.controllers.skyhook(3000.0), np.zeros((11, 4)), DT)


def test_lag_costs_skyhook_comfort_and_smooths_its_force():
    """Closed loop on the nonlinear car, 4 class C roads at 20 m/s: a 30 ms actuator (5.3 Hz) loses
    most of add-on Skyhook's gain in heave (measured 0.955 -> 0.998 of passive on 8 roads x 6 s),
    and its force changes more slowly."""
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=20.0, duration=5.0, dt=DT, dtype=jnp.float64))(keys)
    cars = CAR.replace(actuator_tau=jnp.array([0.0, 0.03])[:, None])        # (2, 1) x 4 roads
    m = js.simulate_metrics(cars, js.controllers.skyhook(3000.0), q, DT, warmup=1.0)
    passive = js.simulate_metrics(CAR, js.controllers.passive(), q, DT, warmup=1.0)
    heave = np.asarray(m["heave_acc_rms"]).mean(-1) / np.asarray(passive["heave_acc_rms"]).mean()
    rate = np.asarray(m["force_rate_rms"]).mean(-1)
    assert heave[0] < 0.97 and heave[1] > heave[0] + 0.02, heave
    assert rate[1] < 0.8 * rate[0], rate
