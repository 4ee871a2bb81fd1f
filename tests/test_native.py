"""The fused native kernel (jaxsusp.native) against the XLA engine it replaces.

Every check compares ``simulate_metrics(..., engine="native")`` with ``engine="xla"`` on the same
problem, for the passive car and the Skyhook, LQR and PSMC controllers: the kernel must give the XLA
engine's metrics to rounding (float64: 1e-9; float32: the filters' rounding), flag the same diverged
cars at the same step, give the same result for a car wherever it sits in the batch and however many
threads run, and leave derivatives to the XLA engine.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native

pytestmark = pytest.mark.skipif(not native.available()[0], reason=f"native kernel: {native.available()[1]}")

DT = 1e-3
CAR = js.VehicleParams.paper()
PASSIVE = js.controllers.passive()


def roads(n, seconds=1.0, seed=0, road_class="D", dtype=jnp.float64):
    """n ISO 8608 roads (n, T, 4); the suite runs with float64 enabled (conftest)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.vmap(lambda k: js.road.iso8608(k, road_class, 20.0, seconds, DT, dtype=dtype))(keys)


def both(q, car=CAR, controller=PASSIVE, **kw):
    return (js.simulate_metrics(car, controller, q, DT, engine="xla", **kw),
            js.simulate_metrics(car, controller, q, DT, engine="native", **kw))


def assert_close(a, b, rtol, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=rtol, atol=atol, err_msg=k)


def test_float64_matches_xla_engine_every_metric_option():
    q = roads(5, 1.5)
    a, b = both(q, warmup=0.3, travel_limit=0.02, force_limit=1000.0)
    assert q.dtype == jnp.float64 and {"travel_excess_rms", "force_excess_rms", "heave_vdv_wk"} <= a.keys()
    assert float(np.max(np.asarray(a["travel_excess_rms"]))) > 0     # the travel term is exercised
    assert_close(a, b, rtol=1e-9, atol=1e-14)


def test_float64_unweighted_no_bands_and_extra_bands_and_an_initial_state():
    q = roads(3, 1.0)
    x0 = 0.01 * jax.random.normal(jax.random.PRNGKey(5), (3, 14))      # a displaced, moving start per car
    assert_close(*both(q, x0=x0, weighted=False, bands=()), rtol=1e-9, atol=1e-14)
    assert_close(*both(q, bands=((1.0, 2.0), (0.0, 30.0), (4.0, 8.0))), rtol=1e-9, atol=1e-14)


def test_float32_matches_xla_engine_to_rounding():
    q = roads(6, 2.0, dtype=jnp.float32)
    assert q.dtype == jnp.float32
    a, b = both(q)
    plain = [k for k in a if "band" not in k and "_wk" not in k and "_we" not in k]
    assert_close({k: a[k] for k in plain}, {k: b[k] for k in plain}, rtol=2e-5, atol=1e-12)
    # IIR filters at 1 kHz with poles near z = 1 amplify float32 rounding: both engines are equally
    # right, and differ by a few 1e-4
    assert_close(a, b, rtol=2e-3, atol=1e-9)


def test_road_stream_drawn_by_the_kernel_matches_xla_engine():
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    stream = js.road.iso8608_stream(keys, "C", 25.0, 1.0, DT)
    # the kernel draws the stream's road itself: the same threefry bits, normals equal to float32
    # rounding (test_road_noise_is_jax_randoms), so float64 metrics agree to ~1e-8, not 1e-12
    a, b = both(stream, chunk_steps=300, warmup=0.1)
    assert_close(a, b, rtol=1e-6, atol=1e-12)
    # the XLA engine's chunking does not reach the kernel: any chunk_steps, the same result
    c = js.simulate_metrics(CAR, PASSIVE, stream, DT, engine="native", chunk_steps=128, warmup=0.1)
    for k in b:
        np.testing.assert_array_equal(np.asarray(c[k]), np.asarray(b[k]), err_msg=k)
    independent = js.road.iso8608_stream(keys, "B", 12.0, 0.3, DT, layout="independent")
    assert_close(*both(independent), rtol=1e-6, atol=1e-12)


