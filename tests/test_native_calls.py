"""jaxsusp.native.calls: the fused kernel's rollout statistics against the XLA engine it replaces.

Every check compares ``simulate_metrics(..., engine="native")`` with ``engine="xla"`` on the same
problem, for the passive car and the Skyhook, LQR and PSMC controllers: the kernel must give the XLA
engine's metrics to rounding (float64: 1e-9; float32: the filters' rounding), flag the same diverged
cars at the same step, and give the same result for a car wherever it sits in the batch and however
many threads run.

The suite is compile-bound, so cases that differ only in array values (cars, controllers' constants,
initial states, roads) run as one batch, one program per engine, computed once in a module-scoped
fixture that several tests assert on."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from native_cases import BARS, CAR, CONTROLLERS, DT, NEEDS_KERNEL, PASSIVE, assert_close, both, roads

pytestmark = NEEDS_KERNEL

#: the options of the controllers' comparisons (every force statistic exercised; without the ISO
#: weighting and band filters, which act on the body's accelerations whatever the law and double the
#: XLA program's compile: they are compared in passive64, passive32 and psmc32)
KW = dict(warmup=0.2, travel_limit=0.02, force_limit=600.0, weighted=False, bands=())
#: a stream check's statistics (the filters' as above)
PLAIN = dict(weighted=False, bands=())


def stacked(*trees):
    """One pytree whose every leaf stacks the trees' leaves on a leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def plain_keys(m):
    """The metrics without the ISO weighting filters and the bands (float32 rounds those more)."""
    return [k for k in m if "band" not in k and "_wk" not in k and "_we" not in k]


@pytest.fixture(scope="module")
def passive64():
    """Six passive float64 cars, every option of the statistics (warmup, travel and force limits,
    extra and overlapping bands), on both engines: cars 0 (the article's car) and 1 (with anti-roll
    bars) on the same road, cars 2 and 3 of other masses and dampers from displaced, moving starts,
    car 4 on a road with a 50 m step (the deflection limit trips), car 5 plain."""
    q = roads(5, 1.0)
    q = jnp.stack([q[0], q[0], q[1], q[2], q[3].at[400:, :].set(50.0), q[4]])
    cars = stacked(CAR, BARS, CAR.replace(m=jnp.asarray(1200.0), c1=jnp.asarray(900.0)),
                   CAR.replace(m=jnp.asarray(1800.0), c1=jnp.asarray(2000.0)), CAR, CAR)
    x0 = 0.01 * jax.random.normal(jax.random.PRNGKey(5), (6, 14)) * jnp.asarray([0, 0, 1, 1, 0, 0])[:, None]
    kw = dict(warmup=0.3, travel_limit=0.02, force_limit=1000.0, bands=((1.0, 2.0), (0.0, 30.0), (4.0, 8.0)))
    a, b = both(q, cars, x0=x0, **kw)
    return dict(q=q, cars=cars, x0=x0, kw=kw, xla=a, native=b)


