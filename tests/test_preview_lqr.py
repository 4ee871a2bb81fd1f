"""Preview LQR (jaxsusp.controllers.preview_lqr): its gains against SciPy's Riccati solution of the whole
augmented system (zero preview: the discrete LQR), their derivatives against finite differences, the Monte
Carlo ride of the linear car against the closed loop's Lyapunov answer, the ride it buys on the nonlinear car,
and its options through make, recipes and tuned files."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jaxsusp as js
from errors import raises_naming
from jaxsusp import io, tune
from jaxsusp.controllers import make, preview_lqr

CAR = js.VehicleParams.paper()
#: the design period of the comparisons with SciPy: registers of a few entries (0.4 m per period at 20 m/s)
T_SMALL = 0.02


def _sampled(car, T):
    """Phi, Gamma, Gamma0, Gamma1 of the linear car (zero-order-held force, road linear between samples)."""
    A, B, E = (np.asarray(m) for m in js.linearize(car))
    n = A.shape[0]
    M = np.zeros((3 * n, 3 * n))
    M[:n, :n], M[:n, n:2 * n], M[n:2 * n, 2 * n:] = A, np.eye(n), np.eye(n)
    X = sl.expm(M * T)
    F1, F2 = X[:n, n:2 * n], X[:n, 2 * n:]
    return X[:n, :n], F1 @ B, (F1 - F2 / T) @ E, (F2 / T) @ E


def _augmented(ctrl, car, T):
    """The whole design system, written from the docstring's statement: the car and every wheel's register.

    Returns (A, B, Q, R, N, G, index): x[k+1] = A x + B u + G xi (xi: the road's unit normals, one per
    wheel, the rear wheels' fed by their front's with wheelbase preview), the cost's weights, and each
    register entry's column."""
    Phi, Gam, G0, G1 = _sampled(car, T)
    N, wheelbase = ctrl.horizons, ctrl.preview is not None and ctrl.preview.wheelbase
    v, f0 = float(ctrl.speed), float(ctrl.f0)
    alpha, sigma = js.road.ou_parameters("C")
    a = math.exp(-2 * math.pi * f0 * v * T)
    b = sigma * math.sqrt(-math.expm1(-2 * alpha * v * T) / (2 * alpha))
    frac = float(car.a + car.b) / (v * T) - ctrl.delay
    index = {}
    for i in range(4):
        for j in range(N[i] + 1):
            index[(i, j)] = 14 + len(index)
    n = 14 + len(index)
    A, G = np.zeros((n, n)), np.zeros((n, 4))
    A[:14, :14] = Phi
    for i in range(4):
        A[:14, index[(i, 0)]] += G0[:, i]
        if N[i]:
            A[:14, index[(i, 1)]] += G1[:, i]
        else:                                     # q[k+1] unknown: the road's own next sample
            A[:14, index[(i, 0)]] += a * G1[:, i]
            G[:14, i] += b * G1[:, i]
        for j in range(N[i]):
            A[index[(i, j)], index[(i, j + 1)]] = 1.0
        end = index[(i, N[i])]
        if wheelbase and i >= 2:                  # the front track's road, between its samples
            A[end, index[(i - 2, N[i - 2])]] = (1 - frac) * a + frac
            G[end, i - 2] = (1 - frac) * b
        else:
            A[end, end], G[end, i] = a, b
    B = np.zeros((n, 4))
    B[:14] = Gam
    Ac, Bc, _ = (np.asarray(m) for m in js.linearize(car))
    P = np.asarray(js.model.car_matrices(car).P)
    C = np.zeros((11, n))
    C[:3, :14] = Ac[7:10]
    C[3:7, :3], C[3:7, 3:7] = P, -np.eye(4)
    C[7:11, 3:7] = np.eye(4)
    for i in range(4):
        C[7 + i, index[(i, 0)]] = -1.0
    D = np.zeros((11, 4))
    D[:3] = Bc[7:10]
    scale = np.concatenate([np.ones(3), np.full(4, 0.08), np.asarray(car.static_wheel_load()) / (3 * float(car.kt))])
    w = np.concatenate([np.asarray(ctrl.w_acc), np.full(4, float(ctrl.w_defl)), np.full(4, float(ctrl.w_tyre))])
    W = np.diag(w / scale ** 2)
    R = T * (D.T @ W @ D + float(ctrl.w_force) / 3000.0 ** 2 * np.eye(4))
    return A, B, T * C.T @ W @ C, R, T * C.T @ W @ D, G, index