def test_road_noise_is_jax_randoms():
    keys = jax.random.split(jax.random.PRNGKey(11), 6)
    for start, length, tracks in ((0, 300, 2), (1000, 257, 4)):
        ref = np.asarray(jax.vmap(lambda k: js.road.track_noise(k, start, length, tracks, jnp.float32),
                                  out_axes=-1)(keys))
        got = np.asarray(native.road_noise(jnp.asarray(keys).T, start, length, tracks))
        ulps = np.abs(got.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
        # the bits are JAX's; the normals differ from XLA's only where the logarithms round apart
        assert np.mean(ulps == 0) > 0.97 and ulps.max() <= 4, (np.mean(ulps == 0), ulps.max())


def test_batched_vehicle_and_one_road_broadcast():
    q = roads(1, 1.0)[0]                                      # one road (T, 4) for three cars
    car = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0]), c1=jnp.asarray([900.0, 1400.0, 2000.0]))
    a, b = both(q, car)
    assert np.shape(a["heave_acc_rms"]) == (3,)
    assert_close(a, b, rtol=1e-9, atol=1e-14)
    q2 = roads(6, 0.5).reshape(2, 3, -1, 4)                   # two batch axes
    a, b = both(q2, car)
    assert np.shape(b["heave_acc_rms"]) == (2, 3)
    assert_close(a, b, rtol=1e-9, atol=1e-14)


def test_a_car_does_not_depend_on_batch_position_or_threads(monkeypatch):
    q = roads(200, 0.5, dtype=jnp.float32)  # 200 cars: three full tiles of 64 and a padded one of 8
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "1")
    one = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "3")       # a new compile: the thread count is static
    three = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    pick = np.array([199, 3, 64, 130])
    part = js.simulate_metrics(CAR, PASSIVE, q[pick], DT, engine="native")
    for k in one:
        w = np.asarray(one[k])
        np.testing.assert_array_equal(np.asarray(three[k]), w, err_msg=k)
        np.testing.assert_array_equal(np.asarray(part[k]), w[pick], err_msg=k)


def test_threads_setting_is_checked(monkeypatch):
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="JAXSUSP_NUM_THREADS"):
        native.cpu_threads()


def test_diverged_car_flagged_at_the_same_step():
    q = roads(3, 1.0)
    q = q.at[1, 400:, :].set(50.0)           # a 50 m step under one car: the deflection limit trips
    a, b = both(q)
    np.testing.assert_array_equal(np.asarray(b["diverged"]), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(b["diverged_step"]), np.asarray(a["diverged_step"]))
    assert np.isnan(np.asarray(b["heave_acc_rms"])[1]) and np.all(np.isfinite(np.asarray(b["heave_acc_rms"])[[0, 2]]))