@pytest.mark.slow
def test_float64_matches_xla_engine_every_metric_option(passive64):
    a, b = passive64["xla"], passive64["native"]
    assert passive64["q"].dtype == jnp.float64
    assert {"travel_excess_rms", "force_excess_rms", "heave_vdv_wk", "heave_acc_band_4_8_rms"} <= a.keys()
    assert float(np.nanmax(np.asarray(a["travel_excess_rms"]))) > 0     # the travel term is exercised
    assert_close(a, b, rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_diverged_car_flagged_at_the_same_step(passive64):
    a, b = passive64["xla"], passive64["native"]
    np.testing.assert_array_equal(np.asarray(b["diverged"]), [0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(b["diverged_step"]), np.asarray(a["diverged_step"]))
    heave = np.asarray(b["heave_acc_rms"])
    assert np.isnan(heave[4]) and np.all(np.isfinite(np.delete(heave, 4)))


@pytest.mark.slow
def test_batched_vehicle_two_batch_axes(passive64):
    """The same six cars as a (2, 3) batch (the same compiled programs): the result in that shape."""
    p = passive64
    grid = lambda a: jnp.reshape(a, (2, 3) + jnp.shape(a)[1:])     # noqa: E731
    a, b = both(grid(p["q"]), jax.tree_util.tree_map(grid, p["cars"]), x0=grid(p["x0"]), **p["kw"])
    assert np.shape(b["heave_acc_rms"]) == (2, 3)
    for k in p["native"]:
        np.testing.assert_array_equal(np.asarray(b[k]).ravel(), np.asarray(p["native"][k]), err_msg=k)
        np.testing.assert_array_equal(np.asarray(a[k]).ravel(), np.asarray(p["xla"][k]), err_msg=k)


@pytest.mark.slow
def test_one_road_broadcast_unweighted_no_bands_and_an_initial_state():
    """One road (T, 4) for three cars (the kernel reads it for every car), without the ISO weightings
    and with no band, from a displaced, moving start per car."""
    q = roads(1, 0.6)[0]
    car = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0]), c1=jnp.asarray([900.0, 1400.0, 2000.0]))
    x0 = 0.01 * jax.random.normal(jax.random.PRNGKey(5), (3, 14))
    a, b = both(q, car, x0=x0, weighted=False, bands=())
    assert np.shape(a["heave_acc_rms"]) == (3,) and not any("band" in k or "_wk" in k for k in a)
    assert len(set(np.asarray(a["heave_acc_rms"]).round(6))) == 3
    assert_close(a, b, rtol=1e-9, atol=1e-14)


@pytest.fixture(scope="module")
def passive32():
    """200 passive float32 cars (three full tiles of 64 and a padded one of 8) on the XLA engine and
    on the kernel with one thread, three threads, and the batch in another order."""
    q = roads(200, 0.5, dtype=jnp.float32)
    perm = np.random.default_rng(0).permutation(200)
    with pytest.MonkeyPatch.context() as mp:
        xla = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="xla")
        mp.setenv("JAXSUSP_NUM_THREADS", "1")
        one = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
        permuted = js.simulate_metrics(CAR, PASSIVE, q[perm], DT, engine="native")
        mp.setenv("JAXSUSP_NUM_THREADS", "3")       # a new compile: the thread count is static
        three = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    return dict(q=q, perm=perm, xla=xla, one=one, permuted=permuted, three=three)


@pytest.mark.slow
def test_float32_matches_xla_engine_to_rounding(passive32):
    a, b = passive32["xla"], passive32["one"]
    assert passive32["q"].dtype == jnp.float32
    plain = plain_keys(a)
    assert_close({k: a[k] for k in plain}, {k: b[k] for k in plain}, rtol=2e-5, atol=1e-12)
    # IIR filters at 1 kHz with poles near z = 1 amplify float32 rounding: both engines are equally
    # right, and differ by a few 1e-4
    assert_close(a, b, rtol=2e-3, atol=1e-9)


def assert_same_per_car(case, threads):
    """Each car's metrics are bitwise those of the one-thread run, on ``threads`` threads and with the
    batch permuted (``case["perm"]``)."""
    one, perm = case["one"], case["perm"]
    for k in one:
        w = np.asarray(one[k])
        np.testing.assert_array_equal(np.asarray(case[threads][k]), w, err_msg=k)
        np.testing.assert_array_equal(np.asarray(case["permuted"][k]), w[perm], err_msg=k)


@pytest.mark.slow
def test_a_car_does_not_depend_on_batch_position_or_threads(passive32):
    assert_same_per_car(passive32, "three")


