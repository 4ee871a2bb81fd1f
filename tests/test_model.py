"""The 7-DOF model: linear limit, modes, energy, validation, smoothness at rest."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.model import CarState, energy, state_derivative
from errors import raises_naming

CAR = js.VehicleParams.paper()
#: the article's car with anti-roll bars, front and rear different [N m/rad]
BARS = CAR.replace(arb_front=jnp.asarray(20000.0), arb_rear=jnp.asarray(8000.0))


# the model's functions compiled once (a program per car structure; the paper car and BARS share
# theirs), instead of hundreds of eager operations: for the oracle checks below, not for validation
_dynamics = jax.jit(js.dynamics)
_linearize = jax.jit(js.linearize)
_tyre_force = jax.jit(js.model.tyre_force)
_jacobians = jax.jit(jax.jacfwd(js.dynamics, argnums=(1, 2, 3)))     # d dx / d (x, u, q)


@jax.jit
def _energy_balance(car, x, u, q):
    """dE/dt along the derivative (a jvp of the energy) and the power of the sources: the dampers'
    dissipation and the actuators' U v (q held fixed)."""
    dE = jax.jvp(lambda xv: energy(car, CarState.from_vector(xv), q), (x,), (js.dynamics(car, x, u, q),))[1]
    d, v = js.model.suspension_deflection(car, CarState.from_vector(x))
    F_damp = js.model.suspension_force(car, 0 * d, v, 0.0)
    return dE, jnp.sum(-F_damp * v + u * v)


def random_point(seed, scale=1.0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=14) * np.r_[0.02, 0.01, 0.01, [0.01] * 4, 0.2, 0.1, 0.1, [0.5] * 4] * scale
    u = rng.normal(size=4) * 500.0
    q = rng.normal(size=4) * 0.01
    return jnp.asarray(x), jnp.asarray(u), jnp.asarray(q)


