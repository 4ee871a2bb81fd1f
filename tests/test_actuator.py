"""The first-order actuator (VehicleParams.actuator_tau): exact response, an independent integrator,
convergence, gradients, validation, and its measured effect in closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxsusp as js
import reference_model as ref
from jaxsusp._tree import event_ndims, to_batch_last
from jaxsusp.controllers import Controller, param
from jaxsusp.controllers.lqr import lqr_gain
from errors import raises_naming

CAR = js.VehicleParams.paper()
DT = 1e-3


class ConstantForce(Controller):
    """A command that does not depend on the car: U_c = force at every corner."""

    force: jax.Array = param(shape=(4,))
    name = "constant"

    def update(self, state, obs):
        return jnp.broadcast_to(self.force, obs.q.shape), state   # (4, 1): batch-last


@pytest.mark.slow
def test_ideal_actuator_as_none_and_as_zero_are_the_engine_without_lag():
    # the road of the solve_ivp check below: the lagged run (tau a traced zero) is its program
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=2.0)(np.arange(1001) * DT)
    ctl = js.controllers.skyhook(3000.0)
    none = js.simulate(CAR, ctl, q, DT)
    zero = js.simulate(CAR.replace(actuator_tau=0.0), ctl, q, DT)
    assert float(jnp.max(jnp.abs(none.u))) > 50.0                     # the controller acts
    # two programs (tau a traced zero, or no lag state): the same operations, equal to rounding (bitwise
    # at XLA's default LLVM level 3; at the suite's level 1 LLVM contracts a few products differently)
    for field in ("x", "u", "body_accel", "command"):
        np.testing.assert_allclose(getattr(zero, field), getattr(none, field), rtol=1e-12, atol=1e-15)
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_lag_keeps_rk4_fourth_order():
    """A smooth car (no sqrt/abs damper terms), a fixed control period of 2 ms, a piecewise-linear
    road on the coarsest grid (the same ODE on every grid): the force's exact response inside the
    step keeps the error O(dt^4). The order by Richardson from three steps h, h/2, h/4 (each step is
    one compiled program): log2 |x(h) - x(h/2)| / |x(h/2) - x(h/4)|."""
    smooth = CAR.replace(c2=jnp.asarray(0.0), c3=jnp.asarray(0.0), actuator_tau=jnp.asarray(0.008))
    ctl = js.controllers.skyhook(4000.0, ideal=True)
    t_end, control_dt = 0.3, 2e-3
    t_c = np.arange(int(round(t_end / control_dt)) + 1) * control_dt
    q_c = np.cumsum(np.random.default_rng(1).normal(size=(t_c.size, 4)), 0) * 2e-3

    def final_state(dt):
        t = np.arange(int(round(t_end / dt)) + 1) * dt
        q = np.stack([np.interp(t, t_c, q_c[:, i]) for i in range(4)], -1)
        return np.asarray(js.simulate(smooth, ctl, q, dt, control_dt=control_dt).x[-1])

    x = [final_state(dt) for dt in np.array([1.0, 0.5, 0.25]) * control_dt / 2]
    d = [np.max(np.abs(x[0] - x[1])), np.max(np.abs(x[1] - x[2]))]
    order = np.log2(d[0] / d[1])
    assert abs(order - 4.0) < 0.4, (order, d)


@pytest.mark.slow
def test_gradient_with_respect_to_tau_matches_finite_differences():
    q = js.road.iso8608(jax.random.PRNGKey(3), "C", speed=20.0, duration=1.0, dt=DT, dtype=jnp.float64)
    ctl = js.controllers.skyhook(3000.0)

    def loss(tau):
        return js.simulate_metrics(CAR.replace(actuator_tau=tau), ctl, q, DT, weighted=False, bands=())["heave_acc_rms"]

    tau, h = 0.012, 1e-7     # the loss curves strongly in tau: larger steps (1e-5) are 2e-4 off
    # one program: the loss's values at tau +- h (the differences) from the gradient's own program
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    g = float(value_and_grad(jnp.asarray(tau))[1])
    fd = float((value_and_grad(jnp.asarray(tau + h))[0] - value_and_grad(jnp.asarray(tau - h))[0]) / (2 * h))
    assert g != 0.0 and abs(g - fd) < 1e-5 * abs(fd), (g, fd)


@pytest.mark.parametrize("tau, names", [(-0.01, ("actuator_tau", "-0.01")),
                                        (float("nan"), ("actuator_tau", "nan")),
                                        (5e-4, ("actuator_tau", "0.0005", "dt = 0.001"))])
def test_bad_actuator_tau_is_refused_before_compiling(tau, names):
    with raises_naming(ValueError, *names):
        js.simulate(CAR.replace(actuator_tau=tau), js.controllers.skyhook(3000.0), np.zeros((11, 4)), DT)


@pytest.fixture(scope="module")
def closed_loop():
    """The closed-loop tests' roads and passive reference (one road program and one passive program
    for the three): 4 class C roads of 6 s at 20 m/s, metrics after a 2 s warm-up."""
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=20.0, duration=6.0, dt=DT, dtype=jnp.float64))(keys)
    return q, js.simulate_metrics(CAR, js.controllers.passive(), q, DT, warmup=2.0)


@pytest.mark.slow
def test_lag_costs_skyhook_comfort_and_smooths_its_force(closed_loop):
    """Closed loop on the nonlinear car, 4 class C roads at 20 m/s: a 30 ms actuator (5.3 Hz) loses
    most of add-on Skyhook's gain in heave (measured 0.955 -> 0.998 of passive on 8 roads x 6 s;
    0.959 -> 1.000 on these 4), and its force changes more slowly."""
    q, passive = closed_loop
    cars = CAR.replace(actuator_tau=jnp.array([0.0, 0.03])[:, None])        # (2, 1) x 4 roads
    m = js.simulate_metrics(cars, js.controllers.skyhook(3000.0), q, DT, warmup=2.0)
    heave = np.asarray(m["heave_acc_rms"]).mean(-1) / np.asarray(passive["heave_acc_rms"]).mean()
    rate = np.asarray(m["force_rate_rms"]).mean(-1)
    assert heave[0] < 0.97 and heave[1] > heave[0] + 0.02, heave
    assert rate[1] < 0.8 * rate[0], rate


# --- the lag-aware PSMC (its nominal car has an actuator_tau) ------------------------------------------

def test_lag_aware_psmc_gain_is_the_stationary_point_of_the_lagged_prediction():
    """K_a of prepare() minimises J = 1/2 |sigma + int_0^T dsigma|_Q^2 + 1/2 |U_c|_R^2 with the delivered
    force U(s) = U_c + (U0 - U_c) exp(-s/tau) integrated by scipy's quad (not the closed form a)."""
    from scipy.integrate import quad

    from jaxsusp.controllers.psmc import lag_factor

    tau, T = 0.01, 0.03
    car = CAR.replace(actuator_tau=jnp.asarray(tau))
    ctl = js.controllers.psmc(car, T=T, R=np.array([1e-6, 2e-6, 3e-6, 4e-6]))
    K = np.asarray(to_batch_last(ctl, event_ndims(ctl), ()).prepare().gain)       # the engine's design step
    G = -np.asarray(js.model.car_matrices(car).G)
    Q, R = np.asarray(ctl.Q), np.asarray(ctl.R)
    a = quad(lambda s: 1.0 - np.exp(-s / tau), 0.0, T)[0] / T          # the command's share of int U
    np.testing.assert_allclose(float(lag_factor(jnp.asarray(tau), T)), a, rtol=1e-12)
    rng = np.random.default_rng(1)
    s, v, U0 = rng.normal(size=3), rng.normal(size=3), 300.0 * rng.normal(size=4)
    # the law: U_c = -K_a [sigma/T + v + (1 - a) G U0]
    u_law = -K @ (s / T + v + (1.0 - a) * G @ U0)
    grad = (T * a * G).T @ (Q * (s + T * (v + G @ (a * u_law + (1.0 - a) * U0)))) + R * u_law
    scale = np.abs((T * a * G).T @ (Q * s)).max()
    np.testing.assert_allclose(grad / scale, 0.0, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["psmc", "lqr"])