def _gains(ctrl):
    """(K_x, K_r) of the controller's own design (batch-leading, one car)."""
    ready = js.controllers.designed(ctrl).inner
    return np.asarray(ready.gain), np.asarray(ready.preview_gain)


@pytest.fixture(scope="module")
def small():
    """Designs with a few register entries each: none, the rear wheels only, and both with a sensor."""
    ctrls = dict(none=preview_lqr(CAR, wheelbase=False, dt=T_SMALL), wheelbase=preview_lqr(CAR, dt=T_SMALL),
                 both=preview_lqr(CAR, lookahead=1.2, dt=T_SMALL))
    return {k: (c, _gains(c)) for k, c in ctrls.items()}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["none", "wheelbase", "both"])
def test_the_gains_are_scipys_riccati_solution_of_the_whole_register(small, name):
    ctrl, (Kx, Kr) = small[name]
    car = CAR.linear()
    A, B, Q, R, N, _, index = _augmented(ctrl, car, T_SMALL)
    P = sl.solve_discrete_are(A, B, Q, R, s=N)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    expected = np.zeros_like(Kr)
    for (i, j), col in index.items():
        expected[:, j, i] = K[:, col]
    np.testing.assert_allclose(Kx, K[:, :14], rtol=1e-8, atol=1e-8 * np.abs(K[:, :14]).max())
    np.testing.assert_allclose(Kr, expected, rtol=1e-8, atol=1e-8 * np.abs(expected).max())
    if name == "none":            # zero preview: the discrete LQR of the car and the road under it
        assert ctrl.preview is None and Kr.shape == (4, 1, 4)
    else:
        assert ctrl.horizons == ((0, 0, 7, 7) if name == "wheelbase" else (3, 3, 10, 10)) and ctrl.delay == 7


@pytest.mark.slow
def test_the_gains_are_differentiable_in_every_weight(small):
    ctrl, _ = small["both"]
    probe = jax.random.normal(jax.random.PRNGKey(0), (4, 11, 4))
    weights = ("w_acc", "w_defl", "w_tyre", "w_force")

    def f(values):
        ready = js.controllers.designed(ctrl.replace(**dict(zip(weights, values)))).inner
        return jnp.sum(ready.preview_gain * probe) + jnp.sum(ready.gain[:, :7] ** 2) * 1e-6

    start = [getattr(ctrl, w) * 1.3 for w in weights]
    grads = jax.grad(f)(start)
    for k, w in enumerate(weights):
        for idx in np.ndindex(np.shape(start[k])):
            h = 1e-5 * float(start[k][idx])
            up = [s.at[idx].add(h) if i == k else s for i, s in enumerate(start)]
            down = [s.at[idx].add(-h) if i == k else s for i, s in enumerate(start)]
            fd = (f(up) - f(down)) / (2 * h)
            np.testing.assert_allclose(grads[k][idx], fd, rtol=1e-5, err_msg=f"{w}{idx}")


@pytest.mark.slow
def test_the_monte_carlo_ride_of_the_linear_car_is_the_lyapunov_answer():
    """Independent ISO 8608 tracks, a 1 m look-ahead (50 samples), no force limit: the closed loop of the
    sampled linear car and the road's registers has a stationary covariance; the rollouts' RMS body
    accelerations tend to it."""
    car, dt = CAR.linear(), 1e-3
    ctrl = preview_lqr(car, lookahead=1.0, wheelbase=False, u_max=None, dt=dt)
    Kx, Kr = _gains(ctrl)
    A, B, _, _, _, G, index = _augmented(ctrl, car, dt)
    K = np.zeros((4, A.shape[0]))
    K[:, :14] = Kx
    for (i, j), col in index.items():
        K[:, col] = Kr[:, j, i]
    S = sl.solve_discrete_lyapunov(A - B @ K, G @ G.T)
    Ac, Bc, _ = (np.asarray(m) for m in js.linearize(car))
    C = np.zeros((3, A.shape[0]))
    C[:, :14] = Ac[7:10]
    C -= Bc[7:10] @ K
    lyapunov = np.sqrt(np.diag(C @ S @ C.T))
    keys = jax.random.split(jax.random.PRNGKey(11), 32)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 10.0, dt, layout="independent")
    m = js.simulate_metrics(car, js.controllers.designed(ctrl), stream, dt, warmup=2.0, weighted=False, bands=(),
                            chunk_steps=1000)
    rms = np.stack([np.asarray(m[f"{a}_acc_rms"]) for a in ("heave", "pitch", "roll")])
    monte_carlo = np.sqrt(np.mean(rms ** 2, axis=1))
    assert m["engine"] == "xla"
    np.testing.assert_allclose(monte_carlo, lyapunov, rtol=0.03)


