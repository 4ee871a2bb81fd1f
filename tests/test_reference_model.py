"""Self-checks of the independent reference model (tests/reference_model.py) and the
numba peer (benchmarks/peers.py). Nothing here imports jaxsusp."""
import importlib.util
import os
import sys

import numpy as np
import pytest

_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import reference_model as rm  # noqa: E402

P = rm.PAPER
SMOOTH = dict(P, kn=0.0, c2=0.0, c3=0.0)
#: anti-roll bars, front and rear different [N m/rad] (the article's car has none)
BARS = dict(arb_front=20000.0, arb_rear=8000.0)


def _load_peers():
    path = os.path.join(_HERE, os.pardir, "benchmarks", "peers.py")
    spec = importlib.util.spec_from_file_location("_benchmark_peers", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _random_state(rng, scale=1.0):
    x = np.empty(14)
    x[0:3] = rng.uniform(-0.03, 0.03, 3)
    x[3:7] = rng.uniform(-0.01, 0.01, 4)
    x[7:10] = rng.uniform(-0.3, 0.3, 3)
    x[10:14] = rng.uniform(-0.5, 0.5, 4)
    return scale * x


def _rough_road(rng, B, T, amp=3e-4):
    return np.cumsum(rng.standard_normal((B, T, 4)), axis=1) * amp


# ---------------------------------------------------------------------------------------
def test_modal_frequencies_in_range():
    f, V = rm.modal_analysis(P)
    assert f.shape == (7,)
    assert np.all(np.diff(f) >= 0)
    body, hop = f[:3], f[3:]
    assert np.all((body > 0.85) & (body < 1.35)), body
    assert np.all((hop > 11.5) & (hop < 13.0)), hop
    # the three body modes are dominated by heave, pitch, roll in that order
    dom = [int(np.argmax(np.abs(V[:3, k]) * np.sqrt(np.diag(rm.mass_stiffness_damping(P)[0])[:3])))
           for k in range(3)]
    assert dom == [0, 1, 2], dom
    np.testing.assert_allclose(rm.modal_frequencies(P), f)


@pytest.mark.parametrize("bars", [False, True])
def test_linear_matrices_match_finite_difference_jacobian(bars):
    """With anti-roll bars too: the bars' stiffness in K (from their energy) against their torques in rhs."""
    smooth = dict(SMOOTH, **BARS) if bars else SMOOTH
    rng = np.random.default_rng(3)
    x0 = _random_state(rng)
    u0 = rng.uniform(-500, 500, 4)
    q0 = rng.uniform(-0.02, 0.02, 4)
    A, B, E = rm.linear_matrices(smooth)

    def f(x, u, q):
        return rm.rhs(0.0, x, smooth, lambda t, xx: u, lambda t: q)

    def jac(g, y0, h):
        cols = []
        for j in range(y0.size):
            e = np.zeros_like(y0)
            e[j] = h
            cols.append((g(y0 + e) - g(y0 - e)) / (2 * h))
        return np.array(cols).T

    Jx = jac(lambda x: f(x, u0, q0), x0, 1e-6)
    Ju = jac(lambda u: f(x0, u, q0), u0, 1e-2)
    Jq = jac(lambda q: f(x0, u0, q), q0, 1e-6)
    np.testing.assert_allclose(Jx, A, rtol=1e-7, atol=1e-6 * np.abs(A).max())
    np.testing.assert_allclose(Ju, B, rtol=1e-7, atol=1e-9 * np.abs(B).max())
    np.testing.assert_allclose(Jq, E, rtol=1e-7, atol=1e-7 * np.abs(E).max())
    # and the smooth model is exactly linear: rhs == A x + B u + E q
    np.testing.assert_allclose(f(x0, u0, q0), A @ x0 + B @ u0 + E @ q0,
                               rtol=1e-12, atol=1e-10)


def test_energy_conserved_without_dampers_and_road():
    p = dict(P, c1=0.0, c2=0.0, c3=0.0, **BARS)   # nonlinear spring and anti-roll bars kept
    rng = np.random.default_rng(5)
    x0 = _random_state(rng)
    t = np.linspace(0.0, 2.0, 401)
    x, _ = rm.solve(p, None, None, t, x0=x0, rtol=1e-11, atol=1e-13)
    e = rm.energy(x, p)
    assert e[0] > 1.0
    assert np.abs(e / e[0] - 1).max() < 1e-8


def test_energy_decreases_with_passive_dampers():
    rng = np.random.default_rng(6)
    x0 = _random_state(rng)
    t = np.linspace(0.0, 1.0, 201)
    x, _ = rm.solve(P, None, None, t, x0=x0)
    e = rm.energy(x, P)
    assert np.all(np.diff(e) <= 1e-9 * e[0])
    assert e[-1] < 0.2 * e[0]


def test_bump_profile():
    q_fn = rm.half_sine_bump_left(0.05, 2.0, 10.0, 5.0, wheelbase=3.1)
    t_mid = 6.0 / 10.0
    np.testing.assert_allclose(q_fn(t_mid), [0.05, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(q_fn(t_mid + 0.31), [0, 0, 0.05, 0], atol=1e-15)
    t = np.linspace(0, 2, 2001)
    q = q_fn(t)
    assert q.shape == (2001, 4)
    assert np.all(q[:, [1, 3]] == 0) and np.all(q >= 0)
    assert np.all(q[t < 0.5, 0] == 0) and np.all(q[t > 0.7, 0] == 0)
    np.testing.assert_allclose(q_fn.breakpoints, (0.5, 0.7, 0.81, 1.01))


def test_skyhook_signs():
    """Body heaving up with wheels still: add-on skyhook adds to the passive damper,
    ideal skyhook replaces it; both decelerate the body."""
    p = dict(P, c2=0.0, c3=0.0)
    c_sky = 3000.0
    x = np.zeros(14)
    x[7] = 0.2
    ddz_passive = rm.rhs(0, x, p)[7]
    ddz_addon = rm.rhs(0, x, p, rm.skyhook_addon(c_sky, p))[7]
    ddz_ideal = rm.rhs(0, x, p, rm.skyhook_ideal(c_sky, p))[7]
    np.testing.assert_allclose(ddz_passive, -4 * p["c1"] * 0.2 / p["m"], rtol=1e-14)
    np.testing.assert_allclose(ddz_addon, -4 * (p["c1"] + c_sky) * 0.2 / p["m"], rtol=1e-14)
    np.testing.assert_allclose(ddz_ideal, -4 * c_sky * 0.2 / p["m"], rtol=1e-14)
    # ideal skyhook: a wheel moving under a still body feels no linear damper force
    x = np.zeros(14)
    x[10] = 0.5
    assert abs(rm.rhs(0, x, p, rm.skyhook_ideal(c_sky, p))[10]) < 1e-12
    # both laws accept batch-last states (14, B)
    X = np.random.default_rng(0).standard_normal((14, 5))
    U = rm.skyhook_ideal(c_sky, P)(0.0, X)
    assert U.shape == (4, 5)
    np.testing.assert_allclose(U[:, 2], rm.skyhook_ideal(c_sky, P)(0.0, X[:, 2]))


def test_numpy_batch_rhs_matches_scalar_rhs():
    rng = np.random.default_rng(7)
    X = np.stack([_random_state(rng) for _ in range(6)], axis=1)      # (14, 6)
    Q = rng.uniform(-0.02, 0.02, (4, 6))
    Uf = rm.skyhook_ideal(2000.0, P)
    T = rm.corner_matrix(P)
    c = (T, -T.T, (1 / np.array([P["m"], P["Jy"], P["Jx"]]))[:, None],
         P["ks"], P["kn"], P["c1"], P["c2"], P["c3"], P["kt"], 1 / P["mu"])
    got = rm._rhs_batch(X, Q, Uf(0.0, X), c)
    for j in range(6):
        ref = rm.rhs(0.0, X[:, j], P, Uf, lambda t: Q[:, j])
        np.testing.assert_allclose(got[:, j], ref, rtol=1e-12, atol=1e-9)


@pytest.mark.slow
def test_numpy_rk4_agrees_with_solve_ivp_on_bump():
    q_fn = rm.half_sine_bump_left(0.05, 2.0, 10.0, 5.0)
    t_end, dt = 1.6, 1e-4
    t = np.linspace(0.0, t_end, 1601)
    x_ref, xd_ref = rm.solve(P, q_fn, None, t)
    n = int(round(t_end / dt)) + 1
    acc, xf = rm.rk4_rollout_numpy(P, q_fn(np.arange(n) * dt)[None], dt)
    err = np.abs(acc[0, ::10] - xd_ref[:, 7:10])
    peak = np.abs(xd_ref[:, 7:10]).max(axis=0)
    assert np.all(peak > 1.0)
    # the sqrt(|v|) kink makes RK4 locally inaccurate just after the body starts moving
    # (v = 0 at rest); elsewhere it agrees to ~1e-8
    assert err.max() < 1e-3, err.max()
    assert np.median(err) < 1e-7, np.median(err)
    np.testing.assert_allclose(xf[0], x_ref[-1], atol=1e-7)


def test_numpy_rk4_fourth_order_on_smooth_free_response():
    rng = np.random.default_rng(11)
    x0 = _random_state(rng, 0.3)
    t_end = 0.5
    x_ref, _ = rm.solve(SMOOTH, None, None, [0.0, t_end], x0=x0, rtol=1e-13, atol=1e-15)
    errs = []
    for dt in (2e-3, 1e-3):
        n = int(round(t_end / dt)) + 1
        _, xf = rm.rk4_rollout_numpy(SMOOTH, np.zeros((1, n, 4)), dt, x0=x0)
        errs.append(np.abs(xf[0] - x_ref[-1]).max())
    assert 12 < errs[0] / errs[1] < 20, errs


def test_numpy_rk4_controls_and_float32():
    rng = np.random.default_rng(2)
    q = _rough_road(rng, 3, 301)
    dt = 1e-3
    # a constant-array control equals the same control given as a callable
    U = rng.uniform(-300, 300, (3, 1, 4)) * np.ones((1, 301, 1))
    a1, x1 = rm.rk4_rollout_numpy(P, q, dt, u=U)
    a2, x2 = rm.rk4_rollout_numpy(P, q, dt, u=lambda t, x: U[:, 0, :].T)
    np.testing.assert_allclose(a1, a2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(x1, x2, rtol=1e-12, atol=1e-14)
    a64, x64 = rm.rk4_rollout_numpy(P, q, dt)
    a32, x32 = rm.rk4_rollout_numpy(P, q.astype(np.float32), dt)
    assert a32.dtype == np.float32 and x32.dtype == np.float32
    assert np.abs(a32 - a64).max() < 1e-3 * np.abs(a64).max()


def test_numba_rk4_equals_numpy_rk4():
    pytest.importorskip("numba")
    peers = _load_peers()
    rng = np.random.default_rng(1)
    B, T, dt = 6, 400, 1e-3
    q = _rough_road(rng, B, T)
    x0 = np.stack([_random_state(rng, 0.2) for _ in range(B)])
    p = rm.params_tuple(P)
    s_nb, x_nb = peers.rk4_rollout_numba(p, q, dt, x0=x0)
    acc, x_np = rm.rk4_rollout_numpy(p, q, dt, x0=x0.T)
    s_np = np.sum(acc[:, :, 0] ** 2, axis=1)
    assert s_nb.shape == (B,) and x_nb.shape == (B, 14)
    np.testing.assert_allclose(s_nb, s_np, rtol=1e-10)
    np.testing.assert_allclose(x_nb, x_np, rtol=1e-10, atol=1e-10 * np.abs(x_np).max())
    assert peers.rk4_rollout_numpy is rm.rk4_rollout_numpy