def test_lag_aware_controllers_track_the_delivered_force_exactly(family):
    """The controller runs the lag on its own commands: with the plant's tau its estimate is the
    plant's force (here over control periods of two steps)."""
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=0.2)(np.arange(601) * DT)
    car = CAR.replace(actuator_tau=jnp.asarray(0.004))
    traj = js.simulate(car, getattr(js.controllers, family)(car), q, DT, control_dt=2 * DT)
    assert float(jnp.max(jnp.abs(traj.u))) > 100.0
    force = traj.controller_state.force if family == "psmc" else traj.controller_state
    np.testing.assert_allclose(np.asarray(force).reshape(4), np.asarray(traj.u[-1]), rtol=1e-12, atol=1e-9)


@pytest.mark.slow
def test_psmc_with_an_ideal_model_actuator_is_the_article_law():
    """model.actuator_tau = 0 (a = 1, no persisting force) gives the unaware law of tau = None bitwise
    (the problem of the tracking test above: the lag-aware run is the same program as its PSMC's)."""
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=0.2)(np.arange(601) * DT)
    car = CAR.replace(actuator_tau=jnp.asarray(0.004))
    none = js.simulate(car, js.controllers.psmc(car, model=car.linear().replace(actuator_tau=None)), q, DT,
                       control_dt=2 * DT)
    zero = js.simulate(car, js.controllers.psmc(car, model=car.linear().replace(actuator_tau=jnp.asarray(0.0))),
                       q, DT, control_dt=2 * DT)
    np.testing.assert_array_equal(none.command, zero.command)
    np.testing.assert_array_equal(none.x, zero.x)