@pytest.mark.slow
def test_jit_and_vmap_pass_through(passive32):
    q, ref = passive32["q"][:4], passive32["one"]
    jitted = jax.jit(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    mapped = jax.vmap(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    for k in ref:   # the kernel's sums are the same; XLA may fold the metrics' last divisions differently
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(ref[k])[:4], rtol=1e-6, err_msg=k)
        np.testing.assert_allclose(np.asarray(mapped[k]), np.asarray(ref[k])[:4], rtol=1e-6, err_msg=k)


@pytest.mark.slow
def test_road_stream_drawn_by_the_kernel_matches_xla_engine():
    # the passive car on a stream of independent tracks (the delayed layout, rear wheels on the front
    # tracks, is test_psmc_road_stream_control_period_and_batched_gains')
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    stream = js.road.iso8608_stream(keys, "C", 25.0, 1.0, DT, layout="independent")
    # the kernel draws the stream's road itself: the same threefry bits, normals equal to float32
    # rounding (test_road_noise_is_jax_randoms), so float64 metrics agree to ~1e-8, not 1e-12
    a, b = both(stream, chunk_steps=300, warmup=0.1, **PLAIN)
    assert_close(a, b, rtol=1e-6, atol=1e-12)
    # the XLA engine's chunking does not reach the kernel: any chunk_steps, the same result
    c = js.simulate_metrics(CAR, PASSIVE, stream, DT, engine="native", chunk_steps=128, warmup=0.1, **PLAIN)
    for k in b:
        np.testing.assert_array_equal(np.asarray(c[k]), np.asarray(b[k]), err_msg=k)


def test_road_noise_is_jax_randoms():
    keys = jax.random.split(jax.random.PRNGKey(11), 6)
    for start, length, tracks in ((0, 300, 2), (1000, 257, 4)):
        ref = np.asarray(jax.vmap(lambda k: js.road.track_noise(k, start, length, tracks, jnp.float32),
                                  out_axes=-1)(keys))
        got = np.asarray(native.road_noise(jnp.asarray(keys).T, start, length, tracks))
        ulps = np.abs(got.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
        # the bits are JAX's; the normals differ from XLA's only where the logarithms round apart
        assert np.mean(ulps == 0) > 0.97 and ulps.max() <= 4, (np.mean(ulps == 0), ulps.max())


def _check_controller(a, b):
    assert float(np.min(np.asarray(a["force_rms"]))) > 10.0          # the law acts
    assert float(np.max(np.asarray(a["force_excess_rms"]))) > 0.1    # and the force statistics are exercised
    assert_close(a, b, rtol=1e-9, atol=1e-12)


#: the PSMC cases that share one structure, run as one batch: the article's law, the projection onto
#: |w| <= M0 from the first steps on and from part way (the kernel skips the weights' norm while its
#: bound of them stays below M0), and the article's law on a car with anti-roll bars
PSMC_BATCH = ("psmc", "psmc-projected", "psmc-projected-later", "psmc-bars")


@pytest.fixture(scope="module")
def psmc64():
    """The PSMC_BATCH cases, each on the same three roads of class C (batch (4, 3)), on both engines,
    and the article's car and law alone on the same roads as a batch of one structure (the kernel)."""
    q = roads(3, 1.0, road_class="C")
    ctrls = [CONTROLLERS[k]() for k in PSMC_BATCH[:3]] + [js.controllers.psmc(BARS)]
    cars = [CAR] * 3 + [BARS]
    grid = lambda trees: jax.tree_util.tree_map(       # noqa: E731
        lambda x: jnp.broadcast_to(x[:, None], (len(trees), 3) + x.shape[1:]), stacked(*trees))
    a, b = both(q, grid(cars), grid(ctrls), **KW)
    return {name: ({k: v[i] for k, v in a.items()}, {k: v[i] for k, v in b.items()})
            for i, name in enumerate(PSMC_BATCH)}


@pytest.mark.slow
@pytest.mark.parametrize("name", [k for k in CONTROLLERS if k not in PSMC_BATCH] + list(PSMC_BATCH[:3]))
def test_controllers_float64_match_xla_engine(name, psmc64):
    if name in PSMC_BATCH:
        _check_controller(*psmc64[name])
        return
    q = roads(3, 1.0, road_class="C")
    kw = dict(KW)
    if name == "psmc-sign-zero-groundhook":
        kw["control_dt"] = 2 * DT                     # the force held over two steps
    _check_controller(*both(q, controller=CONTROLLERS[name](), **kw))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["passive", "psmc"])
def test_anti_roll_bars_float64_match_xla_engine(name, passive64, psmc64):
    """Front and rear bars in the plant and, for PSMC, in its nominal model: the kernel's forces against
    the XLA engine's, on roads whose left and right tracks differ (in the batches of
    test_float64_matches_xla_engine_every_metric_option and test_controllers_float64_match_xla_engine).
    LQR's bars are in its gain, which the kernel reads as it reads any gain (test_psmc.py's
    design-model test)."""
    if name == "passive":      # cars 0 and 1 of passive64: the same road, without and with the bars
        b = {k: np.asarray(v)[1:2] for k, v in passive64["native"].items()}
        assert_close({k: np.asarray(v)[1:2] for k, v in passive64["xla"].items()}, b, rtol=1e-9, atol=1e-14)
        without = np.asarray(passive64["native"]["roll_acc_rms"])[0:1]
    else:
        a, b = psmc64["psmc-bars"]
        assert_close(a, b, rtol=1e-9, atol=1e-12)
        without = np.asarray(psmc64["psmc"][1]["roll_acc_rms"])
    # the bars act (far above the engines' 1e-9; the active laws, which fight roll, leave them less to do)
    assert np.min(np.abs(np.asarray(b["roll_acc_rms"]) / without - 1)) > 1e-4


@pytest.mark.slow
def test_psmc_road_stream_control_period_and_batched_gains():
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 1.0, DT)
    cars = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0, 1600.0]))
    psmc = js.controllers.psmc(cars, k1=jnp.asarray([[4.0, 4, 4], [6, 5, 4], [3, 3, 3], [8, 8, 8]]),
                               u_max=jnp.asarray([3000.0, 2000.0, 1000.0, 3000.0]))
    # chunks of 300 steps: three whole chunks and a remainder of 100; a control period of 5 steps
    a, b = both(stream, cars, psmc, chunk_steps=300, control_dt=5 * DT, warmup=0.1, **PLAIN)
    assert np.shape(a["heave_acc_rms"]) == (4,) and len(set(np.asarray(a["force_rms"]).round(3))) == 4
    assert_close(a, b, rtol=1e-6, atol=1e-12)       # the kernel draws the road (float32 normals)


