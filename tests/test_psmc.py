"""The article's controller in closed loop on the nonlinear car: its claims, adaptation, chattering,
gradients; and the LQR baseline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxsusp as js
from jaxsusp.controllers.lqr import _design_matrices, solve_care
from jaxsusp.controllers.psmc import predictive_gain
from errors import raises_naming

CAR = js.VehicleParams.paper()
DT = 1e-3


@pytest.fixture(scope="module")
def roads():
    keys = jax.random.split(jax.random.PRNGKey(42), 6)
    return jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 12.0, DT))(keys)


def _mean(m, key):
    return float(np.mean(np.asarray(m[key])))


@pytest.mark.slow
def test_psmc_beats_passive_and_skyhook_within_limits(roads):
    passive = js.simulate_metrics(CAR, js.controllers.passive(), roads, DT, warmup=2.0)
    # the note's "article level" Skyhook: the ideal form at c_sky = 5000 N s/m, same force limit
    sky = js.simulate_metrics(CAR, js.controllers.skyhook(5000.0, ideal=True, u_max=3000.0), roads, DT, warmup=2.0)
    ctrl = js.controllers.psmc(CAR)
    psmc = js.simulate_metrics(CAR, ctrl, roads, DT, warmup=2.0)
    for axis in ("heave", "pitch", "roll"):
        k = f"{axis}_acc_rms"
        assert _mean(psmc, k) < 0.6 * _mean(passive, k), axis
        assert _mean(psmc, k) < _mean(sky, k), axis
    assert float(np.max(psmc["susp_defl_peak"])) < 0.08          # the travel limit
    assert float(np.max(psmc["force_peak"])) <= 3000.0 + 1e-9     # the actuator limit
    assert not np.any(np.asarray(psmc["diverged"]))


@pytest.mark.slow
def test_adaptation_reduces_sliding_variable_under_model_error(roads):
    # plant 20% heavier than the controller's model, which also lacks k_n, c_2, c_3
    plant = CAR.replace(m=CAR.m * 1.2)
    q = roads[:4, :8001]

    def rms_sigma(rate):
        tr = js.simulate(plant, js.controllers.psmc(CAR, rate=rate, stats_after=2.0), q, DT)
        return np.asarray(js.controllers.PSMC.rms_sigma(tr.controller_state)), tr

    off, tr_off = rms_sigma(0.0)
    on, tr_on = rms_sigma(60.0)
    # heave sigma, the output the mass error disturbs, averaged over the roads
    reduction = 1 - on[:, 0].mean() / off[:, 0].mean()
    assert reduction > 0.10, reduction
    assert np.all(np.isfinite(on))
    # the weights moved and stayed inside the projection ball ||w_i|| <= M0
    w = np.asarray(tr_on.controller_state.w)
    assert np.max(np.abs(w)) > 0 and np.max(np.linalg.norm(w, axis=-1)) <= 10.0 + 1e-9


def _high_frequency_force_rms(u, fs=1000.0, f_cut=30.0):
    sos = js.metrics.butterworth_sos("highpass", f_cut, fs)
    y = js.metrics._sosfilt(sos, jnp.asarray(u), axis=-2)
    return float(jnp.sqrt(jnp.mean(y[..., 2000:, :] ** 2)))


@pytest.mark.slow
def test_boundary_layer_prevents_chattering(roads):
    q = roads[:2, :6001]
    eta = (1.0, 1.0, 2.0)
    sat = js.simulate(CAR, js.controllers.psmc(CAR, eta=eta), q, DT)
    sign = js.simulate(CAR, js.controllers.psmc(CAR, eta=eta, robust="sign"), q, DT)
    hf_sat, hf_sign = _high_frequency_force_rms(sat.u), _high_frequency_force_rms(sign.u)
    assert hf_sat < 200.0 < hf_sign, (hf_sat, hf_sign)


@pytest.mark.slow
def test_gradients_of_comfort_match_finite_differences():
    q = js.road.iso8608(jax.random.PRNGKey(5), "C", 20.0, 1.5, DT)
    base = js.controllers.psmc(CAR, rate=60.0, u_max=None)

    def comfort(c):
        m = js.simulate_metrics(CAR, c, q, DT, weighted=False, bands=())
        return m["heave_acc_rms"] + m["pitch_acc_rms"]

    # the finite differences take the loss of the gradient's own programs (value_and_grad): the
    # rollout is not compiled a second time for the value alone
    value_and_grad = jax.value_and_grad(comfort)
    grads = value_and_grad(base)[1]
    for name, index, rel in (("k1", (0,), 1e-5), ("Q", (1,), 1e-5), ("R", (2,), 1e-5),
                             ("centres", (0, 1, 3), 1e-4), ("T", (), 1e-5)):
        g = np.asarray(getattr(grads, name))[index]
        x0 = np.asarray(getattr(base, name))
        h = rel * (abs(float(x0[index])) or 1.0)

        def at(delta):
            x = x0.copy()
            x[index] = x[index] + delta
            return float(value_and_grad(base.replace(**{name: jnp.asarray(x)}))[0])

        fd = (at(h) - at(-h)) / (2 * h)
        assert np.isfinite(g), name
        np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-10, err_msg=name)
    # and Skyhook's gain, through the same metric path
    vg = jax.value_and_grad(lambda c: comfort(js.controllers.skyhook(c, ideal=True)))
    f = lambda c: vg(c)[0]  # noqa: E731
    g = float(vg(4000.0)[1])
    fd = (f(4000.0 * (1 + 1e-6)) - f(4000.0 * (1 - 1e-6))) / (2 * 4000.0 * 1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_psmc_gain_is_the_stationary_point_of_the_predictive_cost():
    G = jnp.asarray(-js.model.car_matrices(CAR).G)
    Q, R, T = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.1, 0.2, 0.3, 0.4]), 0.05
    K = jax.jit(predictive_gain)(G, Q, R, T)         # compiled, as in a rollout (eager: ~40 one-op programs)
    rng = np.random.default_rng(0)
    s, v = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))   # sigma, F + Zk - ddy_r
    J = lambda u: 0.5 * jnp.sum(Q * (s + T * (v + G @ u)) ** 2) + 0.5 * jnp.sum(R * u ** 2)  # noqa: E731
    u_opt = -K @ (s / T + v)
    np.testing.assert_allclose(jax.jit(jax.grad(J))(u_opt), 0.0, atol=1e-10)


@pytest.mark.slow
def test_design_models_with_anti_roll_bars_predict_with_them():
    """A controller whose model has anti-roll bars uses them: PSMC's nominal model F_hat adds the bars'
    body accelerations G F_bar, so its first command moves by -K G F_bar (no saturation); LQR's design
    model is the linearisation with the bars (the roll stiffness ks l^2 + k_front + k_rear)."""
    from jaxsusp.controllers import Observation
    from jaxsusp.engine.batching import batch_setup

    bars = CAR.replace(arb_front=jnp.asarray(20000.0), arb_rear=jnp.asarray(8000.0))
    x0 = jnp.zeros(14).at[2].set(0.01).at[3].set(0.002)            # rolled, a wheel up

    @jax.jit
    def first_command(ctrl):
        _, _, c, _, x = batch_setup(CAR, ctrl, jnp.zeros((2, 4)), x0)
        c = c.prepare()
        obs = Observation(jnp.zeros(()), x, jnp.zeros((4, 1)), DT)
        return c.update(c.init(obs), obs)[0][:, 0], c.gain

    u_plain, K = first_command(js.controllers.psmc(CAR, u_max=None))
    u_bars, _ = first_command(js.controllers.psmc(CAR, u_max=None, model=bars.linear()))
    d, _ = js.model.suspension_deflection(bars, js.model.CarState.from_vector(x0))
    dF = js.model.car_matrices(bars).G @ js.model.anti_roll_force(bars, d)
    np.testing.assert_allclose(u_bars - u_plain, -np.asarray(K) @ np.asarray(dF), rtol=1e-9)
    assert np.max(np.abs(np.asarray(u_bars - u_plain))) > 10.0
    A, _, _, _ = _design_matrices(bars.linear(), 20.0, 0.01)
    np.testing.assert_array_equal(A[:14, :14], js.linearize(bars.linear())[0])
    np.testing.assert_allclose(A[9, 2], -(14000.0 * 1.5**2 + 28000.0) / 450.0, rtol=1e-12)


def test_psmc_validation_names_parameter():
    with raises_naming(ValueError, "psmc.T", "-0.1"):
        js.simulate(CAR, js.controllers.psmc(CAR, T=-0.1), jnp.zeros((11, 4)), DT)
    with raises_naming(ValueError, "psmc", "'k2'"):
        js.controllers.psmc(CAR, k2=1.0)
    with raises_naming(ValueError, "psmc.robust", "'tanh'"):
        js.simulate(CAR, js.controllers.psmc(CAR, robust="tanh"), jnp.zeros((11, 4)), DT)


@pytest.mark.slow
def test_lqr_riccati_matches_scipy_and_is_differentiable():
    A, B, C, D = _design_matrices(CAR.linear(), 20.0, 0.01)
    w = np.r_[1.0, 1.0, 1.0, [150.0] * 4, [2.0e4] * 4]
    Q, N = C.T @ (w[:, None] * C), C.T @ (w[:, None] * D)
    R = D.T @ (w[:, None] * D) + np.eye(4) * 1e-9
    P, K = solve_care(A, B, Q, R, N)
    P_ref = scipy.linalg.solve_continuous_are(np.asarray(A), np.asarray(B), np.asarray(Q), np.asarray(R),
                                              s=np.asarray(N))
    np.testing.assert_allclose(P, P_ref, rtol=1e-8, atol=1e-8 * np.abs(P_ref).max())
    assert np.max(np.linalg.eigvals(np.asarray(A - B @ K)).real) < 0

    q = js.road.iso8608(jax.random.PRNGKey(1), "C", 20.0, 1.5, DT)
    # the finite differences take the value of the gradient's programs (one rollout program fewer)
    vg = jax.value_and_grad(lambda wt: js.simulate_metrics(CAR, js.controllers.lqr(CAR).replace(w_tyre=wt), q, DT,
                                                           weighted=False, bands=())["heave_acc_rms"])
    f = lambda wt: vg(wt)[0]  # noqa: E731
    g = float(vg(0.3)[1])
    fd = (f(0.3 * (1 + 1e-5)) - f(0.3 * (1 - 1e-5))) / (2 * 0.3e-5)
    assert np.isfinite(g)
    np.testing.assert_allclose(g, fd, rtol=1e-3)


@pytest.mark.slow
def test_lqr_improves_comfort_at_passive_road_holding(roads):
    passive = js.simulate_metrics(CAR, js.controllers.passive(), roads, DT, warmup=2.0)
    lqr = js.simulate_metrics(CAR, js.controllers.lqr(CAR), roads, DT, warmup=2.0)
    assert _mean(lqr, "heave_acc_rms") < 0.9 * _mean(passive, "heave_acc_rms")
    assert _mean(lqr, "tyre_load_ratio") < 1.1 * _mean(passive, "tyre_load_ratio")
    assert float(np.max(lqr["susp_defl_peak"])) < 0.08
    # a force an actuator can deliver: the earlier default (force weight 0.01) slewed 1.4 MN/s RMS
    # with a 40 Hz closed-loop mode and sat at the 3 kN limit 11 % of the time
    assert _mean(lqr, "force_rate_rms") < 2e5 and float(np.max(lqr["force_peak"])) < 3000.0


@pytest.mark.slow
def test_firing_strengths_are_eq_30_and_stay_finite_far_from_every_centre():
    from jaxsusp.controllers import fuzzy
    rng = np.random.default_rng(3)
    centres = jnp.asarray(np.sort(rng.normal(size=(3, 2, 5)), axis=-1))
    widths = jnp.asarray(rng.uniform(0.3, 1.0, size=(3, 2, 5)))
    xi = jnp.asarray(rng.normal(size=(3, 2, 7)))
    # eq 28 (product of memberships) and eq 30 (normalised), written plainly, in float64
    m = np.exp(-0.5 * ((np.asarray(xi)[:, :, None, :] - np.asarray(centres)[..., None])
                       / np.asarray(widths)[..., None]) ** 2)
    rules = (m[:, 0, :, None, :] * m[:, 1, None, :, :]).reshape(3, 25, 7)
    firing = jax.jit(fuzzy.firing_strengths)      # compiled, as inside a rollout (eager: ~80 one-op programs)
    np.testing.assert_allclose(firing(xi, centres, widths), rules / rules.sum(1, keepdims=True), rtol=1e-12)
    # inputs 2-40 units (up to ~130 widths) from the centres in float32: written plainly, the
    # quotient's gradient is NaN from about 6 units on (its sum underflows, 1/sum^2 overflows)
    c32, w32 = centres.astype(jnp.float32), widths.astype(jnp.float32)
    far = jnp.broadcast_to(jnp.linspace(2.0, 40.0, 96, dtype=jnp.float32), (3, 2, 96))
    g = jax.jit(jax.grad(lambda x: jnp.sum(fuzzy.firing_strengths(x, c32, w32) * jnp.arange(25.0)[:, None])))(far)
    mu = firing(far, c32, w32)
    assert bool(jnp.all(jnp.isfinite(g))) and bool(jnp.all(jnp.isfinite(mu)))
    np.testing.assert_allclose(jnp.sum(mu, axis=1), 1.0, rtol=1e-6)


@pytest.mark.slow
def test_factories_with_batched_inputs_equal_a_loop_of_single_cars():
    """psmc(T=batch), psmc(batch of cars) and lqr(heave=batch) build per-car defaults (Q, R, w_acc)
    with the batch axes leading, so the batched rollout equals one car at a time."""
    q = js.road.iso8608(jax.random.PRNGKey(0), "C", 20.0, 0.3, DT)
    one = lambda car, c: float(js.simulate_metrics(car, c, q, DT)["pitch_acc_rms"])  # noqa: E731
    Ts = jnp.array([0.01, 0.04, 0.08])
    batched = js.simulate_metrics(CAR, js.controllers.psmc(T=Ts), q, DT)["pitch_acc_rms"]
    np.testing.assert_allclose(batched, [one(CAR, js.controllers.psmc(T=float(t))) for t in Ts], rtol=1e-9)
    ms, jys, jxs = [1400.0, 1800.0], [2000.0, 2800.0], [400.0, 500.0]
    cars = CAR.replace(m=jnp.array(ms), Jy=jnp.array(jys), Jx=jnp.array(jxs))
    singles = [CAR.replace(m=jnp.asarray(m), Jy=jnp.asarray(jy), Jx=jnp.asarray(jx)) for m, jy, jx in zip(ms, jys, jxs)]
    batched = js.simulate_metrics(cars, js.controllers.psmc(cars), q, DT)["pitch_acc_rms"]
    np.testing.assert_allclose(batched, [one(c, js.controllers.psmc(c)) for c in singles], rtol=1e-9)
    assert js.controllers.psmc(CAR.replace(m=jnp.array(ms))).Q.shape == (2, 3)   # only m batched
    h = jnp.array([1.0, 2.0])
    batched = js.simulate_metrics(CAR, js.controllers.lqr(heave=h), q, DT)["pitch_acc_rms"]
    np.testing.assert_allclose(batched, [one(CAR, js.controllers.lqr(heave=float(x))) for x in h], rtol=1e-9)