@pytest.mark.slow
def test_lag_aware_psmc_rides_better_than_the_article_law_on_slow_actuators(closed_loop):
    """Closed loop, nonlinear car, 20 ms actuators (8 Hz), 4 class C roads at 20 m/s: the article's law,
    which assumes its command is delivered, rides worse than passive in heave (measured 1.7x on
    16 roads x 8 s); predicting the lag brings it back below passive (0.97) and halves roll."""
    q, passive = closed_loop
    car = CAR.replace(actuator_tau=jnp.asarray(0.02))
    unaware = js.controllers.psmc(car, model=car.linear().replace(actuator_tau=None))
    m = {name: js.simulate_metrics(car, c, q, DT, warmup=2.0)
         for name, c in (("unaware", unaware), ("aware", js.controllers.psmc(car)))}
    ratio = {name: {k: float(np.mean(m[name][k]) / np.mean(passive[k]))
                    for k in ("heave_acc_wk_rms", "roll_acc_we_rms")} for name in m}
    print(ratio)
    assert ratio["unaware"]["heave_acc_wk_rms"] > 1.2 and ratio["aware"]["heave_acc_wk_rms"] < 1.05, ratio
    assert ratio["aware"]["roll_acc_we_rms"] < 0.7 * ratio["unaware"]["roll_acc_we_rms"], ratio
    assert not np.any(np.asarray(m["aware"]["diverged"]))