def test_jit_and_vmap_pass_through():
    q = roads(4, 0.5, dtype=jnp.float32)
    ref = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    jitted = jax.jit(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    mapped = jax.vmap(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    for k in ref:   # the kernel's sums are the same; XLA may fold the metrics' last divisions differently
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(ref[k]), rtol=1e-6, err_msg=k)
        np.testing.assert_allclose(np.asarray(mapped[k]), np.asarray(ref[k]), rtol=1e-6, err_msg=k)


def test_auto_uses_native_where_it_can():
    q = roads(2, 0.3)
    auto = js.simulate_metrics(CAR, PASSIVE, q, DT)
    nat = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    for k in auto:
        np.testing.assert_array_equal(np.asarray(auto[k]), np.asarray(nat[k]), err_msg=k)
    psmc = js.controllers.psmc(CAR)
    assert "actuator" in native.unsupported(CAR.replace(actuator_tau=0.01), PASSIVE, jnp.float32)
    lagged = js.controllers.psmc(CAR, model_actuator_tau=0.01)       # designed for a lag the plant lacks
    assert "designed for the ideal actuator" in native.unsupported(CAR, lagged, jnp.float32)
    assert "tyre" in native.unsupported(CAR.replace(tyre_liftoff=True), psmc, jnp.float32)
    assert "float32 and float64" in native.unsupported(CAR, PASSIVE, jnp.float16)
    for c in (PASSIVE, psmc, js.controllers.skyhook(2000.0), js.controllers.lqr(CAR)):
        assert native.unsupported(CAR, c, jnp.float32) is None


def test_a_controller_subclass_and_a_ragged_chunk_are_not_taken_natively():
    class Pushing(type(PASSIVE)):
        def update(self, state, obs):
            return jnp.full_like(obs.q, 100.0), state

    sim = __import__("importlib").import_module("jaxsusp.engine.select")
    assert sim.native_engine("auto", CAR, PASSIVE, jnp.float64)
    assert not sim.native_engine("auto", CAR, Pushing(), jnp.float64)     # its update is not u = 0
    q = roads(2, 0.3)
    with pytest.raises(ValueError, match="chunk_steps = 3 must be a multiple of the 2 steps"):
        js.simulate_metrics(CAR, PASSIVE, q, DT, control_dt=2 * DT, chunk_steps=3)


def test_engine_option_is_checked():
    q = roads(2, 0.3)
    with pytest.raises(ValueError, match="engine = 'fast'.*'auto', 'xla', 'native'"):
        js.simulate_metrics(CAR, PASSIVE, q, DT, engine="fast")

    class Gentle(js.controllers.Skyhook):
        pass

    with pytest.raises(ValueError, match="engine = 'native' cannot run this problem: it runs the Passive, "
                                         "Skyhook, LQR and PSMC controllers themselves \\(got Gentle"):
        js.simulate_metrics(CAR, Gentle(**vars(js.controllers.skyhook(2000.0))), q, DT, engine="native")
    with pytest.raises(ValueError, match="two-sided tyre"):
        js.simulate_metrics(CAR.replace(tyre_liftoff=True), PASSIVE, q, DT, engine="native")


# ---- the controllers: every law and option against the XLA engine ----

def custom_memberships():
    """Three memberships per input at uneven centres and widths (the kernel's n_mf is not fixed at 5)."""
    from jaxsusp.controllers.psmc import DEFAULT_SPANS

    spans = np.asarray(DEFAULT_SPANS)[..., None]
    centres = spans * np.asarray([-0.8, 0.1, 1.2])
    widths = spans * np.asarray([0.5, 0.9, 0.7])
    return dict(centres=jnp.asarray(centres), widths=jnp.asarray(widths))


CONTROLLERS = {
    "skyhook": lambda: js.controllers.skyhook(4000.0, u_max=800.0),
    "skyhook-ideal": lambda: js.controllers.skyhook(2500.0, ideal=True),
    "lqr": lambda: js.controllers.lqr(CAR),
    "psmc": lambda: js.controllers.psmc(CAR),
    "psmc-sign-zero-groundhook": lambda: js.controllers.psmc(CAR, robust="sign", reference="zero", groundhook=800.0,
                                                             u_max=None, **custom_memberships()),
    # the projection onto |w| <= M0 from the first steps on, and from part way (the kernel skips the
    # weights' norm while its bound of them stays below M0)
    "psmc-projected": lambda: js.controllers.psmc(CAR, M0=0.05, rate=50.0, u_max=800.0),
    "psmc-projected-later": lambda: js.controllers.psmc(CAR, M0=0.012, rate=8.0, u_max=800.0),
}


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_controllers_float64_match_xla_engine(name):
    q = roads(3, 1.0, road_class="C")
    kw = dict(warmup=0.2, travel_limit=0.02, force_limit=600.0)
    if name == "psmc-sign-zero-groundhook":
        kw["control_dt"] = 2 * DT                     # the force held over two steps
    a, b = both(q, controller=CONTROLLERS[name](), **kw)
    assert float(np.min(np.asarray(a["force_rms"]))) > 10.0          # the law acts
    assert float(np.max(np.asarray(a["force_excess_rms"]))) > 0.1    # and the force statistics are exercised
    assert_close(a, b, rtol=1e-9, atol=1e-12)


def test_psmc_road_stream_control_period_and_batched_gains():
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 1.0, DT)
    cars = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0, 1600.0]))
    psmc = js.controllers.psmc(cars, k1=jnp.asarray([[4.0, 4, 4], [6, 5, 4], [3, 3, 3], [8, 8, 8]]),
                               u_max=jnp.asarray([3000.0, 2000.0, 1000.0, 3000.0]))
    # chunks of 300 steps: three whole chunks and a remainder of 100; a control period of 5 steps
    a, b = both(stream, cars, psmc, chunk_steps=300, control_dt=5 * DT, warmup=0.1)
    assert np.shape(a["heave_acc_rms"]) == (4,) and len(set(np.asarray(a["force_rms"]).round(3))) == 4
    assert_close(a, b, rtol=1e-6, atol=1e-12)       # the kernel draws the road (float32 normals)


def test_psmc_float32_matches_xla_engine_to_rounding():
    q = roads(4, 1.5, road_class="C", dtype=jnp.float32)
    a, b = both(q, controller=js.controllers.psmc(CAR))
    plain = [k for k in a if "band" not in k and "_wk" not in k and "_we" not in k]
    assert_close({k: a[k] for k in plain}, {k: b[k] for k in plain}, rtol=2e-4, atol=1e-9)
    assert_close(a, b, rtol=3e-3, atol=1e-9)


