"""The JAX model against an independent scipy solve_ivp of the same equations (tests/reference_model.py)."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxsusp as js
import reference_model as ref

CAR = js.VehicleParams.paper()
DT, T_END = 1e-3, 1.5
# bump entry/exit times of front and rear wheels fall on samples (0.2, 0.4, 0.51, 0.71 s)
Q_FN = ref.half_sine_bump_left(height=0.05, length=2.0, speed=10.0, start=2.0)
T = np.arange(int(round(T_END / DT)) + 1) * DT


def solve_zoh(u_law):
    """Reference for a sampled controller: u_law(x_k) held over each step (what the engine does),
    every interval integrated by solve_ivp (DOP853, rtol 1e-10)."""
    x = np.zeros(14)
    xs, xdots = [x], []
    for k in range(T.size - 1):
        u = u_law(x)
        sol = solve_ivp(lambda t, y: ref.rhs(t, y, ref.PAPER, lambda t, y: u, Q_FN), (T[k], T[k + 1]), x,
                        method="DOP853", rtol=1e-10, atol=1e-12)
        xdots.append(ref.rhs(T[k], x, ref.PAPER, lambda t, y: u, Q_FN))
        x = sol.y[:, -1]
        xs.append(x)
    xdots.append(ref.rhs(T[-1], x, ref.PAPER, lambda t, y: u, Q_FN))
    return np.array(xs), np.array(xdots)


def _compare(tr, x_ref, xdot_ref, rel=1e-3):
    acc_ref = xdot_ref[:, 7:10]
    peak = np.max(np.abs(acc_ref), axis=0)
    err = np.max(np.abs(np.asarray(tr.body_accel) - acc_ref), axis=0)
    assert np.all(err < rel * peak), err / peak
    assert peak[2] > 0.1            # the bump on the left wheels rolls the car
    # and after the bump (the rear wheels leave it at 0.71 s) the states agree (within 0.1% of the bump)
    np.testing.assert_allclose(np.asarray(tr.x)[-1, :7], x_ref[-1, :7], atol=5e-5)


def test_passive_body_accelerations_match_solve_ivp_on_left_bump():
    x_ref, xdot_ref = ref.solve(ref.PAPER, Q_FN, None, T)
    _compare(js.simulate(CAR, js.controllers.passive(), Q_FN(T), DT), x_ref, xdot_ref)


def test_anti_roll_bars_match_solve_ivp_on_left_bump():
    """Front and rear anti-roll bars (different) on the left-only bump, which rolls the car: the JAX
    model's bar forces against the reference's torsion bars (tests/reference_model.py). The passive
    test's road and compiled program (the bars are leaves like any other)."""
    bars = dict(arb_front=20000.0, arb_rear=8000.0)
    x_ref, xdot_ref = ref.solve(dict(ref.PAPER, **bars), Q_FN, None, T)
    car = CAR.replace(**{k: jnp.asarray(v) for k, v in bars.items()})
    _compare(js.simulate(car, js.controllers.passive(), Q_FN(T), DT), x_ref, xdot_ref)
    # and the bars matter: the car without them rolls otherwise, by a quarter of the peak
    none = js.simulate(CAR, js.controllers.passive(), Q_FN(T), DT)
    roll_peak = np.max(np.abs(xdot_ref[:, 9]))
    assert np.max(np.abs(np.asarray(none.body_accel)[:, 2] - xdot_ref[:, 9])) > 0.1 * roll_peak


@pytest.mark.slow
@pytest.mark.parametrize("ideal", [False, True])
def test_skyhook_matches_solve_ivp_with_sampled_control(ideal):
    law = (ref.skyhook_ideal if ideal else ref.skyhook_addon)(3000.0, ref.PAPER)
    x_ref, xdot_ref = solve_zoh(lambda x: law(0.0, x))
    tr = js.simulate(CAR, js.controllers.skyhook(3000.0, ideal=ideal), Q_FN(T), DT)
    # the ideal form cancels c1, so the regularised sqrt damper (VehicleParams.damper_eps) carries
    # more of the force near v = 0 while the peak halves: measured 1.7e-3 of the peak (add-on 4e-4)
    _compare(tr, x_ref, xdot_ref, rel=2.5e-3 if ideal else 1e-3)
    u_ref = np.array([law(0.0, x) for x in x_ref])
    np.testing.assert_allclose(np.asarray(tr.u), u_ref, atol=1e-3 * np.max(np.abs(u_ref)))


@pytest.mark.slow
def test_one_sided_tyre_matches_solve_ivp_when_the_wheels_fly():
    """An 8 cm, 0.5 m bump under the left wheels at 20 m/s throws them off the road for ~5 % of
    the run. The one-sided tyre (VehicleParams.tyre_liftoff) against the reference's hard contact
    (max(F_s - kt (zu - q), 0)): 2.9e-3 of the peak body acceleration at dt = 1 ms (1.7e-3 at
    0.5 ms); the article's two-sided tyre is 100 % of the peak away."""
    dt, t = 1e-3, np.arange(1201) * 1e-3
    q_fn = ref.half_sine_bump_left(height=0.08, length=0.5, speed=20.0, start=2.0)
    x_ref, xdot_ref = ref.solve(dict(ref.PAPER, tyre_liftoff=True), q_fn, None, t)
    acc_ref = xdot_ref[:, 7:10]
    peak = np.max(np.abs(acc_ref), axis=0)
    one_sided = CAR.replace(tyre_liftoff=True)
    tr = js.simulate(one_sided, js.controllers.passive(), q_fn(t), dt)
    err = np.max(np.abs(np.asarray(tr.body_accel) - acc_ref), axis=0)
    assert np.all(err < 5e-3 * peak), err / peak
    flying = np.asarray(one_sided.kt * (x_ref[:, 3:7] - q_fn(t)) > one_sided.static_wheel_load())
    assert flying[:, 0].mean() > 0.03 and flying[:, 2].mean() > 0.03 and not flying[:, [1, 3]].any()
    assert float(js.metrics.summary(tr, one_sided)["tyre_liftoff_fraction"]) == pytest.approx(
        flying.mean(axis=0).max(), abs=2e-3)
    two_sided = js.simulate(CAR, js.controllers.passive(), q_fn(t), dt)
    assert np.all(np.max(np.abs(np.asarray(two_sided.body_accel) - acc_ref), axis=0) > 0.5 * peak)