@pytest.mark.slow
def test_lag_aware_psmc_gradient_matches_finite_differences():
    """d(heave RMS)/d(T) and d/d(model tau) through the lag-aware prediction, against central differences."""
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=0.1)(np.arange(301) * DT)
    car = CAR.replace(actuator_tau=jnp.asarray(0.01))

    def loss(T, tau_m):
        ctl = js.controllers.psmc(car, T=T, model=car.linear().replace(actuator_tau=tau_m))
        return js.simulate_metrics(car, ctl, q, DT)["heave_acc_rms"]

    T0, tau0 = jnp.asarray(0.03), jnp.asarray(0.01)
    # one program: the differences' values come from the gradient's own program
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    g = value_and_grad(T0, tau0)[1]
    f = lambda *args: value_and_grad(*args)[0]  # noqa: E731
    for i, (h, g_i) in enumerate(((1e-6, g[0]), (1e-7, g[1]))):
        args_p, args_m = [T0, tau0], [T0, tau0]
        args_p[i], args_m[i] = args_p[i] + h, args_m[i] - h
        fd = (f(*args_p) - f(*args_m)) / (2 * h)
        np.testing.assert_allclose(float(g_i), float(fd), rtol=2e-4)


# --- the lag-aware LQR: the 22-state design [x, q, U] ---------------------------------------------------

def _lqr_args(ctl):
    return (ctl.w_acc, ctl.w_defl, ctl.w_tyre, ctl.w_force, ctl.travel, ctl.force_scale, ctl.speed, ctl.f0)


#: lqr_gain compiled, as the engine runs it (inside jit(prepare_controller)): one program per design
#: structure, the ideal (tau None) and the lagged (a tau array), instead of hundreds of eager operations
_lqr_gain = jax.jit(lqr_gain)


@pytest.mark.slow
def test_lagged_lqr_riccati_matches_scipy():
    import scipy.linalg

    from jaxsusp.controllers.lqr import _design_matrices, _lagged_design

    tau = 0.01
    model = CAR.linear().replace(actuator_tau=jnp.asarray(tau))
    ctl = js.controllers.lqr(CAR)
    K = np.asarray(_lqr_gain(model, *_lqr_args(ctl)))
    assert K.shape == (4, 22)
    # the same problem assembled here from the design matrices and solved by scipy
    A, B, C, D = (np.asarray(m) for m in _design_matrices(CAR.linear(), 20.0, 0.01))
    A_lag, B_lag, C_lag = (np.asarray(m) for m in _lagged_design(A, B, C, D, tau))
    scale = np.r_[np.ones(3), np.full(4, 0.08), np.asarray(CAR.static_wheel_load()) / (3.0 * float(CAR.kt))]
    w = np.r_[1.0, 1.0, 1.0, [1.0] * 4, [0.5] * 4] / scale ** 2
    R = np.eye(4) / 3000.0 ** 2
    P = scipy.linalg.solve_continuous_are(A_lag, B_lag, C_lag.T @ (w[:, None] * C_lag), R)
    K_ref = np.linalg.solve(R, B_lag.T @ P)
    np.testing.assert_allclose(K, K_ref, rtol=1e-6, atol=1e-8 * np.abs(K_ref).max())
    assert np.max(np.linalg.eigvals(A_lag - B_lag @ K).real) < 0


@pytest.mark.slow
def test_lagged_lqr_tends_to_the_ideal_design_as_tau_vanishes():
    """Singular perturbation: with U = U_c the 22-state law U_c = -K_x xi - K_U U is the ideal
    U = -(I + K_U)^-1 K_x xi; its distance to the 18-state gain falls like tau (measured 1.3e-1,
    1.3e-2, 1.4e-3 of its largest entry at 1, 0.1, 0.01 ms)."""
    args = _lqr_args(js.controllers.lqr(CAR))
    K0 = np.asarray(_lqr_gain(CAR.linear(), *args))
    err = []
    for tau in (1e-4, 1e-5):
        K = np.asarray(_lqr_gain(CAR.linear().replace(actuator_tau=jnp.asarray(tau)), *args))
        err.append(np.abs(np.linalg.solve(np.eye(4) + K[:, 18:], K[:, :18]) - K0).max() / np.abs(K0).max())
    assert err[1] < 3e-3 and 7.0 < err[0] / err[1] < 13.0, err
    # tau = 0 as a number is the ideal design, with no weight on the tracked force
    K_zero = np.asarray(_lqr_gain(CAR.linear().replace(actuator_tau=jnp.asarray(0.0)), *args))
    np.testing.assert_array_equal(K_zero[:, :18], K0)
    np.testing.assert_array_equal(K_zero[:, 18:], 0.0)