def test_psmc_car_does_not_depend_on_batch_position_or_threads(monkeypatch):
    q = roads(70, 0.3, road_class="C", dtype=jnp.float32)   # a full tile of 64 and a padded one of 6
    psmc = js.controllers.psmc(CAR)
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "1")
    one = js.simulate_metrics(CAR, psmc, q, DT, engine="native")
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "2")
    two = js.simulate_metrics(CAR, psmc, q, DT, engine="native")
    pick = np.array([69, 2, 64])
    part = js.simulate_metrics(CAR, psmc, q[pick], DT, engine="native")
    for k in one:
        w = np.asarray(one[k])
        np.testing.assert_array_equal(np.asarray(two[k]), w, err_msg=k)
        np.testing.assert_array_equal(np.asarray(part[k]), w[pick], err_msg=k)


@pytest.mark.parametrize("name", ["skyhook", "lqr", "psmc"])
def test_a_tile_of_shared_constants_gives_what_a_tile_of_its_own_rows_gives(name):
    # 128 cars on one road: the first tile's lanes share the controller's constants (the kernel reads
    # lane 0's for all), the second's do not (the last car's u_max differs by 1 N), so its other cars
    # run the per-lane rows with the same values; they must give the first tile's results exactly
    # (and so must the kernel's adjoint, which reads the constants the same way)
    q = roads(1, 0.6, road_class="C")[0]
    masses = jnp.full((128,), CAR.m)
    u_max = jnp.full((128,), 3000.0).at[127].set(2999.0)
    make = {"skyhook": lambda u: js.controllers.skyhook(4000.0, u_max=u),
            "lqr": lambda u: js.controllers.lqr(CAR, u_max=u),
            "psmc": lambda u: js.controllers.psmc(CAR, u_max=u)}

    def run(m, u):
        return js.simulate_metrics(CAR.replace(m=m), make[name](u), q, DT, engine="native")

    def same_in_both_tiles(w, what):
        w = np.asarray(w)
        np.testing.assert_array_equal(w[1:64], np.broadcast_to(w[0], w[1:64].shape), err_msg=what)
        np.testing.assert_array_equal(w[64:127], np.broadcast_to(w[0], w[64:127].shape), err_msg=what)

    m = run(masses, u_max)
    assert float(np.asarray(m["force_rms"])[0]) > 10.0                 # the law acts
    for k in m:
        same_in_both_tiles(m[k], k)

    def loss(m, u):
        out = run(m, u)
        return jnp.sum(out["heave_acc_rms"] + 1e-4 * out["force_rms"])

    g_m, g_u = jax.grad(loss, argnums=(0, 1))(masses, u_max)
    assert float(np.abs(np.asarray(g_m)[0])) > 0
    same_in_both_tiles(g_m, "d/dm")
    same_in_both_tiles(g_u, "d/du_max")


# ---- derivatives: reverse mode by the kernel's adjoint, forward mode by the XLA engine's JVP ----

def every_metric(m):
    """One scalar of every floating metric, each with its own weight: each statistic's adjoint counts."""
    names = [k for k in sorted(m) if jnp.issubdtype(m[k].dtype, jnp.floating)]
    return sum((0.3 + 0.1 * i) * jnp.mean(m[k]) for i, k in enumerate(names))


ADJOINT_CASES = {
    "passive": lambda: PASSIVE,
    # the article's PSMC ("psmc": lowpass reference, sat, u_max) with the adaptive law's projection onto
    # |w| <= M0 active as well (weights that grow fast against a small bound): one XLA reverse-mode
    # compile checks both
    **{k: v for k, v in CONTROLLERS.items() if k != "psmc"},
    "psmc-projected": lambda: js.controllers.psmc(CAR, M0=0.05, rate=50.0, u_max=800.0),
}


@pytest.mark.parametrize("name", [n if n in ("psmc-projected", "psmc-sign-zero-groundhook") else
                                  pytest.param(n, marks=pytest.mark.slow) for n in ADJOINT_CASES])