@pytest.mark.parametrize("seed, car", [(0, CAR), (1, CAR), (2, CAR), (3, BARS)], ids=["0", "1", "2", "bars"])
def test_linear_limit_equals_state_space(seed, car):
    lin = car.linear()
    A, B, E = _linearize(lin)
    x, u, q = random_point(seed)
    dx = _dynamics(lin, x, u, q)
    np.testing.assert_allclose(dx, A @ x + B @ u + E @ q, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("car", [CAR, BARS], ids=["paper", "bars"])
def test_linearisation_is_the_jacobian_at_rest(car):
    A, B, E = _linearize(car)
    z14, z4 = jnp.zeros(14), jnp.zeros(4)
    jA, jB, jE = _jacobians(car.linear(), z14, z4, z4)
    np.testing.assert_allclose(jA, A, atol=1e-9)
    np.testing.assert_allclose(jB, B, atol=1e-12)
    np.testing.assert_allclose(jE, E, atol=1e-9)


def test_modal_frequencies():
    f = js.modal_frequencies(CAR)
    body, wheels = f[:3], f[3:]
    assert np.all((body > 0.8) & (body < 1.5)), body
    assert np.all((wheels > 11.0) & (wheels < 13.0)), wheels


def test_equivalent_linear_damper_is_the_gaussian_mean_square_slope():
    """c_eq = E[v F(v)] / E[v^2] of the model's own damper law for v ~ N(0, s^2), by sampling."""
    rng = np.random.default_rng(0)
    for s in (0.05, 0.2, 0.5):
        v = rng.normal(0.0, s, 400_000)
        F = np.asarray(js.model.suspension_force(CAR, 0.0, jnp.asarray(v), 0.0))
        c_sampled = np.mean(v * F) / np.mean(v * v)
        eq = CAR.equivalent_linear(s)
        np.testing.assert_allclose(float(eq.c1), c_sampled, rtol=5e-3)
        assert float(eq.c3) == float(eq.c2) == float(eq.kn) == 0.0
        assert float(eq.c1) > 1.25 * float(CAR.c1)             # the sqrt term is not small
    d = rng.normal(0.0, 0.03, 400_000)
    F = np.asarray(js.model.suspension_force(CAR, jnp.asarray(d), 0.0, 0.0))
    np.testing.assert_allclose(float(CAR.equivalent_linear(0.2, d_rms=0.03).ks), np.mean(d * F) / np.mean(d * d),
                               rtol=1e-3)


def test_force_law_matches_article_away_from_zero():
    # eqs 3-4 at a deflection rate far above the regulariser's scale
    d, v = 0.03, np.array([-0.4, -0.05, 0.05, 0.4])
    p = CAR
    F = js.model.suspension_force(p, d, jnp.asarray(v), 0.0)
    ref = 14000 * d + 1000 * d**3 + 1600 * v + 350 * np.abs(v) + 350 * np.sqrt(np.abs(v)) * np.sign(v)
    np.testing.assert_allclose(F, ref, rtol=2e-3)
    # asymmetry: rebound (v > 0) damps harder than compression
    assert F[3] - 14000 * d - 1000 * d**3 > -(F[0] - 14000 * d - 1000 * d**3)


def test_symmetric_state_gives_no_roll_acceleration():
    x = jnp.zeros(14).at[0].set(0.01).at[1].set(0.002).at[7].set(0.1)
    dx = _dynamics(CAR, x, jnp.array([100.0, 100.0, -50.0, -50.0]), jnp.array([0.01, 0.01, 0.0, 0.0]))
    assert abs(float(dx[9])) < 1e-12


@pytest.mark.slow
def test_gradients_finite_at_rest():
    z14, z4 = jnp.zeros(14), jnp.zeros(4)
    g = jax.jit(jax.grad(lambda p: jnp.sum(js.dynamics(p, z14, z4, z4 + 0.01) ** 2)))(CAR)
    for f in dataclasses.fields(g):
        if not f.metadata.get("static") and f.name != "actuator_tau":   # None: the rollout's, not dx's
            assert np.isfinite(getattr(g, f.name)), f.name
    assert g.actuator_tau is None
    jx = jax.jit(jax.jacrev(lambda x: js.dynamics(CAR, x, z4, z4)))(z14)
    assert np.all(np.isfinite(jx))


@pytest.mark.parametrize("car", [CAR, BARS], ids=["paper", "bars"])
def test_energy_balance_of_the_derivative(car):
    """dE/dt = -(dissipated power) + actuator power + tyre power, checked pointwise (with anti-roll
    bars: their force in the derivative is the gradient of their potential in the energy)."""
    x, u, q = random_point(3)
    # with q held fixed, the only sources are damper dissipation and the actuator's power U*v
    dE, power = _energy_balance(car, x, u, q)
    np.testing.assert_allclose(dE, float(power), rtol=1e-10)


def test_anti_roll_bars_are_roll_only_and_their_roll_stiffness_adds():
    """The bars' force is the pair k / l^2 (d_left - d_right) of the module docstring, and the static
    roll of the linear car under a roll moment M_x on the body is the roll-stiffness limit.

    By left-right antisymmetry the response to M_x is z = theta = 0, zu_left = -zu_right = w per axle.
    An axle's corner deflection is d = l phi / 2 - w; its springs (ks at +-l/2) and its bar (k on the
    twist phi - phi_axle = 2 d / l) give the moment (ks l^2 / 2 + k) (phi - phi_axle) about the axle,
    in series with its tyres' kt l^2 / 2 on phi_axle:
    K_axle = S T / (S + T), S = ks l^2 / 2 + k, T = kt l^2 / 2, and the axles act in parallel on the
    rigid body: phi = M_x / (K_front + K_rear). With rigid tyres (T -> inf) the wheels stay still and
    the roll mode, decoupled from heave and pitch, has w^2 = (ks l^2 + k_front + k_rear) / Jx.
    """
    # the force: +f on the left corner, -f on the right, f = k / l^2 (d_left - d_right)
    d = jnp.asarray([0.01, -0.002, 0.004, 0.003])
    l2 = float(CAR.l) ** 2
    np.testing.assert_allclose(js.model.anti_roll_force(BARS, d),
                               [20000 / l2 * 0.012, -20000 / l2 * 0.012, 8000 / l2 * 1e-3, -8000 / l2 * 1e-3],
                               rtol=1e-12)
    # the linear models keep the bars
    for model in (BARS.linear(), BARS.equivalent_linear(0.1), BARS.at_rest_slope()):
        assert (float(model.arb_front), float(model.arb_rear)) == (20000.0, 8000.0)
    # the static roll under a roll moment on the body: K y = f from the linearisation
    lin = BARS.linear()
    A, _, _ = _linearize(lin)
    M = np.diag([1600.0, 2100.0, 450.0] + [45.0] * 4)
    K = -M @ np.asarray(A)[7:, :7]
    Mx = 1000.0
    y = np.linalg.solve(K, np.r_[0.0, 0.0, Mx, 0, 0, 0, 0])
    ks, kt, l = 14000.0, 250000.0, 1.5
    S = lambda k: ks * l**2 / 2 + k  # noqa: E731
    T = kt * l**2 / 2
    K_roll = S(20000.0) * T / (S(20000.0) + T) + S(8000.0) * T / (S(8000.0) + T)
    np.testing.assert_allclose(y[2], Mx / K_roll, rtol=1e-12)
    np.testing.assert_allclose(y[[0, 1]], 0.0, atol=1e-15)
    np.testing.assert_allclose(y[[3, 5]], -y[[4, 6]], rtol=1e-12)      # antisymmetric wheels
    # the roll mode with (nearly) rigid tyres: the bars add to the springs' ks l^2
    f = js.modal_frequencies(lin.replace(kt=jnp.asarray(1e10)))
    f_roll = np.sqrt((ks * l**2 + 20000.0 + 8000.0) / 450.0) / (2 * np.pi)
    np.testing.assert_allclose(f[np.argmin(np.abs(f - f_roll))], f_roll, rtol=1e-5)


@pytest.mark.slow
def test_anti_roll_bars_change_nothing_in_heave_and_pitch():
    """Left and right road inputs equal and a symmetric start: the bars are never twisted, the runs
    with and without them are the same (and on a road that rolls the car they are not). One batch:
    cars without and with bars, on the symmetric road and on the road it was made from."""
    q = js.road.iso8608(jax.random.PRNGKey(2), "C", 20.0, 0.3, 1e-3)                 # (T, 4)
    sym = q.at[:, 1].set(q[:, 0]).at[:, 3].set(q[:, 2])
    roads = jnp.stack([sym, sym, q, q])
    bars = jnp.asarray([0.0, 1.0, 0.0, 1.0])
    cars = CAR.replace(arb_front=20000.0 * bars, arb_rear=8000.0 * bars)
    x0 = jnp.zeros((4, 14)).at[:, 0].set(0.01).at[:, 1].set(-0.004).at[:, 3:5].set(0.002).at[:, 8].set(0.05)
    tr = js.simulate(cars, js.controllers.passive(), roads, 1e-3, x0)
    x, acc = np.asarray(tr.x), np.asarray(tr.body_accel)
    assert np.max(np.abs(x[:2, :, 2])) < 1e-18                          # no roll, but for rounding
    np.testing.assert_allclose(x[1], x[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(acc[1], acc[0], rtol=0, atol=1e-12)
    assert np.max(np.abs(x[3, :, 2] - x[2, :, 2])) > 1e-4               # the bars act on roll


@pytest.mark.slow
def test_one_sided_tyre_force_is_linear_in_contact_and_the_preload_in_flight():
    one_sided = CAR.replace(tyre_liftoff=True)
    S = one_sided.static_wheel_load()                   # (4,) [N]
    w = js.model.TYRE_CONTACT_SMOOTHING * S
    zt = jnp.stack([jnp.linspace(-0.05, (S[i] - 20 * w[i]) / CAR.kt, 50) for i in range(4)])  # in contact
    np.testing.assert_allclose(_tyre_force(one_sided, zt, S), -CAR.kt * zt, rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(_tyre_force(CAR, zt, S), -CAR.kt * zt)   # the article's tyre
    flying = S[:, None] / CAR.kt + jnp.linspace(20, 2000, 30) * w[:, None] / CAR.kt
    np.testing.assert_allclose(_tyre_force(one_sided, flying, S), -S[:, None] * jnp.ones((1, 30)),
                               rtol=1e-12, atol=1e-6)
    # the contact force S + F never pulls, and its slope is finite and between -kt and 0 at touch-down
    grid = S[0] / CAR.kt + jnp.linspace(-5, 5, 201) * w[0] / CAR.kt
    F = _tyre_force(one_sided, grid, S[0])
    assert np.all(np.asarray(S[0] + F) > 0)
    slope = jax.jit(jax.vmap(jax.grad(lambda z: js.model.tyre_force(one_sided, z, S[0]))))(grid)
    assert np.all(np.isfinite(slope)) and np.all((slope <= 0) & (slope >= -CAR.kt * (1 + 1e-12)))


def test_damper_is_dissipative():
    v = jnp.linspace(-1, 1, 2001)
    F = js.model.suspension_force(CAR, 0.0, v, 0.0)
    assert np.all(np.asarray(F * v) >= 0)


FIELDS = ["m", "mu", "ks", "kt", "l", "Jx", "Jy", "a", "b"]


@pytest.mark.parametrize("field", FIELDS)
def test_validation_names_field(field):
    with raises_naming(ValueError, f"VehicleParams.{field}", "-1"):
        CAR.replace(**{field: jnp.asarray(-1.0)}).validate()


@pytest.mark.parametrize("field", ["kn", "c1", "c2", "c3", "arb_front", "arb_rear"])
def test_validation_nonnegative(field):
    with raises_naming(ValueError, f"VehicleParams.{field}", "-5", ">= 0"):
        CAR.replace(**{field: jnp.asarray(-5.0)}).validate()


def test_validation_of_batched_leaf_and_nan():
    with raises_naming(ValueError, "VehicleParams.m", "(3,)", "-1"):
        CAR.replace(m=jnp.array([1600.0, -1.0, 1500.0])).validate()
    with raises_naming(ValueError, "VehicleParams.ks", "nan"):
        CAR.replace(ks=jnp.asarray(np.nan)).validate()
    with raises_naming(ValueError, "VehicleParams.c2", "2000", "c1"):
        CAR.replace(c2=jnp.asarray(2000.0)).validate()


@pytest.mark.parametrize("dtype", ["float16", "bfloat16", jnp.float16, "int32", "complex64"])
def test_paper_refuses_dtypes_other_than_float32_and_float64(dtype):
    with raises_naming(ValueError, "dtype", jnp.dtype(dtype).name, "float32", "float64"):
        js.VehicleParams.paper(dtype)
    assert js.VehicleParams.paper("float32").kt.dtype == jnp.float32


def test_damper_eps_must_be_one_number():
    with raises_naming(ValueError, "VehicleParams.damper_eps", "(2,)"):
        js.simulate(CAR.replace(damper_eps=np.array([1e-4, 2e-4])), js.controllers.passive(), jnp.zeros((11, 4)), 1e-3)
    assert CAR.replace(damper_eps=np.float64(1e-4)).validate(1e-3).damper_eps == 1e-4


@pytest.mark.parametrize("change, names", [
    (dict(m="1600"), ("VehicleParams.m", "'1600'", "str")),
    (dict(m=None), ("VehicleParams.m", "None", "NoneType")),
    (dict(ks=True), ("VehicleParams.ks", "True")),
    (dict(tyre_liftoff="no"), ("VehicleParams.tyre_liftoff", "'no'")),
    (dict(m=[1600.0, 1500.0]), ("VehicleParams.m", "[1600.0, 1500.0]", "list")),
    (dict(actuator_tau=(0.0, 0.01)), ("VehicleParams.actuator_tau", "(0.0, 0.01)", "tuple")),
])
def test_validation_names_a_field_of_the_wrong_type(change, names):
    with raises_naming(TypeError, *names):
        CAR.replace(**change).validate()
    with raises_naming(TypeError, *names):
        js.simulate(CAR.replace(**change), js.controllers.passive(), jnp.zeros((11, 4)), 1e-3)


def test_traced_dt_is_refused_as_not_static():
    with raises_naming(ValueError, "dt", "static_argnames"):
        jax.jit(lambda dt: CAR.validate(dt))(1e-3)
    # traced parameter leaves still pass through (checked only when concrete)
    assert jax.jit(lambda m: CAR.replace(m=m).validate(1e-3).m)(1600.0) == 1600.0


def test_dynamics_checks_the_state_and_corner_axes():
    z4 = jnp.zeros(4)
    with raises_naming(ValueError, "x", "(14, ...)", "(15,)"):
        js.dynamics(CAR, jnp.zeros(15), z4, z4)
    with raises_naming(ValueError, "x", "(5, 14)", "x.T"):
        js.dynamics(CAR, jnp.zeros((5, 14)), jnp.zeros((5, 4)), jnp.zeros((5, 4)))
    with raises_naming(ValueError, "u", "(4, ...)", "(3,)"):
        js.dynamics(CAR, jnp.zeros(14), jnp.zeros(3), z4)
    with raises_naming(ValueError, "q", "(4, ...)", "(5,)"):
        js.dynamics(CAR, jnp.zeros(14), z4, jnp.zeros(5))
    assert js.dynamics(CAR, jnp.zeros((14, 5)), jnp.zeros((4, 5)), jnp.zeros((4, 5))).shape == (14, 5)
    assert jax.vmap(js.dynamics, in_axes=(None, 0, 0, 0))(CAR, jnp.zeros((5, 14)), jnp.zeros((5, 4)),
                                                         jnp.zeros((5, 4))).shape == (5, 14)


def test_the_car_prints_as_one_short_line_and_as_table_1_in_jupyter():
    text = repr(CAR)
    assert "\n" not in text and len(text) < 200 and text.startswith("VehicleParams(m=1600 kg, mu=45 kg")
    assert "arb_front" not in text and "g=9.81" in text                 # fields at their defaults left out
    batch = repr(CAR.replace(m=jnp.linspace(1200.0, 2000.0, 8)))
    assert len(batch) < 200 and "m=1200..2000" in batch and batch.endswith("batch shape (8,))") and "[" not in batch
    assert "arb_front=20000" in repr(BARS)
    table = CAR._repr_html_()
    assert table.startswith("<table>") and table.count("<tr>") == 1 + len(dataclasses.fields(CAR))
    assert "<td><code>mu</code></td><td>m<sub>u</sub></td><td>45</td><td>kg</td>" in table


def test_validation_of_dt():
    CAR.validate(1e-3)
    # without the sqrt damper the wheel-hop accuracy bound binds; with it the at-rest stability bound
    with raises_naming(ValueError, "dt", "0.007", "0.00653"):
        CAR.replace(c3=jnp.asarray(0.0)).validate(7e-3)
    with raises_naming(ValueError, "dt", "0.007", "0.00156"):
        CAR.validate(7e-3)
    with raises_naming(ValueError, "dt", "-0.001"):
        CAR.validate(-1e-3)
    # a stiffer tyre in one batch element is found and named
    with raises_naming(ValueError, "dt", "batch element 1"):
        CAR.replace(kt=jnp.array([2.5e5, 2.5e7])).validate(1e-3)


def test_validation_runs_before_compile():
    q = jnp.zeros((11, 4))
    with pytest.raises(ValueError, match=r"VehicleParams\.m"):
        js.simulate(CAR.replace(m=jnp.asarray(0.0)), js.controllers.passive(), q, 1e-3)
    with raises_naming(ValueError, "skyhook.c_sky", "-1"):
        js.simulate(CAR, js.controllers.skyhook(-1.0), q, 1e-3)
    with raises_naming(ValueError, "skyhook.u_max", "0"):
        js.simulate(CAR, js.controllers.skyhook(100.0, u_max=0.0), q, 1e-3)
    with raises_naming(ValueError, "q", "(11, 3)"):
        js.simulate(CAR, js.controllers.passive(), jnp.zeros((11, 3)), 1e-3)
    with raises_naming(ValueError, "control_dt", "0.0015"):
        js.simulate(CAR, js.controllers.passive(), q, 1e-3, control_dt=1.5e-3)


def test_state_derivative_batch_last_equals_single():
    rng = np.random.default_rng(7)
    xs = jnp.asarray(rng.normal(size=(14, 5)) * 0.01)
    qs = jnp.asarray(rng.normal(size=(4, 5)) * 0.01)
    us = jnp.asarray(rng.normal(size=(4, 5)) * 100)
    batched = state_derivative(CAR, CarState.from_vector(xs), us, qs).to_vector()
    for i in range(5):
        np.testing.assert_allclose(batched[:, i], _dynamics(CAR, xs[:, i], us[:, i], qs[:, i]),
                                   rtol=1e-12, atol=1e-12)