@pytest.mark.slow
def test_lag_aware_lqr_keeps_more_of_its_gain_on_slow_actuators(closed_loop):
    """Closed loop, nonlinear car, 40 ms actuators (4 Hz), 4 class C roads at 20 m/s: the design for
    ideal actuators keeps little of its roll gain (measured 0.72 of passive on 16 roads x 8 s), the
    22-state design most of it (0.56), at about the same tyre load."""
    q, passive = closed_loop
    car = CAR.replace(actuator_tau=jnp.asarray(0.04))
    m = {name: js.simulate_metrics(car, c, q, DT, warmup=2.0) for name, c in
         (("ideal design", js.controllers.lqr(car, model_actuator_tau=None)), ("aware", js.controllers.lqr(car)))}
    ratio = {name: {k: float(np.mean(m[name][k]) / np.mean(passive[k]))
                    for k in ("heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "tyre_load_ratio")}
             for name in m}
    print(ratio)
    for k in ("heave_acc_wk_rms", "pitch_acc_we_rms"):
        assert ratio["aware"][k] < ratio["ideal design"][k] - 0.02, ratio
    assert ratio["aware"]["roll_acc_we_rms"] < 0.85 * ratio["ideal design"]["roll_acc_we_rms"], ratio
    assert ratio["aware"]["tyre_load_ratio"] < 1.15 * ratio["ideal design"]["tyre_load_ratio"], ratio


@pytest.mark.slow
def test_rollout_continues_a_lagged_run_exactly_from_its_state():
    """The engine's controller_state0 and force0: two halves of a lagged PSMC run, the second started
    from the first's car, controller state and delivered force, equal the whole run."""
    from jaxsusp.model import CarState
    from jaxsusp.simulate import rollout

    car = CAR.replace(actuator_tau=jnp.asarray(0.005))
    ctl = js.controllers.psmc(car)
    car_b, ctl_b = (to_batch_last(t, event_ndims(t), ()) for t in (car, ctl))
    ctl_b = ctl_b.prepare()
    q = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=0.05)(np.arange(401) * DT)
    q = jnp.asarray(q)[:, :, None]                                        # (T, 4, 1)
    x0 = CarState.zeros((1,), jnp.float64)
    force = lambda s: s.u  # noqa: E731
    x_all, _, c_all, _, f_all = rollout(car_b, ctl_b, q, DT, x0, observe=force)
    x_h, _, c_h, _, f_h = rollout(car_b, ctl_b, q[:201], DT, x0, observe=force)
    x_2, _, c_2, _, f_2 = rollout(car_b, ctl_b, q[200:], DT, x_h, observe=force, controller_state0=c_h,
                                  force0=f_h[-1])
    assert float(jnp.max(jnp.abs(f_h[-1]))) > 100.0
    np.testing.assert_allclose(f_2, f_all[200:], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(x_2.to_vector(), x_all.to_vector(), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("family", ["psmc", "lqr"])
def test_model_actuator_tau_is_validated_and_defaults_to_the_cars(family):
    factory = getattr(js.controllers, family)
    car = CAR.replace(actuator_tau=jnp.asarray(0.01))
    assert float(factory(car).model.actuator_tau) == 0.01                      # "car": the car's lag
    assert factory(car, model_actuator_tau=None).model.actuator_tau is None    # the ideal-actuator design
    assert float(factory(CAR, model_actuator_tau=0.02).model.actuator_tau) == 0.02
    with raises_naming(ValueError, f"{family}.model_actuator_tau", "-0.01"):
        factory(car, model_actuator_tau=-0.01)