@pytest.mark.slow
def test_wheelbase_preview_rides_better_than_lqr_without_at_equal_weights():
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 4.0, 1e-3)
    rms = {}
    for wheelbase in (False, True):
        m = js.simulate_metrics(CAR, js.controllers.designed(preview_lqr(CAR, wheelbase=wheelbase)), stream, 1e-3,
                                warmup=1.0, bands=())
        rms[wheelbase] = np.array([float(np.sqrt(np.mean(np.asarray(m[k]) ** 2))) for k in
                                   ("heave_acc_rms", "pitch_acc_rms", "roll_acc_rms", "tyre_load_ratio")])
    ratio = rms[True] / rms[False]
    assert ratio[1] < 0.9 and ratio[:3].mean() < 0.95 and ratio[3] < 1.0, ratio


def test_make_builds_it_with_its_horizons_and_names_what_it_refuses():
    ctrl = make("preview_lqr", CAR, lookahead=2.0)
    same = preview_lqr(CAR, lookahead=2.0)
    assert jax.tree_util.tree_structure(ctrl) == jax.tree_util.tree_structure(same)
    assert ctrl.horizons == (100, 100, 255, 255) and ctrl.preview.samples == 255 and ctrl.delay == 155
    assert ctrl.preview == js.controllers.Preview(samples=255, wheelbase=True, lookahead=2.0)
    assert preview_lqr(CAR, wheelbase=False).preview is None
    with raises_naming(ValueError, "horizon"):
        make("preview_lqr", CAR, horizon=3)
    for bad, name in ((dict(lookahead=-1.0), "lookahead"), (dict(dt=0.0), "dt"), (dict(speed=jnp.ones(2)), "speed"),
                      (dict(wheelbase=False, noise=0.01), "noise"), (dict(dt=0.2), "wheelbase")):
        with raises_naming(ValueError, name):
            preview_lqr(CAR, **bad)
    with raises_naming(TypeError, "wheelbase"):
        preview_lqr(CAR, wheelbase="yes")


def test_a_recipe_builds_it_and_a_tuned_file_rebuilds_it(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[tune]\nkind = 'preview_lqr'\nparameters = ['w_acc', 'w_force']\nsteps = 1\n"
                      "[controller]\nlookahead = 2.0\nwheelbase = true\nforce = 2.0\n"
                      "[roads]\nspeeds = [20.0]\nduration = 1.0\nwarmup = 0.2\nbatch = 2\nvalidation = 2\n")
    loaded = tune.load_recipe(str(recipe))
    _, ctrl = tune.controller_from_recipe(loaded)
    assert isinstance(ctrl, js.controllers.PreviewLQR) and ctrl.preview.lookahead == 2.0 and float(ctrl.w_force) == 2.0
    ref = {a: {20.0: 1.0} for a in ("heave", "pitch", "roll")}
    problem = tune.TuningProblem(family="preview_lqr", names=("w_acc",), base_vehicle=CAR, base_controller=ctrl,
                                 weights=tune.LossWeights(), reference=ref)
    saved = dict(start_configuration=tune.start_configuration(problem), raw={"w_acc": [0.5, 0.0, 0.0]})
    io.write_json_atomic(os.path.join(tmp_path, "tuned_parameters.json"), saved)
    _, tuned = tune.load_tuned(tmp_path)
    assert jax.tree_util.tree_structure(tuned) == jax.tree_util.tree_structure(ctrl)   # preview and horizons
    assert float(tuned.w_acc[0]) > float(ctrl.w_acc[0]) and float(tuned.w_acc[1]) == float(ctrl.w_acc[1])