def test_reverse_mode_is_the_kernels_adjoint_and_equals_the_xla_engines(name):
    q = roads(3, 0.4, road_class="C")
    kw = dict(warmup=0.1, travel_limit=0.01, force_limit=300.0)
    if name == "psmc-sign-zero-groundhook":
        kw["control_dt"] = 2 * DT                     # the force held over two steps
    ctrl = ADJOINT_CASES[name]()

    def loss(car, c, engine):
        return every_metric(js.simulate_metrics(car, c, q, DT, engine=engine, **kw))

    grad = jax.grad(loss, argnums=(0, 1))
    assert "jaxsusp_rollout_vjp" in str(jax.make_jaxpr(functools.partial(grad, engine="auto"))(CAR, ctrl))
    if name in ("passive", "skyhook", "skyhook-ideal", "lqr"):
        # the smooth laws against central differences of the native value (cheaper than the XLA
        # engine's reverse mode, which the PSMC cases compile: their fuzzy system, sign law and
        # projection are checked leaf by leaf)
        g = grad(CAR, ctrl, "auto")
        leaves, tdef = jax.tree_util.tree_flatten((CAR, ctrl))
        gl = jax.tree_util.tree_leaves(g)
        real = [jnp.issubdtype(jnp.result_type(v), jnp.floating) for v in leaves]
        d = [jax.random.normal(jax.random.PRNGKey(i), jnp.shape(v)) * (jnp.abs(v) + 1e-3) if r else v
             for i, (v, r) in enumerate(zip(leaves, real))]
        f = jax.jit(lambda *ls: loss(*tdef.unflatten(ls), "auto"))
        h = 1e-6
        plus = [v + h * e if r else v for v, e, r in zip(leaves, d, real)]
        minus = [v - h * e if r else v for v, e, r in zip(leaves, d, real)]
        fd = (f(*plus) - f(*minus)) / (2 * h)
        dot = sum(jnp.sum(a * e) for a, e, r in zip(gl, d, real) if r)
        np.testing.assert_allclose(float(dot), float(fd), rtol=1e-5)
        return
    native_g, xla_g = grad(CAR, ctrl, "auto"), grad(CAR, ctrl, "xla")
    checked = 0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(xla_g), jax.tree_util.tree_leaves(native_g)):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind != "f":
            continue
        scale = float(np.max(np.abs(a))) if a.size else 0.0
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9 * scale + 1e-300, err_msg=jax.tree_util.keystr(path))
        checked += scale > 0
    assert checked >= 8                               # the car's constants and the law's own


def test_forward_mode_and_a_differentiated_road_are_the_xla_engines():
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 0.4, DT)
    q = roads(2, 0.4, road_class="C")

    def loss(c_sky, road, engine):
        m = js.simulate_metrics(CAR, js.controllers.skyhook(c_sky, u_max=1500.0), road, DT, engine=engine)
        return jnp.mean(m["heave_acc_wk_rms"]) + 1e-4 * jnp.mean(m["force_rms"])

    c = jnp.asarray(3000.0)
    g = float(jax.grad(loss)(c, stream, "auto"))     # the adjoint, on the road the kernel draws
    # forward mode differentiates the same road: the stream's samples as the kernel draws them (the
    # tangents batched, as jacfwd and tune's forward mode batch them: linear_call's batching rule)
    batched = jax.vmap(lambda v: jax.jvp(lambda c: loss(c, stream, "auto"), (c,), (v,))[1])(jnp.ones(2))
    np.testing.assert_allclose(np.asarray(batched), g, rtol=1e-10)
    # a road that is differentiated: the XLA engine's derivatives whole
    road_grad = jax.grad(loss, argnums=1)
    np.testing.assert_array_equal(np.asarray(road_grad(c, q, "auto")), np.asarray(road_grad(c, q, "xla")))


@pytest.mark.parametrize("layout", ["delayed", "independent"])
def test_adjoint_of_a_stream_replays_the_tracks_the_forward_pass_drew(layout):
    # the gradient's forward pass draws the road and keeps only its tracks (two of them delayed: the
    # replay rebuilds the rear wheels); value and gradient must be those on the stream's samples
    # given as an array (cars of three speeds: three rear delays and fractions). The kernel's results
    # are the same; the two programs' XLA parts (the statistics' finalisation) may round differently
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    stream = js.road.iso8608_stream(keys, "C", jnp.array([9.7, 20.0, 33.3]), 0.3, DT, layout=layout)
    samples = native.road_samples(stream, jnp.float64)
    ctrl = js.controllers.psmc(CAR, u_max=800.0)

    def loss(car, c, road):
        m = js.simulate_metrics(car, c, road, DT, warmup=0.05, travel_limit=0.01, force_limit=300.0)
        return every_metric(m)

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    v_stream, g_stream = grad(CAR, ctrl, stream)
    v_given, g_given = grad(CAR, ctrl, jnp.moveaxis(samples, -1, 0))
    np.testing.assert_allclose(float(v_stream), float(v_given), rtol=1e-14)
    checked = 0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g_given), jax.tree_util.tree_leaves(g_stream)):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":
            scale = float(np.max(np.abs(a))) if a.size else 0.0
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * scale, err_msg=jax.tree_util.keystr(path))
            checked += scale > 0
    assert checked >= 8