@pytest.fixture(scope="module")
def psmc32():
    """70 float32 PSMC cars (a full tile of 64 and a padded one of 6) on the XLA engine and on the
    kernel with one thread, two threads, and the batch in another order (without the filters, whose
    float32 rounding passive32 checks: they filter the accelerations whatever the law)."""
    q = roads(70, 0.5, road_class="C", dtype=jnp.float32)
    psmc = js.controllers.psmc(CAR)
    perm = np.random.default_rng(1).permutation(70)
    with pytest.MonkeyPatch.context() as mp:
        xla = js.simulate_metrics(CAR, psmc, q, DT, engine="xla", **PLAIN)
        mp.setenv("JAXSUSP_NUM_THREADS", "1")
        one = js.simulate_metrics(CAR, psmc, q, DT, engine="native", **PLAIN)
        permuted = js.simulate_metrics(CAR, psmc, q[perm], DT, engine="native", **PLAIN)
        mp.setenv("JAXSUSP_NUM_THREADS", "2")
        two = js.simulate_metrics(CAR, psmc, q, DT, engine="native", **PLAIN)
    return dict(perm=perm, xla=xla, one=one, permuted=permuted, two=two)


@pytest.mark.slow
def test_psmc_float32_matches_xla_engine_to_rounding(psmc32):
    a, b = psmc32["xla"], psmc32["one"]
    plain = plain_keys(a)
    assert plain == list(a) and "force_rms" in plain
    assert_close(a, b, rtol=2e-4, atol=1e-9)


@pytest.mark.slow
def test_psmc_car_does_not_depend_on_batch_position_or_threads(psmc32):
    assert_same_per_car(psmc32, "two")


@pytest.mark.slow
def test_a_nan_in_the_law_is_flagged_as_on_the_xla_engine():
    q = roads(2, 0.3, road_class="C")

    def diverged(eta, engine):
        return js.simulate_metrics(CAR, js.controllers.psmc(CAR, eta=eta), q, DT, engine=engine, **PLAIN)["diverged"]

    eta = jnp.asarray([jnp.nan, 0.1, 0.2])       # traced: no validation catches it before the run
    for engine in ("xla", "native"):
        got = jax.jit(diverged, static_argnames="engine")(eta, engine)
        np.testing.assert_array_equal(np.asarray(got), [1.0, 1.0], err_msg=engine)