def test_without_a_compiler_auto_falls_back_with_a_warning(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    native.available.cache_clear()
    try:
        ok, why = native.available()
        assert not ok and "no C++ compiler" in why
        q = roads(2, 0.3)
        with pytest.warns(RuntimeWarning, match="XLA engine: no C\\+\\+ compiler"):
            auto = js.simulate_metrics(CAR, PASSIVE, q, DT)
        ref = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="xla")
        for k in ref:
            np.testing.assert_array_equal(np.asarray(auto[k]), np.asarray(ref[k]), err_msg=k)
        with pytest.raises(ValueError, match="no C\\+\\+ compiler"):
            js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    finally:
        monkeypatch.undo()
        native.available.cache_clear()
        assert native.available()[0]


def test_build_is_cached_atomic_and_reports_failures(tmp_path, monkeypatch):
    """The build logic with a stand-in compiler (a script that writes its -o file): cached by key,
    written through a temporary file, and a failing compiler's message passed on."""
    import os
    import stat

    monkeypatch.setenv("JAXSUSP_CACHE_DIR", str(tmp_path / "cache"))
    fake = tmp_path / "fakecxx"
    fake.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo fake 1.0; exit 0; }\n'
                    'while [ $# -gt 0 ]; do [ "$1" = -o ] && echo built > "$2"; shift; done\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    path = native._build(str(fake))
    assert path.startswith(str(tmp_path / "cache")) and path.endswith(".so") and open(path).read() == "built\n"
    mtime = os.path.getmtime(path)
    assert native._build(str(fake)) == path and os.path.getmtime(path) == mtime     # cached: not rebuilt
    # no temporary file left (the build's lock file stays: a lock, not a library)
    assert sorted(os.listdir(tmp_path / "cache")) == sorted([os.path.basename(path), "build.lock"])
    broken = tmp_path / "brokencxx"
    broken.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo broken 2.0; exit 0; }\necho "no such flag" >&2; exit 1\n')
    broken.chmod(broken.stat().st_mode | stat.S_IEXEC)
    with pytest.raises(RuntimeError, match="no such flag"):
        native._build(str(broken))
    assert sorted(os.listdir(tmp_path / "cache")) == sorted([os.path.basename(path), "build.lock"])


def test_designed_controllers_run_natively_as_the_sweeps_build_them():
    # the sweeps wrap every grid point's controller in controllers.designed (its design computed once)
    sim = __import__("importlib").import_module("jaxsusp.engine.select")
    psmc = js.controllers.designed(js.controllers.psmc(CAR))
    assert sim.native_engine("auto", CAR, psmc, jnp.float64)
    q = roads(2, 0.5, road_class="C")
    assert_close(*both(q, controller=psmc), rtol=1e-9, atol=1e-12)
    # batched memberships: their count is the last axis of the caller's layout
    c = js.controllers.psmc(CAR)
    wide = c.replace(centres=jnp.zeros((2, 3, 2, 11)), widths=jnp.ones((2, 3, 2, 11)))
    assert "1 to 9 fuzzy memberships" in native.unsupported(CAR, wide, jnp.float64)


def test_a_nan_in_the_law_is_flagged_as_on_the_xla_engine():
    q = roads(2, 0.3, road_class="C")

    def diverged(eta, engine):
        return js.simulate_metrics(CAR, js.controllers.psmc(CAR, eta=eta), q, DT, engine=engine)["diverged"]

    eta = jnp.asarray([jnp.nan, 0.1, 0.2])       # traced: no validation catches it before the run
    for engine in ("xla", "native"):
        got = jax.jit(diverged, static_argnames="engine")(eta, engine)
        np.testing.assert_array_equal(np.asarray(got), [1.0, 1.0], err_msg=engine)
